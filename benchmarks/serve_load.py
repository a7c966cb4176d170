"""Load test for `worldpilot serve`: N concurrent clients, a fixed number of requests each, on loopback.

    python benchmarks/serve_load.py                       # tiny random-weight checkpoint, 4 clients x 100 requests
    python benchmarks/serve_load.py --checkpoint RUN [--wam WAM] --clients 8 --requests 200
    python benchmarks/serve_load.py --clients 1,4,16      # a sweep: one fresh server and one table row per count

Starts `python -m worldpilot.cli serve` as a subprocess (so its RSS is the server's alone), warms it up,
then reports throughput, client-side latency p50/p95/p99, errors (must be 0), the server's batch sizes and
its RSS before, half-way through and after the load (each client runs its requests in two halves, on two
connections). With several client counts, each count gets its own server (so each row's RSS is its own) and the
rows are printed as one Markdown table after the JSON. Exit status 1 when any request failed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import psutil

from worldpilot.serve.client import WebsocketClientPolicy

REPO = Path(__file__).resolve().parents[1]


def make_tiny_checkpoint(directory: Path) -> Path:
    """The embedded-default baseline model (tiny size, 64x64 images) with random weights: serving cost, not skill."""
    import torch

    from worldpilot.config import make_config
    from worldpilot.data.normalize import Normalizer
    from worldpilot.model.checkpoint import save_policy
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("baseline")
    torch.manual_seed(0)
    model = WorldPilot(cfg)
    with torch.no_grad():
        for p in model.parameters():  # off the zero init so the head does real work
            p.add_(0.02 * torch.randn_like(p))
    stats = {"action": {"mean": np.zeros(cfg.action_dim), "std": np.ones(cfg.action_dim)},
             "observation.state": {"mean": np.zeros(cfg.state_dim), "std": np.ones(cfg.state_dim)}}
    save_policy(directory / "checkpoint", model, 0, Normalizer(stats),
                extra={"camera_names": ["agentview", "wrist"], "image_size": cfg.backbone.image_size})
    return directory


def start_server(args, checkpoint: Path) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "worldpilot.cli", "serve", "--checkpoint", str(checkpoint), "--host", args.host,
           "--port", "0", "--threads", str(args.torch_threads), "--max-batch", str(args.max_batch),
           "--device", args.device]
    if args.wam:
        cmd += ["--wam", args.wam]
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
    log, deadline = [], time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        log.append(line)
        m = re.search(r"serving .* on ws://\S+:(\d+)", line)
        if m:
            # keep draining the server's log so its pipe never fills
            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            return proc, int(m.group(1))
    proc.kill()
    raise RuntimeError("server did not start:\n" + "".join(log))


def make_obs(meta: dict, rng: np.random.Generator) -> dict:
    h, w = meta["image_size"] if isinstance(meta["image_size"], list) else (meta["image_size"],) * 2
    obs = {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in meta["camera_names"]}
    obs["instruction"] = "put the red block on the blue plate"
    if meta["state_dim"]:
        obs["state"] = rng.standard_normal(meta["state_dim"]).astype(np.float32)
    return obs


def client_loop(uri: str, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    lat, infer_ms, batch, errors = [], [], [], []
    with WebsocketClientPolicy(uri) as client:
        for _ in range(n):
            obs = make_obs(client.metadata, rng)
            t0 = time.perf_counter()
            try:
                out = client.infer(obs)
            except Exception as err:  # noqa: BLE001 - counted and reported
                errors.append(f"{type(err).__name__}: {err}")
                continue
            lat.append(1e3 * (time.perf_counter() - t0))
            infer_ms.append(out["server_timing"]["infer_ms"])
            batch.append(out["server_timing"]["batch_size"])
    return {"latency_ms": lat, "infer_ms": infer_ms, "batch": batch, "errors": errors}


def run_load(uri: str, clients: int, requests: int, seed: int) -> tuple[list[dict], float]:
    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        results = list(pool.map(lambda i: client_loop(uri, requests, seed + i), range(clients)))
    return results, time.perf_counter() - t0


def measure(args, checkpoint: Path, clients: int) -> dict:
    """One load run on a fresh server: `clients` concurrent clients, `args.requests` requests each."""
    proc, port = start_server(args, checkpoint)
    try:
        uri = f"ws://{args.host}:{port}"
        server = psutil.Process(proc.pid)
        run_load(uri, clients, args.warmup, seed=10_000)
        rss = [server.memory_info().rss]  # after warm-up, after the first half, after the second half
        results, wall = [], 0.0
        for half, n in enumerate((args.requests // 2, args.requests - args.requests // 2)):
            res, dt = run_load(uri, clients, n, seed=1000 * half)
            results, wall = results + res, wall + dt
            rss.append(server.memory_info().rss)
        with WebsocketClientPolicy(uri) as c:
            meta = c.metadata
    finally:
        proc.terminate()
        proc.wait(30)
    lat = np.concatenate([r["latency_ms"] for r in results])
    errors = [e for r in results for e in r["errors"]]
    done = len(lat)
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "command": " ".join(sys.argv),
        "preset": meta["preset"], "batching": meta["batching"], "max_batch": meta["max_batch"],
        "cameras": meta["camera_names"], "image_size": meta["image_size"], "clients": clients,
        "requests": clients * args.requests, "answered": done, "errors": len(errors), "error_samples": errors[:5],
        "throughput_rps": done / wall, "wall_s": wall,
        "latency_ms": {q: float(np.percentile(lat, p)) if done else None
                       for q, p in (("p50", 50), ("p95", 95), ("p99", 99))},
        "server_infer_ms_mean": float(np.mean(np.concatenate([r["infer_ms"] for r in results]))) if done else None,
        "batch_size_mean": float(np.mean(np.concatenate([r["batch"] for r in results]))) if done else None,
        "server_rss_mb": {"before": rss[0] / 2**20, "half": rss[1] / 2**20, "after": rss[2] / 2**20,
                          "growth": (rss[2] - rss[0]) / 2**20, "growth_second_half": (rss[2] - rss[1]) / 2**20},
        "cpu_count": psutil.cpu_count(), "torch_threads": args.torch_threads,
        "load_average_1m_at_end": os.getloadavg()[0],  # other work on the machine skews every figure above
    }


def table(reports: list[dict]) -> str:
    """One Markdown row per client count."""
    rows = ["| clients | requests | errors | requests/s | p50 ms | p95 ms | p99 ms | mean batch | server RSS MB "
            "(after warm-up -> end) | RSS growth, second half MB |", "| ---: |" + " ---: |" * 9]
    for r in reports:
        lat, rss = r["latency_ms"], r["server_rss_mb"]
        rows.append(f"| {r['clients']} | {r['requests']} | {r['errors']} | {r['throughput_rps']:.1f} | "
                    f"{lat['p50']:.0f} | {lat['p95']:.0f} | {lat['p99']:.0f} | {r['batch_size_mean']:.1f} | "
                    f"{rss['before']:.1f} -> {rss['after']:.1f} | {rss['growth_second_half']:+.1f} |")
    return "\n".join(rows)


def _counts(text: str) -> list[int]:
    counts = [int(x) for x in text.split(",") if x.strip()]
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"expected client counts >= 1, comma-separated, found {text!r}")
    return counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="run directory (default: a tiny random-weight one)")
    ap.add_argument("--wam", default=None)
    ap.add_argument("--clients", type=_counts, default=[4], help="concurrent clients; a comma-separated list "
                    "(e.g. 1,4,16) runs one load per count, each on a fresh server, and prints a table row each")
    ap.add_argument("--requests", type=int, default=100, help="requests per client")
    ap.add_argument("--warmup", type=int, default=10, help="requests per client before measuring")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--max-batch", type=int, default=8)
    ap.add_argument("--threads", dest="torch_threads", type=int, default=1, help="the server's torch CPU threads")
    ap.add_argument("--device", default="cpu", help="the server's torch device (cpu, cuda, ...)")
    ap.add_argument("--out", default=None, help="also write the figures as JSON here (a list with several counts)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(args.checkpoint) if args.checkpoint else make_tiny_checkpoint(Path(tmp))
        reports = [measure(args, checkpoint, n) for n in args.clients]
    for r in reports:
        print(json.dumps({k: v for k, v in r.items() if k != "error_samples"}, indent=2))
        for e in r["error_samples"]:
            print(f"error ({r['clients']} clients):", e, file=sys.stderr)
    if len(reports) > 1:
        print(table(reports))
    if args.out:
        Path(args.out).write_text(json.dumps(reports[0] if len(reports) == 1 else reports, indent=2))
    failed = any(r["errors"] or r["answered"] != r["requests"] for r in reports)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""The one-GPU check for a bare machine (run by benchmarks/gpu_check.sh): its own python3 and PyTorch, nothing else
of this project's installed; transformers and the few packages it needs come from a folder of wheels.

    python3 benchmarks/gpu_check.py              # on a GPU, about 5 minutes, at most 8
    python3 benchmarks/gpu_check.py --dry-run    # every step at toy sizes on the CPU (no GPU, no simulator)

Steps, each timed; the first that fails ends the check with one line (`gpu_check: step N (name) failed: ...`):
1. torch and the GPU (version, device, bfloat16 support);
2. a Qwen3-VL-2B-shaped backbone with random weights built from its configuration (no download, no weight file),
   World Pilot `full` on it, FSDP2 on one GPU with bfloat16 parameters and activation checkpointing, 20 AdamW
   steps on synthetic batches: samples/s, peak GPU memory against docs/scale.md's 18 bytes/param (no EMA here);
3. loss parity CPU vs CUDA in float32 on a tiny model (same weights, batch, flow times and noise; TF32 off);
4. the same tiny model's loss under bfloat16 autocast against float32;
5. the shipped tabletop WAM's decision latency on the GPU (one observation per decision, median of 50).
Then one markdown table, to paste into docs/scale.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# Qwen3-VL-2B-Instruct's published sizes (text and vision); vocabulary kept, tokenizer tiny (ids < 512 are used)
QWEN3VL_2B = {"hidden_size": 2048, "intermediate_size": 6144, "num_layers": 28, "num_heads": 16, "kv_heads": 8,
              "head_dim": 128, "vocab_size": 151936, "vision_hidden": 1024, "vision_depth": 24, "vision_heads": 16,
              "vision_intermediate": 4096, "patch": 16, "image_size": 224}
TOY = {"hidden_size": 128, "intermediate_size": 256, "num_layers": 2, "num_heads": 4, "kv_heads": 2,
       "head_dim": 32, "vocab_size": 1024, "vision_hidden": 64, "vision_depth": 2, "vision_heads": 4,
       "vision_intermediate": 128, "patch": 16, "image_size": 64}
BYTES_PER_PARAM = 18  # bf16 gathered copy 2 + fp32 master 4 + fp32 gradient 4 + AdamW m, v 8 (docs/scale.md)


class StepFailed(Exception):
    pass


def _write_qwen3vl_dir(out: Path, s: dict) -> Path:
    """config.json of a Qwen3-VL with sizes `s`, the tiny tokenizer and an image processor for its patch size."""
    import transformers

    from tests.fixtures.hf_tiny import SPECIAL_TOKENS, _image_processor, instruction_corpus, train_tokenizer

    out.mkdir(parents=True, exist_ok=True)
    tok = train_tokenizer(instruction_corpus(), 512)
    ids = {t: tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    half = s["head_dim"] // 2
    text = {"vocab_size": max(s["vocab_size"], len(tok)), "hidden_size": s["hidden_size"],
            "intermediate_size": s["intermediate_size"], "num_hidden_layers": s["num_layers"],
            "num_attention_heads": s["num_heads"], "num_key_value_heads": s["kv_heads"], "head_dim": s["head_dim"],
            "max_position_embeddings": 8192, "pad_token_id": tok.pad_token_id, "bos_token_id": None,
            "eos_token_id": tok.eos_token_id,
            "rope_parameters": {"rope_type": "default", "rope_theta": 5e6, "mrope_interleaved": True,
                                "mrope_section": [half - 2 * (half // 4), half // 4, half // 4]}}
    grid = s["image_size"] // s["patch"]
    vision = {"depth": s["vision_depth"], "hidden_size": s["vision_hidden"], "num_heads": s["vision_heads"],
              "intermediate_size": s["vision_intermediate"], "patch_size": s["patch"], "spatial_merge_size": 2,
              "temporal_patch_size": 2, "out_hidden_size": s["hidden_size"], "num_position_embeddings": grid * grid,
              "deepstack_visual_indexes": [max(0, s["vision_depth"] // 4 * k - 1) for k in (1, 2, 3)]}
    config = transformers.Qwen3VLConfig(text_config=text, vision_config=vision,
                                        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                                        vision_start_token_id=ids["<|vision_start|>"],
                                        vision_end_token_id=ids["<|vision_end|>"], tie_word_embeddings=True)
    config.save_pretrained(out)
    tok.save_pretrained(out)
    _image_processor(s["patch"], 2, s["image_size"]).save_pretrained(out)
    return out


def _random_weights_loader():
    """transformers' from_pretrained, for a directory with only a config: the model built from it, random weights
    (so the check needs no 4 GB weight file; HFBackbone's loading, prompt, image prep and forward are unchanged)."""
    import transformers

    auto = transformers.AutoModelForImageTextToText

    def from_config_dir(path, **kw):
        cfg = transformers.AutoConfig.from_pretrained(path, local_files_only=True)
        return auto.from_config(cfg, dtype=kw.get("dtype"), attn_implementation=kw.get("attn_implementation"))

    return auto, from_config_dir


def _batch(cfg, n: int, views: int, size: int, device: str, seed: int = 7):
    from worldpilot.types import Batch, Observation, WamPrior

    g = torch.Generator().manual_seed(seed)
    k, a = cfg.action_horizon, cfg.action_dim
    obs = Observation(torch.randint(0, 256, (n, views, size, size, 3), dtype=torch.uint8, generator=g),
                      ["pick up the red block and place it in the bowl"] * n, torch.randn(n, cfg.state_dim, generator=g))
    prior = WamPrior(latent=torch.randn(n, 32, cfg.steering.latent_dim, generator=g),
                     trajectory=torch.randn(n, 12, a, generator=g))
    batch = Batch(obs, torch.randn(n, k, a, generator=g), prior=prior).to(device)
    return batch, (torch.rand(n, generator=g) * 0.9).to(device), torch.randn(n, k, a, generator=g).to(device)


def _loss(model, batch, tau, eps):
    """`full`'s training loss with the flow times and noise given (the FSDP parity test's loss module)."""
    from tests.fsdp_parity_worker import FixedNoiseLoss

    return FixedNoiseLoss(model)(batch, tau, eps)


def step_env(ctx: dict) -> dict:
    info = {"torch": torch.__version__, "cuda": torch.version.cuda}
    if ctx["dry"]:
        return {**info, "device": "cpu (dry run)"}
    if not torch.cuda.is_available():
        raise StepFailed("torch.cuda.is_available() is False: a CPU build of PyTorch, or no GPU visible")
    p = torch.cuda.get_device_properties(0)
    return {**info, "device": f"{p.name}, {p.total_memory / 2**30:.0f} GiB", "bf16": torch.cuda.is_bf16_supported()}


def step_fsdp(ctx: dict) -> dict:
    import torch.distributed as dist

    from worldpilot.config import make_config
    from worldpilot.model.world_pilot import WorldPilot
    from worldpilot.train.fsdp import FsdpOptions, shard

    sizes, dev = (TOY, "cpu") if ctx["dry"] else (QWEN3VL_2B, "cuda")
    steps, batch_size = (2, 2) if ctx["dry"] else (20, 8)
    hf = _write_qwen3vl_dir(Path(ctx["work"]) / "qwen3vl", sizes)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=os.environ.get("GPU_CHECK_PORT", "29517"),
                      RANK="0", WORLD_SIZE="1", LOCAL_RANK="0")
    dist.init_process_group("gloo" if dev == "cpu" else "nccl", rank=0, world_size=1)
    try:
        auto, loader = _random_weights_loader()
        original = auto.from_pretrained
        auto.from_pretrained = loader
        try:
            cfg = make_config("full", backbone={"kind": "hf", "hf_path": str(hf), "num_views": 2})
            with torch.device(dev):
                torch.manual_seed(0)
                model = WorldPilot(cfg).train()
        finally:
            auto.from_pretrained = original
        params = sum(p.numel() for p in model.parameters())
        info = type("Info", (), {"world_size": 1, "device": dev, "rank": 0})()
        from tests.fsdp_parity_worker import FixedNoiseLoss

        step_module = shard(FixedNoiseLoss(model), model, FsdpOptions(param_dtype="bfloat16", activation_checkpointing=True),
                            info)
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        batch, tau, eps = _batch(cfg, batch_size, 2, sizes["image_size"], dev)
        if dev == "cuda":
            torch.cuda.reset_peak_memory_stats()
        losses, t_start = [], None
        for i in range(steps):
            if i == min(2, steps - 1):  # the first steps pay for allocation and kernel selection
                if dev == "cuda":
                    torch.cuda.synchronize()
                t_start, timed = time.perf_counter(), steps - i
            with torch.autocast(dev, dtype=torch.bfloat16):
                loss = step_module(batch, tau, eps)
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            losses.append(float(loss.detach()))
        if dev == "cuda":
            torch.cuda.synchronize()
        rate = timed * batch_size / (time.perf_counter() - t_start)
        if not all(map(lambda v: v == v and abs(v) < 1e6, losses)):
            raise StepFailed(f"loss not finite: {losses}")
        peak = torch.cuda.max_memory_allocated() / 1e9 if dev == "cuda" else float("nan")
        return {"params_b": params / 1e9, "steps": steps, "batch": batch_size, "samples_per_s": rate,
                "loss_first": losses[0], "loss_last": losses[-1], "peak_gb": peak,
                "formula_gb": BYTES_PER_PARAM * params / 1e9}
    finally:
        dist.destroy_process_group()


def _tiny_model(seed: int = 0):
    from worldpilot.config import make_config
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("full", steering={"dropout": 0.0})
    torch.manual_seed(seed)
    model = WorldPilot(cfg).train()
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():  # the head's zero-initialised output layers would make every loss w(tau) |a|^2, at any precision
        for p in model.parameters():
            if not p.any():
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
    return model


def step_parity(ctx: dict) -> dict:
    dev = "cpu" if ctx["dry"] else "cuda"
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    model = _tiny_model()
    batch, tau, eps = _batch(model.cfg, 8, 2, 64, "cpu")
    with torch.no_grad():
        cpu = float(_loss(model, batch, tau, eps))
    model.to(dev)
    b2, t2, e2 = _batch(model.cfg, 8, 2, 64, dev)
    with torch.no_grad():
        other = float(_loss(model, b2, t2, e2))
    rel = abs(cpu - other) / max(abs(cpu), 1e-12)
    if rel > 1e-4:
        raise StepFailed(f"float32 loss on CPU {cpu:.6f} vs {dev} {other:.6f}: relative difference {rel:.2e} > 1e-4")
    return {"loss_cpu": cpu, "loss_device": other, "rel_diff": rel}


def step_bf16(ctx: dict) -> dict:
    dev = "cpu" if ctx["dry"] else "cuda"
    model = _tiny_model().to(dev)
    batch, tau, eps = _batch(model.cfg, 8, 2, 64, dev)
    with torch.no_grad():
        fp32 = float(_loss(model, batch, tau, eps))
        with torch.autocast(dev, dtype=torch.bfloat16):
            bf16 = float(_loss(model, batch, tau, eps))
    rel = abs(fp32 - bf16) / max(abs(fp32), 1e-12)
    if not 0 < rel < 0.05:  # 0: autocast changed nothing, so the check checked nothing
        raise StepFailed(f"bfloat16 autocast loss {bf16:.5f} vs float32 {fp32:.5f}: relative difference {rel:.3f}")
    return {"loss_fp32": fp32, "loss_bf16": bf16, "rel_diff": rel}


def step_wam(ctx: dict) -> dict:
    from worldpilot.types import Observation
    from worldpilot.wam.tiny_wam import load_wam

    dev = "cpu" if ctx["dry"] else "cuda"
    wam = load_wam(REPO / "worldpilot" / "pretrained" / "tabletop_wam_v4", device=dev)
    c = wam.cfg
    g = torch.Generator().manual_seed(0)
    obs = Observation(torch.randint(0, 256, (1, c.num_views, c.image_size, c.image_size, 3), dtype=torch.uint8,
                                    generator=g), ["put the red block in the bowl"], torch.randn(1, c.state_dim,
                                                                                                 generator=g)).to(dev)
    times, (calls, warm) = [], ((12, 2) if ctx["dry"] else (60, 10))  # the dry run only shows that it runs
    for i in range(calls):
        if dev == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        prior = wam.predict(obs)
        if dev == "cuda":
            torch.cuda.synchronize()
        if i >= warm:
            times.append(1000 * (time.perf_counter() - t))
    times.sort()
    return {"median_ms": times[len(times) // 2], "p95_ms": times[int(0.95 * len(times))],
            "latent": list(prior.latent.shape), "trajectory": list(prior.trajectory.shape)}


STEPS = [("torch and the GPU", step_env),
         ("Qwen3-VL-2B-shaped full, FSDP2 bf16 + activation checkpointing, one GPU", step_fsdp),
         ("loss parity CPU vs CUDA, float32, tiny model", step_parity),
         ("bfloat16 autocast vs float32 loss, tiny model", step_bf16),
         ("tabletop WAM decision latency", step_wam)]


def table(r: dict, dry: bool) -> str:
    f, p, b, w = r.get(2, {}), r.get(3, {}), r.get(4, {}), r.get(5, {})
    e = r.get(1, {})
    rows = [("device", f"{e.get('device')}; torch {e.get('torch')}, CUDA {e.get('cuda')}"),
            ("Qwen3-VL-2B-shaped `full`: parameters", f"{f.get('params_b', float('nan')):.2f} B"),
            (f"  FSDP2 bf16, {f.get('steps')} steps x batch {f.get('batch')}: samples/s",
             f"{f.get('samples_per_s', float('nan')):.1f}"),
            ("  loss first -> last", f"{f.get('loss_first', float('nan')):.4f} -> {f.get('loss_last', float('nan')):.4f}"),
            ("  peak GPU memory vs 18 B/param", f"{f.get('peak_gb', float('nan')):.1f} GB vs "
                                                f"{f.get('formula_gb', float('nan')):.1f} GB (+ activations)"),
            ("loss CPU vs CUDA (fp32, tiny)", f"{p.get('loss_cpu', float('nan')):.6f} vs "
                                              f"{p.get('loss_device', float('nan')):.6f} (rel {p.get('rel_diff', 0):.1e})"),
            ("loss bf16 vs fp32 (tiny)", f"{b.get('loss_bf16', float('nan')):.5f} vs {b.get('loss_fp32', float('nan')):.5f}"
                                         f" (rel {b.get('rel_diff', 0):.1e})"),
            ("WAM decision latency", f"median {w.get('median_ms', float('nan')):.2f} ms, p95 "
                                     f"{w.get('p95_ms', float('nan')):.2f} ms")]
    head = "| gpu_check" + (" --dry-run (CPU, toy sizes)" if dry else "") + " | |\n| --- | --- |\n"
    return head + "\n".join(f"| {k} | {v} |" for k, v in rows) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dry-run", action="store_true", help="every step at toy sizes on the CPU")
    ap.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(min(4, os.cpu_count() or 1))
    results, t0 = {}, time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as work:
        ctx = {"dry": args.dry_run, "work": work}
        for n, (name, fn) in enumerate(STEPS, 1):
            t = time.perf_counter()
            print(f"### [{n}] {name}", flush=True)
            try:
                results[n] = fn(ctx)
            except Exception as err:  # noqa: BLE001 (one line, then stop: a rerun fits the same loan)
                if os.environ.get("GPU_CHECK_TRACEBACK"):
                    traceback.print_exc()
                print(f"gpu_check: step {n} ({name}) failed: {type(err).__name__}: {err}", file=sys.stderr)
                return 1
            print(f"    {json.dumps(results[n])}  ({time.perf_counter() - t:.1f} s)", flush=True)
    print(table(results, args.dry_run))
    print(f"gpu_check: all {len(STEPS)} steps passed in {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Evaluation throughput against the simulator's own floor, measured in one run (issue "evaluation at the simulator's
speed").

    python benchmarks/eval_throughput.py --baseline runs/demo/runs/baseline --full runs/demo/runs/full \
        [--episodes 4] [--workers 1,2] [--replan 2] [--envs 16] [--out runs/eval-throughput]

For `baseline` and `full` at each worker count: `worldpilot eval`'s own `evaluate` on every axis (EPISODES per
(axis, level) cell, the unperturbed group included), its wall time, episodes and simulator steps per second, and
the time split into the policy's calls (VLA and WAM, from the episodes' own timing rows; a batched call counted
once), physics and rendering (the steps and the rendered frames at the costs the floor measures), and the rest.
The floor is the simulator alone in this process, the same scripted-expert steps with both cameras rendered at
every step and without rendering, scaled by the number of workers (at most the cores). Then, in this process, the
same `full` episodes with every frame rendered and with only the frames a decision reads (the default): their
ratio and whether the episodes are the same. Writes OUT/eval_throughput.md and .json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def floor(steps: int, task: str = "pick_place") -> dict:
    """ms per control step: physics alone, and physics + both cameras rendered (the scripted expert acting)."""
    from worldpilot.sim.tabletop import TabletopEnv, make_expert

    env = TabletopEnv(task, image_size=64)
    out = {}
    for render in (False, True):
        expert = make_expert(env, noise=0.2, seed=0)
        obs, _ = env.reset(seed=0)
        n, t0, c0, seed = 0, time.perf_counter(), time.process_time(), 0
        while n < steps:
            action = expert.act()
            obs, _, term, trunc, _ = env.step(action, render=render)
            n += 1
            if term or trunc:
                seed += 1
                obs, _ = env.reset(seed=seed)
                expert = make_expert(env, noise=0.2, seed=seed)
        out["render" if render else "physics"] = {"wall_ms": 1e3 * (time.perf_counter() - t0) / n,
                                                  "cpu_ms": 1e3 * (time.process_time() - c0) / n}
    env.close()
    return out


def _split(records: list[dict]) -> dict:
    """Steps, decisions and the policy's seconds of an evaluation's episodes (a batched call counted once)."""
    steps = sum(r["steps"] for r in records)
    decisions = sum(r["decisions"] for r in records)
    pol = wam = 0.0
    for r in records:
        t = r.get("timing") or {}
        for total, w, b in zip(t.get("total_ms", []), t.get("wam_ms", []), t.get("batch_size", [])):
            pol += total / 1e3 / b
            wam += (w if w == w else 0.0) / 1e3 / b  # NaN: no WAM
    return {"episodes": len(records), "steps": steps, "decisions": decisions, "policy_s": pol, "wam_s": wam}


def one_eval(run: Path, workers: int, episodes: int, replan: int, envs: int, tmp: Path) -> dict:
    from worldpilot.eval.suite import evaluate

    out = tmp / f"{run.name}-w{workers}"
    t0 = time.perf_counter()
    evaluate(str(run), out, episodes=episodes, workers=workers, envs_per_worker=envs, replan_every=replan, videos=0,
             progress=False)
    wall = time.perf_counter() - t0
    recs = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return {"arm": run.name, "workers": workers, "wall_s": wall, **_split(recs)}


def render_ablation(run: Path, episodes: int, replan: int, envs: int) -> dict:
    """`full` in this process, every frame rendered vs only the frames a decision reads: seconds and sameness."""
    import torch

    from worldpilot.eval.rollout import AXES, LEVELS, RolloutSettings, plan_episodes, run_episodes
    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.tabletop import TASKS

    torch.set_num_threads(1)
    policy = Policy.from_checkpoint(run)
    specs = plan_episodes(list(TASKS), ["id", *AXES], LEVELS[::2], episodes=episodes)
    res = {}
    for every in (True, False):
        settings = RolloutSettings(replan_every=replan, envs=envs, record_actions=True, render_every_step=every)
        t0 = time.perf_counter()
        recs = {r["key"]: (r["actions"], r["success"]) for r in run_episodes(policy, specs, settings)}
        res["every" if every else "needed"] = (time.perf_counter() - t0, recs)
    return {"episodes": len(specs), "every_frame_s": res["every"][0], "needed_frames_s": res["needed"][0],
            "same_episodes": res["every"][1] == res["needed"][1]}


def report(rows: list[dict], fl: dict, abl: dict | None, cores: int) -> str:
    lines = [f"Simulator floor (this process): physics {fl['physics']['wall_ms']:.2f} ms/step, physics + 2 renders "
             f"{fl['render']['wall_ms']:.2f} ms/step (CPU {fl['render']['cpu_ms']:.2f}).", "",
             "| arm | workers | episodes | steps | wall s | episodes/s | steps/s | floor steps/s | % of floor | "
             "min per 1,000 episodes | policy s (WAM s) | physics s | render s | rest s |",
             "| --- | ---: |" + " ---: |" * 12]
    for r in rows:
        flo = min(r["workers"], cores) * 1e3 / fl["render"]["wall_ms"]
        sps = r["steps"] / r["wall_s"]
        phys = r["steps"] * fl["physics"]["wall_ms"] / 1e3 / r["workers"]
        rend = (r["decisions"] + r["episodes"]) * (fl["render"]["wall_ms"] - fl["physics"]["wall_ms"]) / 1e3 / r["workers"]
        pol = r["policy_s"] / r["workers"]
        lines.append(f"| {r['arm']} | {r['workers']} | {r['episodes']} | {r['steps']} | {r['wall_s']:.1f} | "
                     f"{r['episodes'] / r['wall_s']:.2f} | {sps:.0f} | {flo:.0f} | {100 * sps / flo:.0f} | "
                     f"{1000 / (r['episodes'] / r['wall_s']) / 60:.1f} | {pol:.1f} ({r['wam_s'] / r['workers']:.1f}) | "
                     f"{phys:.1f} | {rend:.1f} | {r['wall_s'] - pol - phys - rend:.1f} |")
    lines += ["", "(policy, physics, render and rest are per worker: the seconds of one worker's wall time.)"]
    if abl:
        lines += ["", f"`full`, one process, {abl['episodes']} episodes: every frame rendered {abl['every_frame_s']:.1f} s, "
                      f"only the frames a decision reads {abl['needed_frames_s']:.1f} s "
                      f"({abl['every_frame_s'] / abl['needed_frames_s']:.2f}x); the same episodes: "
                      f"{abl['same_episodes']}."]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", type=Path, default=Path("runs/demo/runs/baseline"))
    p.add_argument("--full", type=Path, default=Path("runs/demo/runs/full"))
    p.add_argument("--episodes", type=int, default=4, help="episodes per (axis, level) cell")
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    p.add_argument("--replan", type=int, default=2, help="replan interval (the demo's)")
    p.add_argument("--envs", type=int, default=16, help="envs per worker (the demo's)")
    p.add_argument("--floor-steps", type=int, default=3000)
    p.add_argument("--ablation-episodes", type=int, default=1, help="episodes per cell of the render ablation "
                                                                     "(0: skip it)")
    p.add_argument("--out", type=Path, default=Path("runs/eval-throughput"))
    args = p.parse_args()
    for run in (args.baseline, args.full):
        if not (run / "checkpoint" / "config.json").is_file():
            sys.exit(f"eval_throughput: {run}: expected a training run directory (RUN/checkpoint/config.json)")
    workers = [int(w) for w in args.workers.split(",")]
    cores = os.cpu_count() or 1
    fl = floor(args.floor_steps)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w in workers:
            for run in (args.baseline, args.full):
                rows.append(one_eval(run, w, args.episodes, args.replan, args.envs, Path(tmp)))
                print(rows[-1], flush=True)
    abl = render_ablation(args.full, args.ablation_episodes, args.replan, args.envs) if args.ablation_episodes else None
    text = report(rows, fl, abl, cores)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "eval_throughput.md").write_text(text)
    (args.out / "eval_throughput.json").write_text(json.dumps({"floor": fl, "rows": rows, "ablation": abl}, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

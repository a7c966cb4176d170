"""Evaluation throughput against the simulator's own floor, measured in one run (issue "evaluation at the simulator's
speed").

    python benchmarks/eval_throughput.py --baseline runs/demo/runs/baseline --full runs/demo/runs/full \
        [--episodes 4] [--workers 1,2] [--replan 2] [--envs 1,16] [--sweep 1,4,8,16,32] [--loose 16] \
        [--scale 1,4,16] [--out runs/eval-throughput]

For `baseline` and `full` at each worker count and each batch (`--envs`: env slots a worker steps in lockstep; 1 is
the serial loop, one batch-1 policy call per episode decision): `worldpilot eval`'s own `evaluate` on every axis
(EPISODES per (axis, level) cell, the unperturbed group included), its wall time, episodes and simulator steps per
second, the policy calls and their mean batch, and the time split into the policy's calls (VLA and WAM, from the
episodes' own timing rows; a batched call counted once), physics and rendering (the steps and the rendered frames at
the costs the floor measures), and the rest. The start-up (spawning the workers, loading the policy, building an
env, the warm-up call: an evaluation of one 1-step episode) is measured at each worker count, and the minutes per
1,000 episodes are given both as measured (this run's start-up spread over its episodes) and with the start-up paid
once over 1,000. The floor is the simulator alone in this process, the same scripted-expert steps with both cameras
rendered at every step and without rendering, scaled by the number of workers (at most the cores).

Then, in this process (one worker, `full`): the policy's call cost by batch size on real observations; the same
`full` episodes at each `--sweep` batch with the synchronised replanning (every live slot replans in one call, the
default) and, at `--loose`, without it (a finished slot starts its next episode at once and the slots drift into
several phases): seconds, calls, and whether the episodes are those of batch 1; and the render ablation
(every frame rendered vs only the frames a decision reads). With --scale F1,F2,..: `full` at EPISODES x F per cell
(the largest --envs) at each worker count: wall seconds, seconds per episode against the smallest size's (1.00:
linear) and each size's speed-up of the most workers over one. Writes OUT/eval_throughput.md and .json.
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
    """Steps, decisions, policy calls and the policy's seconds of an evaluation's episodes (a batched call counted
    once: each of its B rows carries 1/B of it)."""
    steps = sum(r["steps"] for r in records)
    decisions = sum(r["decisions"] for r in records)
    pol = wam = calls = 0.0
    for r in records:
        t = r.get("timing") or {}
        for total, w, b in zip(t.get("total_ms", []), t.get("wam_ms", []), t.get("batch_size", [])):
            pol += total / 1e3 / b
            wam += (w if w == w else 0.0) / 1e3 / b  # NaN: no WAM
            calls += 1 / b
    return {"episodes": len(records), "steps": steps, "decisions": decisions, "calls": round(calls), "policy_s": pol,
            "wam_s": wam}


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the joined eval workers): on a machine other jobs
    share, the wall time says how long the evaluation waited for a core, this what it did."""
    import resource

    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def one_eval(run: Path, workers: int, episodes: int, replan: int, envs: int, tmp: Path) -> dict:
    from worldpilot.eval.suite import EvalRun, evaluate

    out = tmp / f"{run.name}-w{workers}-b{envs}"
    t0, c0, load0 = time.perf_counter(), _cpu_s(), os.getloadavg()[0]
    evaluate(str(run), EvalRun(out=out, episodes=episodes, workers=workers, envs_per_worker=envs, replan_every=replan,
                               videos=0, no_progress=True))
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    recs = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return {"arm": run.name, "workers": workers, "envs": envs, "wall_s": wall, "cpu_s": cpu,
            "load_1m": [load0, os.getloadavg()[0]], **_split(recs),
            "successes": sum(bool(r["success"]) for r in recs),
            "outcomes": {r["key"]: [bool(r["success"]), r["steps"]] for r in recs}}


def startup(run: Path, workers: int, replan: int, tmp: Path) -> float:
    """Seconds of an evaluation of one 1-step episode per worker: the fixed cost every evaluation pays (spawning,
    imports, loading the policy and its WAM, an env, the warm-up call, the report)."""
    from worldpilot.eval.suite import EvalRun, evaluate

    t0 = time.perf_counter()
    evaluate(str(run), EvalRun(out=tmp / f"startup-{run.name}-w{workers}", episodes=workers, axes=("camera",),
                               levels=(1,), no_id=True, workers=workers, envs_per_worker=1, replan_every=replan,
                               videos=0, max_steps=1, no_progress=True))
    return time.perf_counter() - t0


def call_cost(run: Path, batches: list[int], reps: int = 20) -> dict:
    """ms per `infer_batch` call at each batch size, on observations of reset scenes (one thread, as a worker)."""
    import numpy as np
    import torch

    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.tabletop import TASKS, TabletopEnv

    torch.set_num_threads(1)
    policy = Policy.from_checkpoint(run)
    k, a = policy.metadata["action_horizon"], policy.metadata["action_dim"]
    tasks = list(TASKS)
    envs = {t: TabletopEnv(t, image_size=policy.image_size) for t in tasks}
    obs = [envs[tasks[i % len(tasks)]].reset(seed=i)[0] for i in range(max(batches))]
    for e in envs.values():
        e.close()
    rng = np.random.default_rng(0)
    out = {}
    for b in batches:
        noise = rng.standard_normal((b, k, a), dtype=np.float32)
        policy.infer_batch(obs[:b], noise=noise, streams=[str(i) for i in range(b)])  # warm
        t0 = time.perf_counter()
        for _ in range(reps):
            policy.infer_batch(obs[:b], noise=noise, streams=[str(i) for i in range(b)])
        ms = 1e3 * (time.perf_counter() - t0) / reps
        out[b] = {"call_ms": ms, "per_sample_ms": ms / b}
    return out


def batch_sweep(run: Path, episodes: int, replan: int, batches: list[int], loose: int) -> list[dict]:
    """`full` in this process on the same episodes at each batch (synchronised) and at `loose` unsynchronised:
    seconds, calls, and how far each episode is from batch 1's (how many have its success and steps; the largest
    difference of the first chunk's actions, which act on the same reset scene)."""
    import numpy as np
    import torch

    from worldpilot.eval.rollout import AXES, LEVELS, RolloutSettings, plan_episodes, run_episodes
    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.tabletop import TASKS

    torch.set_num_threads(1)
    policy = Policy.from_checkpoint(run)
    specs = plan_episodes(list(TASKS), ["id", *AXES], LEVELS[::2], episodes=episodes)
    rows, ref = [], None
    for b, aligned in [(b, True) for b in batches] + ([(loose, False)] if loose else []):
        settings = RolloutSettings(replan_every=replan, envs=b, record_actions=True, aligned=aligned)
        t0, c0 = time.perf_counter(), time.process_time()
        recs = {r["key"]: r for r in run_episodes(policy, specs, settings)}
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        ref = ref or recs  # the first row is batch 1 (main() puts it first)
        # the first chunk acts on the same reset scene at every batch: what differs there is float rounding alone
        diff = max(float(np.max(np.abs(np.asarray(r["actions"][:replan]) - np.asarray(ref[k]["actions"][:replan]))))
                   for k, r in recs.items())
        rows.append({"envs": b, "aligned": aligned, "wall_s": wall, "cpu_s": cpu, **_split(list(recs.values())),
                     "successes": sum(bool(r["success"]) for r in recs.values()),
                     "same_outcomes": sum((r["success"], r["steps"]) == (ref[k]["success"], ref[k]["steps"])
                                          for k, r in recs.items()),
                     "first_chunk_diff": diff})
        print(rows[-1], flush=True)
    return rows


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


def report(rows: list[dict], fl: dict, abl: dict | None, cores: int, starts: dict, cost: dict | None,
           sweep: list[dict] | None, meta: dict | None = None) -> str:
    head = [f"{meta['date']}, {meta['cpu']} ({meta['cores']} cores): `{meta['command']}`", ""] if meta else []
    lines = head + [f"Simulator floor (this process): physics {fl['physics']['wall_ms']:.2f} ms/step, physics + 2 renders "
             f"{fl['render']['wall_ms']:.2f} ms/step (CPU {fl['render']['cpu_ms']:.2f}).", "",
             "Start-up (an evaluation of one 1-step episode a worker): " +
             ", ".join(f"{w} worker{'s' if w > 1 else ''} {t:.1f} s" for w, t in starts.items()) + ".", "",
             "| arm | workers | envs (batch) | episodes | steps | wall s | episodes/s | steps/s | floor steps/s | "
             "% of floor | min per 1,000 episodes | ... start-up paid once | policy calls (mean batch) | "
             "policy s (WAM s) | physics s | render s | rest s | CPU s | % of floor per CPU-second | load |",
             "| --- | ---: |" + " ---: |" * 18]
    for r in rows:
        flo = min(r["workers"], cores) * 1e3 / fl["render"]["wall_ms"]
        sps = r["steps"] / r["wall_s"]
        phys = r["steps"] * fl["physics"]["wall_ms"] / 1e3 / r["workers"]
        rend = (r["decisions"] + r["episodes"]) * (fl["render"]["wall_ms"] - fl["physics"]["wall_ms"]) / 1e3 / r["workers"]
        pol = r["policy_s"] / r["workers"]
        start = starts[r["workers"]]
        once = (start + (r["wall_s"] - start) * 1000 / r["episodes"]) / 60
        lines.append(f"| {r['arm']} | {r['workers']} | {r['envs']} | {r['episodes']} | {r['steps']} | {r['wall_s']:.1f} | "
                     f"{r['episodes'] / r['wall_s']:.2f} | {sps:.0f} | {flo:.0f} | {100 * sps / flo:.0f} | "
                     f"{1000 / (r['episodes'] / r['wall_s']) / 60:.1f} | {once:.1f} | "
                     f"{r['calls']} ({r['decisions'] / max(r['calls'], 1):.1f}) | {pol:.1f} ({r['wam_s'] / r['workers']:.1f}) | "
                     f"{phys:.1f} | {rend:.1f} | {r['wall_s'] - pol - phys - rend:.1f} | {r['cpu_s']:.0f} | "
                     f"{100 * (r['steps'] / r['cpu_s']) / (1e3 / fl['render']['cpu_ms']):.0f} | "
                     f"{r['load_1m'][0]:.1f}-{r['load_1m'][1]:.1f} |")
    lines += ["", "(policy, physics, render and rest are per worker: the seconds of one worker's wall time. CPU s: "
                  "the evaluation's processes' CPU seconds; % of floor per CPU-second: its steps per CPU-second over "
                  "the floor's; load: the 1-minute load average at its start and end, on "
                  f"{cores} cores.)"]
    same = _same_outcomes(rows)
    if same:
        lines += ["", "Batch against serial, the same episodes: " + "; ".join(same) + "."]
    if cost:
        lines += ["", "`full`'s policy call by batch (one thread, reset scenes): " +
                  ", ".join(f"B {b}: {c['call_ms']:.1f} ms ({c['per_sample_ms']:.1f} a sample)" for b, c in cost.items())
                  + "."]
    if sweep:
        lines += ["", "`full`, one process, the same episodes at each batch:", "",
                  "| envs (batch) | replanning | episodes | steps | wall s | CPU s | steps/s | policy calls (mean batch) | "
                  "policy s | successes | episodes with batch 1's success and steps | largest first-chunk action difference to batch 1 |",
                  "| ---: | --- |" + " ---: |" * 10]
        for r in sweep:
            lines.append(f"| {r['envs']} | {'synchronised' if r['aligned'] else 'unsynchronised'} | {r['episodes']} | "
                         f"{r['steps']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {r['steps'] / r['wall_s']:.0f} | "
                         f"{r['calls']} ({r['decisions'] / max(r['calls'], 1):.1f}) | {r['policy_s']:.1f} | "
                         f"{r['successes']} | {r['same_outcomes']} of {r['episodes']} | {r['first_chunk_diff']:.1e} |")
    if abl:
        lines += ["", f"`full`, one process, {abl['episodes']} episodes: every frame rendered {abl['every_frame_s']:.1f} s, "
                      f"only the frames a decision reads {abl['needed_frames_s']:.1f} s "
                      f"({abl['every_frame_s'] / abl['needed_frames_s']:.2f}x); the same episodes: "
                      f"{abl['same_episodes']}."]
    return "\n".join(lines) + "\n"


def scale_report(rows: list[dict]) -> str:
    """The --scale table: `full`'s wall time by size and workers, per episode against the smallest size's, and the
    speed-up of the most workers over one at each size (every size ran at every worker count)."""
    sizes, workers = sorted({r["episodes"] for r in rows}), sorted({r["workers"] for r in rows})
    wall = {(r["episodes"], r["workers"]): r["wall_s"] for r in rows}
    vs_one = len(workers) > 1 and workers[0] == 1
    lines = [f"`full` by evaluation size (all axes, {max(r['envs'] for r in rows)} envs a worker):", "",
             "| episodes (x cell size) | " + " | ".join(f"{w} worker{'s' if w > 1 else ''}: wall s (s/episode vs "
                                                       "smallest)" for w in workers) +
             (f" | {workers[-1]} workers vs 1 |" if vs_one else " |"),
             "| ---: |" + " ---: |" * (len(workers) + vs_one)]
    for n in sizes:
        cells = [f"{wall[n, w]:.1f} ({(wall[n, w] / n) / (wall[sizes[0], w] / sizes[0]):.2f})" for w in workers]
        if vs_one:
            cells.append(f"{wall[n, 1] / wall[n, workers[-1]]:.2f}x")
        lines.append(f"| {n} (x{n // sizes[0]}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _same_outcomes(rows: list[dict]) -> list[str]:
    """For each (arm, workers, batch > 1) row with a batch-1 row beside it: how many episodes have its success and
    steps."""
    out = []
    for r in rows:
        ref = next((x for x in rows if (x["arm"], x["workers"], x["envs"]) == (r["arm"], r["workers"], 1)), None)
        if ref is None or r["envs"] == 1:
            continue
        n = sum(ref["outcomes"].get(k) == v for k, v in r["outcomes"].items())
        out.append(f"{r['arm']} at {r['workers']} worker(s), batch {r['envs']}: {n} of {len(r['outcomes'])}")
    return out


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", type=Path, default=Path("runs/demo/runs/baseline"))
    p.add_argument("--full", type=Path, default=Path("runs/demo/runs/full"))
    p.add_argument("--episodes", type=int, default=4, help="episodes per (axis, level) cell")
    p.add_argument("--workers", type=_ints, default=[1, 2], help="comma-separated worker counts")
    p.add_argument("--replan", type=int, default=2, help="replan interval (the demo's)")
    p.add_argument("--envs", type=_ints, default=[1, 16], help="comma-separated envs per worker (the batch) of the "
                   "main table; 1 is the serial loop (16: the demo's)")
    p.add_argument("--sweep", type=_ints, default=[1, 4, 8, 16, 32], help="batches of the one-process sweep of "
                   "`full` (batch 1 first; empty: skip it)")
    p.add_argument("--loose", type=int, default=16, help="the sweep's batch that also runs unsynchronised (0: none)")
    p.add_argument("--sweep-episodes", type=int, default=2, help="episodes per cell of the sweep (some must start "
                   "when others end, or there is nothing to synchronise)")
    p.add_argument("--scale", type=_ints, default=[], help="comma-separated size factors: `full` at EPISODES x F per "
                   "cell at each worker count (e.g. 1,4,16; empty: skip)")
    p.add_argument("--floor-steps", type=int, default=3000)
    p.add_argument("--ablation-episodes", type=int, default=1, help="episodes per cell of the render ablation "
                                                                     "(0: skip it)")
    p.add_argument("--out", type=Path, default=Path("runs/eval-throughput"))
    args = p.parse_args()
    for run in (args.baseline, args.full):
        if not (run / "checkpoint" / "config.json").is_file():
            sys.exit(f"eval_throughput: {run}: expected a training run directory (RUN/checkpoint/config.json)")
    cores = os.cpu_count() or 1
    fl = floor(args.floor_steps)
    rows, starts = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            starts[w] = startup(args.full, w, args.replan, Path(tmp))
            print({"workers": w, "startup_s": starts[w]}, flush=True)
            for run in (args.baseline, args.full):
                for envs in args.envs:
                    rows.append(one_eval(run, w, args.episodes, args.replan, envs, Path(tmp)))
                    print({k: v for k, v in rows[-1].items() if k != "outcomes"}, flush=True)
        scaled = []
        for f in sorted(set(args.scale)):
            for w in args.workers:
                scaled.append(one_eval(args.full, w, args.episodes * f, args.replan, max(args.envs), Path(tmp) / f"x{f}"))
                print({k: v for k, v in scaled[-1].items() if k != "outcomes"}, flush=True)
    sweep = sorted(set(args.sweep), key=lambda b: (b != 1, b))
    cost = call_cost(args.full, sweep) if sweep else None
    sw = batch_sweep(args.full, args.sweep_episodes, args.replan, sweep, args.loose) if sweep else None
    abl = render_ablation(args.full, args.ablation_episodes, args.replan, max(args.envs)) if args.ablation_episodes else None
    from worldpilot.experiments.study_export import machine

    meta = {"date": time.strftime("%Y-%m-%d %H:%M %Z"), "command": " ".join(sys.argv), "cores": cores,
            "cpu": machine()["cpu"]}
    text = report(rows, fl, abl, cores, starts, cost, sw, meta)
    if scaled:
        text += "\n" + scale_report(scaled)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "eval_throughput.md").write_text(text)
    (args.out / "eval_throughput.json").write_text(json.dumps(
        {**meta, "floor": fl, "startup_s": starts, "rows": rows, "call_cost": cost, "sweep": sw, "ablation": abl,
         "scale": [{k: v for k, v in r.items() if k != "outcomes"} for r in scaled]},
        indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

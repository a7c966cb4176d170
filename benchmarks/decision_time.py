"""Batch-1 decision time of a demo's `baseline` and `full`, and of `full` with `--wam-overlap`, measured in one run.

    python benchmarks/decision_time.py --demo runs/demo [--repeats 15] [--out runs/decision_time.md]

What one robot waits per decision on this machine: `Policy.infer` on real observations (two reset scenes of each
tabletop task, the same noise for every arm), one torch thread per Python thread, the arms interleaved repeat by
repeat so a busy machine slows them alike. `full --wam-overlap` runs the WAM on a second thread while the policy's
own encoder reads the frames; its actions are checked equal to `full`'s on every observation. Prints a markdown
table (median, p95, mean ms, mean against `baseline`) and writes it to --out.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demo", type=Path, default=Path("runs/demo"), help="a `worldpilot demo` output directory")
    p.add_argument("--repeats", type=int, default=15, help="passes over the observations, per arm")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    for arm in ("baseline", "full"):
        if not (args.demo / "runs" / arm / "checkpoint" / "config.json").is_file():
            sys.exit(f"decision_time: {args.demo}/runs/{arm}: expected a training run (RUN/checkpoint/config.json)")
    import numpy as np
    import torch

    from worldpilot.experiments.study_export import machine
    from worldpilot.runtime.policy import Policy
    from worldpilot.runtime.prior_plan import PriorPlan
    from worldpilot.sim.tabletop import TASKS, TabletopEnv

    torch.set_num_threads(1)
    runs = args.demo / "runs"
    arms = {"baseline": Policy.from_checkpoint(runs / "baseline"), "full": Policy.from_checkpoint(runs / "full"),
            "full --wam-overlap": Policy.from_checkpoint(runs / "full", plan=PriorPlan(overlap=True))}
    obs = []
    for i, task in enumerate(TASKS):
        env = TabletopEnv(task, image_size=arms["baseline"].image_size)
        obs += [env.reset(seed=i)[0], env.reset(seed=100 + i)[0]]
        env.close()
    k, a = arms["full"].metadata["action_horizon"], arms["full"].metadata["action_dim"]
    noise = np.random.default_rng(0).standard_normal((len(obs), k, a), dtype=np.float32)
    same = all(np.array_equal(arms["full"].infer(o, noise=n)["actions"],
                              arms["full --wam-overlap"].infer(o, noise=n)["actions"]) for o, n in zip(obs, noise))
    for pol in arms.values():  # warm
        for o, n in zip(obs, noise):
            pol.infer(o, noise=n)
    ms: dict[str, list[float]] = {name: [] for name in arms}
    for _ in range(args.repeats):
        for name, pol in arms.items():
            for o, n in zip(obs, noise):
                t = time.perf_counter()
                pol.infer(o, noise=n)
                ms[name].append(1e3 * (time.perf_counter() - t))
    base = float(np.mean(ms["baseline"]))
    stamp = f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine()['cpu']} ({os.cpu_count()} cores)"
    lines = [f"Batch-1 decision time ({stamp}; `python benchmarks/decision_time.py --demo {args.demo} --repeats "
             f"{args.repeats}`; {len(ms['baseline'])} decisions per arm):", "",
             "| arm | p50 ms | p95 ms | mean ms | vs baseline |", "| --- | ---: | ---: | ---: | ---: |"]
    lines += [f"| {name} | {np.median(v):.1f} | {np.percentile(v, 95):.1f} | {np.mean(v):.1f} | {np.mean(v) / base:.2f}x |"
              for name, v in ms.items()]
    lines += ["", f"`full --wam-overlap`'s actions equal `full`'s on every observation: {same}"]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

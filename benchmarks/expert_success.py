"""Scripted-expert success per task: prints a Markdown table (seeds, successes, rate, mean steps).

    python benchmarks/expert_success.py --seeds 50 [--noise 0.2] [--tasks pick_place stack] [--axis layout --level 3]
"""

import argparse
import time

import numpy as np

import worldpilot.sim  # noqa: F401  (headless GL defaults)
from worldpilot.sim.perturbations import Perturbation
from worldpilot.sim.tabletop import TASKS, TabletopEnv, make_expert


def run_task(task: str, seeds: int, noise: float, perturbation, verbose: bool) -> tuple[int, list[int], list[int]]:
    env = TabletopEnv(task, perturbation=perturbation)
    expert = make_expert(env, noise=noise, seed=0)
    successes, steps, failed = 0, [], []
    for seed in range(seeds):
        obs, info = env.reset(seed=seed)
        expert.reset()
        done = False
        while not done:
            expert.act(obs)
            obs, _, terminated, truncated, info = env.step(expert.last_executed)
            done = terminated or truncated
        successes += int(info["success"])
        steps.append(info["steps"])
        if not info["success"]:
            failed.append(seed)
            if verbose:
                print(f"  {task} seed {seed} failed in phase {expert.phase}: {obs['instruction']}")
    env.close()
    return successes, steps, failed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    ap.add_argument("--axis", default=None)
    ap.add_argument("--level", type=int, default=0)
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    pert = Perturbation(args.axis, args.level, seed=0) if args.axis else None
    t0 = time.time()
    print("| task | seeds | successes | rate | mean steps (max) |\n| --- | --- | --- | --- | --- |")
    total = 0
    for task in args.tasks:
        ok, steps, _ = run_task(task, args.seeds, args.noise, pert, args.verbose)
        total += ok
        print(f"| {task} | {args.seeds} | {ok} | {ok / args.seeds:.0%} | {np.mean(steps):.1f} ({TASKS[task].max_steps}) |")
    n = args.seeds * len(args.tasks)
    print(f"\nall: {total}/{n} = {total / n:.1%}  (noise={args.noise}, axis={args.axis}, level={args.level}, "
          f"{time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()

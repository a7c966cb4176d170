"""Scripted-expert success per task: prints a Markdown table (seeds, successes, rate, mean steps, sim speed).

    python benchmarks/expert_success.py --seeds 50 [--noise 0.2] [--tasks pick_place stack] [--axis layout --level 3]
    python benchmarks/expert_success.py --suite metaworld --seeds 50 --noise 0.2 [--tasks reach-v3 push-v3] [--no-render]

`--suite metaworld` runs Metaworld's own scripted policies on MT10 (or --tasks, any of the 50); door-open and
peg-insert-side with the project's two fixes unless --unpatched (worldpilot/sim/metaworld/expert.py). `--no-render` steps
physics only (the experts read the simulator state, not pixels) and times the two camera renders separately.
Speed columns: ms per control step (physics, plus both 64 x 64 renders unless --no-render) and ms for the two
renders of one observation.
"""

import argparse
import time

import numpy as np

import worldpilot.sim  # noqa: F401  (headless GL defaults)
from worldpilot.sim.perturbations import Perturbation
from worldpilot.sim.rollout import Rollout
from worldpilot.sim.suites import SUITE_NAMES, get_suite


def run_task(suite, task: str, seeds: int, noise: float, perturbation, verbose: bool,
             render: bool = True, unpatched: bool = False) -> tuple[int, list[int], list[int], float, float, int]:
    """-> successes, steps per episode, failed seeds, ms per control step, ms per observation render, max steps."""
    env = suite.make_env(task, perturbation=perturbation)
    expert = suite.make_expert(env, noise=noise, seed=0, **({"patched": False} if unpatched else {}))
    successes, steps, failed, step_s, n_steps = 0, [], [], 0.0, 0
    for seed in range(seeds):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        episode = Rollout(env, expert, obs if render else None)  # the one expert loop (worldpilot/sim/rollout.py)
        t0 = time.perf_counter()
        for _ in episode:
            pass
        step_s += time.perf_counter() - t0
        n_steps += episode.t
        successes += int(episode.success)
        steps.append(episode.t)
        if not episode.success:
            failed.append(seed)
            if verbose:
                print(f"  {task} seed {seed} failed in phase {expert.phase}: {obs['instruction']}")
    t0 = time.perf_counter()
    for _ in range(20):
        env._obs()
    render_ms = (time.perf_counter() - t0) / 20 * 1e3
    env.close()
    return successes, steps, failed, step_s / max(n_steps, 1) * 1e3, render_ms, env.max_steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="tabletop", choices=list(SUITE_NAMES))
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--tasks", nargs="*", default=None, help="default: the suite's default tasks (MT10 for metaworld)")
    ap.add_argument("--axis", default=None)
    ap.add_argument("--level", type=int, default=0)
    ap.add_argument("--no-render", action="store_true", help="physics only while stepping (see above)")
    ap.add_argument("--unpatched", action="store_true", help="metaworld: Metaworld's policies without the two fixes")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    suite = get_suite(args.suite)
    tasks = suite.check_tasks(args.tasks or suite.default_tasks)
    pert = Perturbation(args.axis, args.level, seed=0) if args.axis else None
    t0 = time.time()
    print("| task | seeds | successes | rate | mean steps (max) | ms / step | ms / render |\n"
          "| --- | --- | --- | --- | --- | --- | --- |")
    total = 0
    for task in tasks:
        ok, steps, failed, step_ms, render_ms, max_steps = run_task(suite, task, args.seeds, args.noise, pert, args.verbose,
                                                         render=not args.no_render, unpatched=args.unpatched)
        total += ok
        print(f"| {task} | {args.seeds} | {ok} | {ok / args.seeds:.0%} | {np.mean(steps):.1f} ({max_steps}) | "
              f"{step_ms:.2f} | {render_ms:.2f} |", flush=True)
        if failed and args.verbose:
            print(f"  failed seeds: {failed}")
    n = args.seeds * len(tasks)
    print(f"\nall: {total}/{n} = {total / n:.1%}  (suite={args.suite}, noise={args.noise}, axis={args.axis}, "
          f"level={args.level}, render={not args.no_render}, {time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()

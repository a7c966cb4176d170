"""The LIBERO-Object scripted expert's success per task (docs/libero.md), on physics only (no rendering).

    MUJOCO_GL=egl nice -n 10 .venv/bin/python benchmarks/libero_expert.py --episodes 10 [--noise 0.0] [--tasks ...]
    ... benchmarks/libero_expert.py --episodes 5 --perturbation robot:3     # on a perturbed start (axis:level)
    ... benchmarks/libero_expert.py --episodes 3 --perturbation layout:5 --libero-axes worldpilot   # earlier mechanisms

Episode e of a task starts from the benchmark's initial state e (of 50) with seed e; the expert runs until LIBERO's
goal check passes or the suite's 280 steps are used up. Prints one line per task and the mean.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def run_task(task: str, episodes: int, noise: float, verbose: bool = False, perturbation=None,
             axes: str = "official") -> dict:
    from worldpilot.sim.libero import LiberoEnv
    from worldpilot.sim.libero.expert import make_expert
    from worldpilot.sim.rollout import Rollout

    env = LiberoEnv(task, image_size=8, perturbation=perturbation, axes=axes)
    wins, steps, phases = 0, [], []
    for e in range(episodes):
        env.reset(seed=e, options={"init_state": e % len(env.init_states)})
        expert = make_expert(env, noise=noise, seed=e)
        episode = Rollout(env, expert)  # physics only, until LIBERO's goal check or the step limit
        for _ in episode:
            pass
        ok = episode.success
        t = episode.t - 1
        wins += ok
        steps.append(t + 1)
        phases.append(expert.phase)
        if verbose:
            print(f"  {task} ep {e}: {'ok' if ok else 'FAIL'} steps {t + 1} phase {expert.phase}", flush=True)
    env.close()
    return {"task": task, "success": wins / episodes, "episodes": episodes, "mean_steps": float(np.mean(steps)),
            "end_phases": phases}


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from worldpilot.sim.libero.tasks import DEFAULT_TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--noise", type=float, default=0.0)
    p.add_argument("--tasks", default=None, help="comma-separated; LIBERO-Object's 10 when omitted")
    p.add_argument("--perturbation", default=None, help="axis:level, e.g. robot:3 (perturbation seed 0)")
    p.add_argument("--libero-axes", default="official", choices=["official", "worldpilot"],
                   help="the seeded axes' mechanisms: LIBERO-Plus's own, or the earlier ones")
    p.add_argument("--verbose", action="store_true")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args()
    tasks = args.tasks.split(",") if args.tasks else list(DEFAULT_TASKS)
    pert = None
    if args.perturbation:
        from worldpilot.sim.perturbations import Perturbation

        axis, level = args.perturbation.split(":")
        pert = Perturbation(axis, int(level), 0)
    t0, rows = time.time(), []
    for task in tasks:
        r = run_task(task, args.episodes, args.noise, args.verbose, pert, args.libero_axes)
        rows.append(r)
        print(f"{task.split('/', 1)[1]:<60} {100 * r['success']:5.1f} %  mean steps {r['mean_steps']:.0f}", flush=True)
    print(f"mean {100 * np.mean([r['success'] for r in rows]):.1f} % over {len(rows)} tasks x {args.episodes} episodes "
          f"(noise {args.noise}, perturbation {args.perturbation}, axes {args.libero_axes}); {time.time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()

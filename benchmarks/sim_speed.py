"""Tabletop env throughput: env steps per second with both 64 x 64 cameras rendered every step, one process.

    python benchmarks/sim_speed.py [--steps 2000] [--task pick_place] [--size 64] [--perturbation noise:3]

Prints wall-clock and process-CPU rates (CPU time is the fairer figure on a shared machine) and the split
between physics and rendering. Actions come from the scripted expert so contacts and grasps are exercised.
"""

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco

from worldpilot.sim.perturbations import Perturbation
from worldpilot.sim.tabletop import TabletopEnv, make_expert
from worldpilot.sim.tabletop import scene as S


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--perturbation", default=None, help="axis:level, e.g. noise:3")
    args = ap.parse_args()
    pert = None
    if args.perturbation:
        axis, level = args.perturbation.split(":")
        pert = Perturbation(axis, int(level), 0)
    env = TabletopEnv(args.task, image_size=args.size, perturbation=pert)
    expert = make_expert(env, noise=0.2, seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(20):  # warm-up (GL context, caches)
        obs, *_ = env.step(expert.act_pair(obs)[0])
    seed, n_resets = 1, 0
    obs, _ = env.reset(seed=seed)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(args.steps):
        obs, _, terminated, truncated, _ = env.step(expert.act_pair(obs)[0])
        if terminated or truncated:
            seed, n_resets = seed + 1, n_resets + 1
            obs, _ = env.reset(seed=seed)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    # Split: physics alone and rendering alone, on the current state.
    n = 200
    c = time.process_time()
    for _ in range(n):
        for _ in range(S.N_SUBSTEPS):
            mujoco.mj_step(env.model, env.data)
    physics = (time.process_time() - c) / n
    c = time.process_time()
    for _ in range(n):
        env._obs()
    render = (time.process_time() - c) / n
    env.close()
    print(f"task {args.task}, {args.size}x{args.size}, 2 cameras, {S.N_SUBSTEPS} x {S.TIMESTEP * 1e3:.0f} ms physics "
          f"per 10 Hz step, perturbation {args.perturbation}")
    print(f"{args.steps} steps ({n_resets} resets): {args.steps / wall:.0f} steps/s wall, "
          f"{args.steps / cpu:.0f} steps/s per CPU-second")
    print(f"per step (CPU): physics {physics * 1e3:.2f} ms, observation (2 renders + state) {render * 1e3:.2f} ms")


if __name__ == "__main__":
    main()

"""What every suite's grounding set shares (worldpilot/sim/grounding.py: the tabletop's and the format;
worldpilot/sim/metaworld/grounding.py: Metaworld's): the seeds, the shard size and mix, and the loop that builds
one shard from a suite's scene, trajectory, label and geometry functions."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from worldpilot.sim.rollout import start_expert

SEED_BASE = 10**9  # scene seeds start here, far from those of `collect` and `eval`
SHARD = 2000  # scenes per shard
GEOMETRY_DIM = 14  # [target - tcp (3), goal - tcp (3), sin 4θ, cos 4θ, target (3), goal (3)]
TRAJ_SHARE = 0.5  # of each shard: frames of noisy expert episodes (the states the policy meets), not placed hands
TRAJ_EVERY = 3  # every 3rd frame of an episode (neighbouring frames are near copies)
TRAJ_NOISE = 0.3  # std of the executed-action noise (collect uses 0.2): a little wider than the demonstrations


@dataclass(frozen=True)
class ShardKinds:
    """What a suite's grounding set does per scene: `scene(env, rng, seed)` lays out a placed-hand scene;
    `trajectory(envs, tasks, n, seed, index)` yields (task, env) along expert episodes; `label(env, grid)` ->
    images, heat, fine; `geometry(env)` -> (14,); `has_goal(task)` -> bool; `traj_share`: the share of expert
    frames (LIBERO's set is all expert frames)."""

    scene: Callable
    trajectory: Callable
    label: Callable
    geometry: Callable
    has_goal: Callable
    traj_share: float = TRAJ_SHARE


def build_shard(envs: dict, kinds: ShardKinds, index: int, n: int, seed: int, grid: int, tasks: list[str],
                shard_size: int = SHARD) -> dict:
    """One shard from `envs` (task -> env, closed here): (1 - traj_share) placed-hand scenes, then expert frames;
    each scene is labelled while its env is in that state (the scenes are generated lazily)."""
    env0 = next(iter(envs.values()))
    size = env0.image_size
    rng = np.random.default_rng([seed, index])
    images = np.zeros((n, 2, size, size, 3), np.uint8)
    heat = np.zeros((n, 2, 2, grid * grid), np.float16)
    fine = np.zeros((n, 2, 2, (size // 2) ** 2), np.uint8)
    geom = np.zeros((n, GEOMETRY_DIM), np.float32)
    state = np.zeros((n, env0.state_dim), np.float32)
    instr, task_of = [], []
    n_placed = n - int(round(n * kinds.traj_share))

    def placed():
        for i in range(n_placed):
            k = index * shard_size + i
            task = tasks[k % len(tasks)]
            kinds.scene(envs[task], rng, SEED_BASE + seed * 10**7 + k)
            yield task, envs[task]

    try:
        scenes = itertools.chain(placed(), kinds.trajectory(envs, tasks, n - n_placed, seed, index))
        for i, (task, env) in enumerate(scenes):
            images[i], heat[i], fine[i] = kinds.label(env, grid)
            geom[i], state[i] = kinds.geometry(env), env._state()
            instr.append(env.instruction)
            task_of.append(task)
    finally:
        for e in envs.values():
            e.close()
    return {"images": images, "heat": heat, "fine": fine, "geometry": geom, "state": state, "instruction": np.array(instr),
            "task": np.array(task_of), "has_goal": np.array([bool(kinds.has_goal(t)) for t in task_of]),
            "trajectory": np.arange(n) >= n_placed}


def expert_frames(envs, n: int, seed: int, index: int, make_expert: Callable, task_of: Callable,
                  finished: Callable = lambda env: False):
    """Yield (task, env) at every TRAJ_EVERY-th step of noisy expert episodes (physics only between the frames), n
    in all: episode e of the shard runs task `task_of(frames_so_far, e)` from seed SEED_BASE + 5e8 + ...; an
    episode ends when the env says so or `finished(env)` (sim/rollout.py's loop, physics only)."""
    done, e = 0, 0
    while done < n:
        task = task_of(done, e)
        env = envs[task]
        ep_seed = SEED_BASE + 5 * 10**8 + seed * 10**7 + index * 10**4 + e
        for step in start_expert(env, make_expert, ep_seed, TRAJ_NOISE, render=False, until=finished):
            if step.t % TRAJ_EVERY == 0:
                yield task, env
                done += 1
                if done == n:
                    return
        e += 1

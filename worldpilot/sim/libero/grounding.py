"""The grounding set on LIBERO-Object: labelled scenes for pretraining the policy's encoder (`pretrain-encoder
--suite libero`), in the tabletop's shard format (worldpilot/sim/grounding.py, worldpilot/sim/shards.py).

The *target* is the object the instruction names (`obj_of_interest[0]`), the *goal* the basket, each at the centre
of its bounding box; like Metaworld's, their labels are the two points projected into each camera (a disk of
`LABEL_RADIUS_PX` pixels, mirrored left-right as the env's images are), so the heat says where the point is
whether or not the hand covers it.

Every scene is a frame of a noisy expert episode (every 3rd step, action noise 0.3): LIBERO's arm has no mocap to
place the hand with, and moving it by its controller costs the same physics as an episode does, so the episodes'
frames are the cheaper way to the states a policy meets (an object in the fingers, over the basket). Each episode
starts from one of the task's 50 initial states (the benchmark's), so the objects' layout varies. About 0.2 s of a
core a scene with both cores busy (three control steps of 25 substeps and two renders); a shard builds one env at
a time (each holds ~0.9 GB), the tasks one after another.
"""

from __future__ import annotations

import numpy as np

from worldpilot.sim.metaworld.grounding import LABEL_RADIUS_PX, _counts, disk, mono_camera, project
from worldpilot.sim.shards import GEOMETRY_DIM, SHARD, ShardKinds, build_shard, expert_frames


def points(env) -> tuple[np.ndarray, np.ndarray]:
    """(target, goal): the centres of the named object's and the basket's bounding boxes (of their colliding geoms,
    as the expert reads them; world frame, m). A body's origin can sit at its bottom: the basket's does."""
    from worldpilot.sim.libero.expert import _body_extent

    out = []
    for name in env.lib.env.obj_of_interest[:2]:
        lo, hi, _ = _body_extent(env.model, env.data, f"{name}_main")
        out.append((lo + hi) / 2)
    return out[0], out[1]


def label_scene(env, grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both views of the env's current state as its observations show them (mirrored left-right): images
    (2, H, W, 3), heat (2, 2, grid*grid) and the fine heat (2, 2, F*F) at F = H / 2."""
    size, r = env.image_size, env._renderer
    f, radius = size // 2, LABEL_RADIUS_PX * size / 64
    images, heat, fine = [], np.zeros((2, 2, grid * grid), np.float32), np.zeros((2, 2, f * f), np.float32)
    targets = points(env)  # once per scene, not per view
    for v, cam in enumerate((None, env.wrist_cam)):
        images.append(np.ascontiguousarray(r.render(env.data, cam)[:, ::-1]))
        gl_cam = mono_camera(r.renderer)
        for k, p in enumerate(targets):
            uv = project(gl_cam, p, size)
            m = disk(None if uv is None else (size - uv[0], uv[1]), size, radius)
            heat[v, k], fine[v, k] = _counts(m, grid), _counts(m, f)
    return np.stack(images), heat, fine


def geometry(env) -> np.ndarray:
    """(14,) as on the tabletop: [target - eef, goal - eef, 0, 0, target, goal] in decimetres (no grasp yaw)."""
    eef = env.eef_pos
    target, goal = points(env)
    out = np.zeros(GEOMETRY_DIM, np.float32)
    out[:3], out[3:6] = (target - eef) * 10, (goal - eef) * 10
    out[8:11], out[11:14] = target * 10, goal * 10
    return out


def _no_placed_scene(env, rng: np.random.Generator, seed: int) -> None:
    raise AssertionError("the LIBERO grounding set has no placed-hand scenes (traj_share 1)")


class _OneEnvAtATime:
    """task -> LiberoEnv, holding one env at a time (each holds ~0.9 GB): asking for another task closes the held
    one. `values()` is the held env (what `build_shard` reads the image size from and closes at the end)."""

    def __init__(self, tasks: list[str], image_size: int):
        self.image_size, self.task, self.env = image_size, None, None
        self[tasks[0]]

    def __getitem__(self, task: str):
        from worldpilot.sim.libero.env import LiberoEnv
        from worldpilot.sim.suites import get_suite

        if task != self.task:
            if self.env is not None:
                self.env.close()
            self.task, self.env = task, LiberoEnv(task, image_size=self.image_size, **get_suite("libero").train_env)
        return self.env

    def values(self) -> list:
        return [self.env] if self.env is not None else []


def _trajectory_scenes(envs, tasks: list[str], n: int, seed: int, index: int):
    """Yield (task, env) at every TRAJ_EVERY-th step of noisy expert episodes, ended at success too, the tasks one
    after another (n / len(tasks) frames each), so one env at a time is built."""
    from worldpilot.sim.libero.expert import make_expert

    return expert_frames(envs, n, seed, index, make_expert,
                         lambda done, e: tasks[min(done * len(tasks) // n, len(tasks) - 1)], lambda env: env.success())


def make_shard(index: int, n: int, seed: int, image_size: int, grid: int, tasks: list[str],
               shard_size: int = SHARD) -> dict:
    """Scenes index * shard_size ... + n - 1, all expert-episode frames (seeded by the shard's number)."""
    envs = _OneEnvAtATime(tasks, image_size)
    kinds = ShardKinds(_no_placed_scene, _trajectory_scenes, label_scene, geometry, lambda task: True,
                       traj_share=1.0)
    return build_shard(envs, kinds, index, n, seed, grid, tasks, shard_size)

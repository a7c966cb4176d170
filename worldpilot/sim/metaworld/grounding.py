"""The grounding set on Metaworld: labelled MT10 scenes for pretraining the policy's encoder (`pretrain-encoder
--suite metaworld`), in the tabletop's shard format (worldpilot/sim/grounding.py, worldpilot/sim/shards.py).

The *target* is the task's object as Metaworld's scripted policies read it (the 39-D state's slot 4:7: the puck,
the door or drawer handle, the button, the window handle, the peg); the *goal* is the task's goal position
(`_target_pos`; every Metaworld task has one). Their labels come from projecting the two points into each camera
(a disk of `LABEL_RADIUS_PX` pixels, zero when the point is outside the view or behind the camera): Metaworld's
objects are made of many named geoms whose names differ per task, and a point is what the experts use. So the
heat says where the point is, whether or not the hand covers it.

Half of each shard are placed-hand scenes (a reset, then the hand moved: 45 % near the target, 20 % above the
goal, 25 % anywhere in the task's mocap range, 10 % left at its start; the fingers closed in 30 % of the moved
cases), half every 3rd frame of noisy expert episodes (the states a policy meets: a lifted puck, a door half
open). The geometry's yaw terms are 0 (Metaworld's hand does not turn). About 10 ms a scene (two 64 x 64 renders
and the physics).
"""

from __future__ import annotations

import numpy as np

from worldpilot.sim.shards import GEOMETRY_DIM, SHARD, ShardKinds, build_shard, expert_frames

LABEL_RADIUS_PX = 2.5  # at 64 px; scaled with the image size


def project(scene_camera, point: np.ndarray, size: int) -> tuple[float, float] | None:
    """(column, row) in pixels of world `point` in the image the renderer just drew with the mjvGLCamera
    `scene_camera` (`mono_camera(renderer)` after `update_scene`), or None behind the camera."""
    pos, fwd, up = (np.asarray(getattr(scene_camera, k), float) for k in ("pos", "forward", "up"))
    right = np.cross(fwd, up)
    d = np.asarray(point, float) - pos
    z = float(d @ fwd)
    if z <= scene_camera.frustum_near:
        return None
    x_near, y_near = scene_camera.frustum_near * float(d @ right) / z, scene_camera.frustum_near * float(d @ up) / z
    top, bottom = scene_camera.frustum_top, scene_camera.frustum_bottom
    c, w = scene_camera.frustum_center, scene_camera.frustum_width or (top - bottom) / 2  # 0: a square image's
    u = (x_near - (c - w)) / (2 * w)
    v = (y_near - bottom) / (top - bottom)
    return u * size, (1.0 - v) * size


def mono_camera(renderer):
    """The camera a mono render used: the average of the scene's two (stereo) eye cameras, which sit half the
    inter-pupillary distance to either side."""
    import mujoco

    cams = renderer.scene.camera
    return mujoco.mjv_averageCamera(cams[0], cams[1])


def disk(uv: tuple[float, float] | None, size: int, radius: float) -> np.ndarray:
    """(size, size) float32 mask of the pixels whose centres lie within `radius` of `uv` (zeros for None)."""
    if uv is None:
        return np.zeros((size, size), np.float32)
    c = np.arange(size) + 0.5
    return (((c[None, :] - uv[0]) ** 2 + (c[:, None] - uv[1]) ** 2) <= radius ** 2).astype(np.float32)


def _counts(mask: np.ndarray, grid: int) -> np.ndarray:
    s = mask.shape[0] // grid
    return mask.reshape(grid, s, grid, s).sum((1, 3)).reshape(-1)


def label_scene(env, grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render both views of the env's current state: images (2, H, W, 3), heat (2, 2, grid*grid) and the fine heat
    (2, 2, F*F) at F = H / 2, from the target's and the goal's projections."""
    size, r = env.image_size, env._renderer
    f, radius = size // 2, LABEL_RADIUS_PX * size / 64
    points = (env.object_pos(), env.goal)
    images, heat, fine = [], np.zeros((2, 2, grid * grid), np.float32), np.zeros((2, 2, f * f), np.float32)
    for v, cam in enumerate((None, env.wrist_cam)):
        images.append(r.render(env.data, cam))
        gl_cam = mono_camera(r.renderer)
        for k, p in enumerate(points):
            m = disk(project(gl_cam, p, size), size, radius)
            heat[v, k], fine[v, k] = _counts(m, grid), _counts(m, f)
    return np.stack(images), heat, fine


def geometry(env) -> np.ndarray:
    """(14,) as on the tabletop: [target - tcp, goal - tcp, 0, 0, target, goal] in decimetres."""
    tcp = np.asarray(env.mw.tcp_center, float)
    target, goal = env.object_pos(), env.goal
    out = np.zeros(GEOMETRY_DIM, np.float32)
    out[:3], out[3:6] = (target - tcp) * 10, (goal - tcp) * 10
    out[8:11], out[11:14] = target * 10, goal * 10
    return out


def _move_hand(env, pos: np.ndarray, close: bool) -> None:
    """Drive the hand (mocap) to `pos`, clipped to the task's mocap range, as Metaworld's own hand reset does;
    then close the fingers if asked; refresh the env's state vector."""
    mw = env.mw
    mw.hand_init_pos = np.clip(pos, mw.mocap_low, mw.mocap_high)
    mw._reset_hand(steps=40)
    if close:
        for _ in range(10):
            mw.do_simulation([1, -1], mw.frame_skip)
    env.raw_obs = mw._get_obs()


def _scene(env, rng: np.random.Generator, seed: int) -> None:
    env.reset(seed=seed)
    r = rng.random()
    if r >= 0.9:
        return
    if r < 0.45:
        pos = env.object_pos() + rng.uniform([-0.06, -0.06, 0.0], [0.06, 0.06, 0.13])
    elif r < 0.65:
        pos = env.goal + rng.uniform([-0.06, -0.06, 0.03], [0.06, 0.06, 0.18])
    else:
        pos = rng.uniform(env.mw.mocap_low, env.mw.mocap_high)
    _move_hand(env, pos, close=rng.random() < 0.3)


def _trajectory_scenes(envs: dict, tasks: list[str], n: int, seed: int, index: int):
    """Yield (task, env) at every TRAJ_EVERY-th step of noisy expert episodes, the tasks in turn."""
    from worldpilot.sim.metaworld.expert import make_expert

    return expert_frames(envs, n, seed, index, make_expert, lambda done, e: tasks[e % len(tasks)])


def make_shard(index: int, n: int, seed: int, image_size: int, grid: int, tasks: list[str],
               shard_size: int = SHARD) -> dict:
    """Scenes index * shard_size ... + n - 1 (seeded by their number): placed-hand scenes, then expert frames."""
    from worldpilot.sim.metaworld.env import MetaworldEnv

    envs = {t: MetaworldEnv(t, image_size=image_size) for t in tasks}
    kinds = ShardKinds(_scene, _trajectory_scenes, label_scene, geometry, lambda task: True)  # every task has a goal
    return build_shard(envs, kinds, index, n, seed, grid, tasks, shard_size)

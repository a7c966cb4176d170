"""Scene edits on a Metaworld model for the LIBERO-Plus axes: lights, table / room materials, object layout range.

Metaworld's scenes share one base (xyz_base.xml): three directional lights, a wooden table (material
`table_wood`), a floor (`basic_floor`) and metal retaining walls (`wall_metal`). The edits work on those names,
so they apply to all 50 tasks; the env restores the model arrays they touch on every reset.
"""

from __future__ import annotations

import mujoco
import numpy as np

from worldpilot.sim.tabletop.render import CameraPose

# A corner view (from the robot's right, over the table) at a free camera, so the camera axis can orbit it.
AGENTVIEW = CameraPose(lookat=(0.0, 0.72, 0.05), distance=1.0, azimuth=140.0, elevation=-35.0)
WRIST_CAMERA = "gripperPOV"  # Metaworld's camera fixed to the gripper

TABLE_MATERIAL, FLOOR_MATERIAL, WALL_MATERIAL = "table_wood", "basic_floor", "wall_metal"
# materials swapped onto the table (background level 3+) / the room (level 4+); all exist in every task
TABLE_ALTERNATIVES = (FLOOR_MATERIAL, WALL_MATERIAL)
ROOM_ALTERNATIVES = (TABLE_MATERIAL, WALL_MATERIAL)
MUTABLE = ("light_dir", "light_pos", "light_diffuse", "light_ambient", "light_specular", "geom_matid", "geom_rgba",
           "mat_rgba")


# The Sawyer's links from the pedestal to the wrist flange: ~62k of the scene's ~67k mesh faces, never in view of
# the gripper camera (a segmentation scan of expert episodes over MT10 found none of their pixels there), so the
# wrist view skips them; the agentview draws them. ARM_GROUP is a geom group MuJoCo's default option hides.
ARM_BODIES = ("pedestal", "pedestal_feet", "torso", "controller_box", "right_arm_base_link", "right_l0", "head",
              "screen", "right_l1", "right_l1_2", "right_l2", "right_l3", "right_l4", "right_l5", "right_l6",
              "right_hand")
ARM_GROUP = 5


def group_arm_links(model: mujoco.MjModel) -> np.ndarray:
    """Move the visual geoms of ARM_BODIES into ARM_GROUP (geom groups only select what is drawn; contacts go by
    contype / conaffinity); -> their geom ids."""
    bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ARM_BODIES]
    geoms = np.flatnonzero(np.isin(model.geom_bodyid, [b for b in bodies if b >= 0]) & (model.geom_group == 1))
    model.geom_group[geoms] = ARM_GROUP
    return geoms


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * np.dot(axis, v) * (1 - np.cos(angle))


def material_id(model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
    if i < 0:
        raise KeyError(f"material: {name!r} not in this Metaworld model")
    return i


def geoms_with_material(model: mujoco.MjModel, name: str) -> np.ndarray:
    return np.flatnonzero(model.geom_matid == material_id(model, name))


def set_light(model: mujoco.MjModel, intensity: float, tint: np.ndarray, tint_strength: float, axis: np.ndarray,
              angle: float) -> None:
    """Scale / tint every light and the headlight (Metaworld's scenes get most of their light from it) and turn
    the lights' directions by `angle` rad about `axis` (kept pointing down)."""
    color = (1 - tint_strength) + tint_strength * np.asarray(tint)
    head = model.vis.headlight
    head.diffuse[:] = np.clip(np.asarray(head.diffuse) * intensity * color, 0, 1)
    head.ambient[:] = np.clip(np.asarray(head.ambient) * np.sqrt(intensity) * color, 0, 1)
    for k in range(model.nlight):
        model.light_diffuse[k] = np.clip(model.light_diffuse[k] * intensity * color, 0, 1)
        model.light_ambient[k] = np.clip(model.light_ambient[k] * np.sqrt(intensity) * color, 0, 1)
        model.light_specular[k] = np.clip(model.light_specular[k] * intensity, 0, 1)
        d = _rotate(model.light_dir[k].copy(), np.asarray(axis, float), angle)
        d[2] = min(d[2], -0.2)
        model.light_dir[k] = d / np.linalg.norm(d)


def set_background(model: mujoco.MjModel, table_mat: str | None, table_tint, room_mat: str | None,
                   room_tint) -> None:
    """Swap the table's / the room's (floor + walls) material (None keeps it) and tint it."""
    table = geoms_with_material(model, TABLE_MATERIAL)
    room = np.concatenate([geoms_with_material(model, FLOOR_MATERIAL), geoms_with_material(model, WALL_MATERIAL)])
    for geoms, mat, tint in ((table, table_mat, table_tint), (room, room_mat, room_tint)):
        if mat is not None:
            model.geom_matid[geoms] = material_id(model, mat)
        if tint is not None:
            for m in set(model.geom_matid[geoms].tolist()):
                model.mat_rgba[m, :3] = np.clip(model.mat_rgba[m, :3] * np.asarray(tint), 0, 1)


def widen_reset_space(low: np.ndarray, high: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The task's object / goal sampling box scaled by `scale` about its centre (z kept: objects rest on the table)."""
    mid, half = (low + high) / 2, (high - low) / 2
    new_low, new_high = mid - half * scale, mid + half * scale
    z = np.zeros(len(low), bool)
    z[2::3] = True  # the box holds xyz triples (object, then goal)
    new_low[z], new_high[z] = low[z], high[z]
    return new_low, new_high


def outside_training_box(rng: np.random.Generator, low: np.ndarray, high: np.ndarray, train_low: np.ndarray,
                         train_high: np.ndarray, tries: int = 1000) -> np.ndarray:
    """A reset vector from the widened box [low, high] that no training scene draws: outside the task's own box
    [train_low, train_high] in at least one coordinate that the box lets vary (the layout axis's evaluation pool; a
    training scene's vector always lies inside). Draws as Metaworld does (`rng.uniform(low, high)`), rejecting the
    vectors inside the training box. ValueError when the widened box has no room outside it."""
    free = (train_high - train_low) > 0
    if not np.any(free & ((low < train_low) | (high > train_high))):
        raise ValueError("outside_training_box: the widened box does not reach outside the training box in any "
                         f"coordinate (low {low}, high {high}, training low {train_low}, high {train_high})")
    for _ in range(tries):
        v = rng.uniform(low, high, size=low.size)
        if not in_training_box(v, train_low, train_high):  # a fixed coordinate is the same in both boxes
            return v
    raise RuntimeError(f"outside_training_box: no draw left the training box in {tries} tries")


def in_training_box(v: np.ndarray, train_low: np.ndarray, train_high: np.ndarray) -> bool:
    """Whether a reset vector lies where a training scene can put it (every coordinate inside the task's box)."""
    return bool(np.all((v >= train_low) & (v <= train_high)))


def headlight(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    return np.array(model.vis.headlight.diffuse), np.array(model.vis.headlight.ambient)


def restore_headlight(model: mujoco.MjModel, saved: tuple[np.ndarray, np.ndarray]) -> None:
    model.vis.headlight.diffuse[:], model.vis.headlight.ambient[:] = saved


def train_visual_draws(rng: np.random.Generator, pose: CameraPose) -> tuple[dict, CameraPose]:
    """One training-pool randomization (`perturbations.train_suite_draws`) -> (its draws, the camera pose: `pose`
    orbited with the azimuth turned away from the robot, as on the camera axis)."""
    from worldpilot.sim.perturbations import train_suite_draws

    d = train_suite_draws(rng)
    pose = CameraPose(tuple(float(v) for v in np.asarray(pose.lookat) + d["lookat_jitter"]), pose.distance,
                      pose.azimuth, pose.elevation)
    return d, pose.orbit(abs(d["d_azimuth"]), d["d_elevation"], d["distance_scale"]).look_offset(*d["look"])


def randomize_visual(model: mujoco.MjModel, rng: np.random.Generator, pose: CameraPose) -> CameraPose:
    """randomize="visual" (the WAM's pretraining corpus) from the training pool only (docs/protocol.md;
    `train_visual_draws`): the camera in the tabletop's TRAIN_CAMERA_REGIONS (the axis has the same bands), the
    lights in TRAIN_LIGHT_REGIONS, the table / room on their own materials, dimmed (TRAIN_DIM; the background axis
    swaps in this scene's other materials). Edits `model`, returns the pose."""
    d, pose = train_visual_draws(rng, pose)
    set_light(model, float(np.exp(d["log_intensity"])), d["tint"], d["tint_strength"], d["axis"],
              float(np.deg2rad(d["angle_deg"])))
    set_background(model, None, d["dims"][0], None, d["dims"][1])
    return pose

"""LIBERO-Plus-style perturbations of the tabletop suite, and the training pool that visual randomization draws from.

`Perturbation(axis, level, seed)` is seeded and deterministic: everything it changes is drawn from
(axis, level, seed) alone, except where it must fit the episode (layout places its extra objects with the
episode's generator; sensor noise draws per frame from a generator seeded by episode and perturbation seed).
Level 0 (or `None` as the perturbation) is the unperturbed suite. The level table is in docs/sim.md.

camera      agentview only: orbit about the table pivot (azimuth, elevation), distance scale, look-direction turn
robot       initial gripper position / yaw offset
language    held-out paraphrases (worldpilot.sim.paraphrases), rewording more as the level rises
light       key light intensity, colour and direction
background  table and room (floor + walls) colours, then textures
noise       agentview only, wrist clean: motion / Gaussian / zoom blur, fog or sensor noise (seed picks the kind)
layout      extra distractor objects, then targets displaced toward the edges of the table
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np

from worldpilot.sim import image_noise
from worldpilot.sim.paraphrases import paraphrase
from worldpilot.sim.tabletop import scene as S
from worldpilot.sim.tabletop.render import CameraPose

AXES = ("camera", "robot", "language", "light", "background", "noise", "layout")
LEVELS = (1, 2, 3, 4, 5)
TASK_ORDER = ("pick_place", "place_in_container", "push", "stack", "open_drawer", "close_drawer", "drawer_place")

LAYOUT_EXTRA = {1: 1, 2: 2, 3: 2, 4: 3, 5: 4}  # added distractor objects (level 4+ also adds a plate)
LAYOUT_DISPLACED_FROM = 3
BACKGROUND_ALTERNATIVES = ("m_check", "m_grad", "m_noise", "m_stripe", "m_plain", "m_floor")  # the evaluation's
TRAIN_MATERIALS = ("m_tr_cross", "m_tr_edge", "m_tr_speck", "m_tr_grad", "m_tr_tile")  # training randomization's
TRAIN_START_JITTER = 0.01  # every training episode's hand starts within +-1 cm of TCP_START per coordinate
ROBOT_MIN_OFFSET = 0.021  # the robot axis's smallest start offset (m): outside that box


def _band(rng: np.random.Generator, level: int, step: float, signed: bool = True) -> float:
    """A magnitude in [step * (level - 1), step * level], with a random sign when `signed`."""
    v = float(rng.uniform(step * (level - 1), step * level))
    return v * (1.0 if not signed or rng.random() < 0.5 else -1.0)


def _hue(rng: np.random.Generator) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(float(rng.random()), 1.0, 1.0))


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * np.dot(axis, v) * (1 - np.cos(angle))


# --- scene edits shared by the axes and by randomize="visual" --------------------------------------------------


def set_light(model: mujoco.MjModel, ids: S.SceneIds, intensity: float, tint: np.ndarray, tint_strength: float,
              axis: np.ndarray, angle: float) -> None:
    """Scale / tint the key light and turn its direction by `angle` rad about `axis`."""
    k = ids.light_ids[0]
    color = (1 - tint_strength) + tint_strength * tint
    model.light_diffuse[k] = np.clip(model.light_diffuse[k] * intensity * color, 0, 1)
    model.light_ambient[k] = np.clip(model.light_ambient[k] * np.sqrt(intensity) * color, 0, 1)
    d = _rotate(model.light_dir[k].copy(), axis, angle)
    d[2] = min(d[2], -0.2)  # keep it shining down onto the table
    model.light_dir[k] = d / np.linalg.norm(d)


def set_background(model: mujoco.MjModel, ids: S.SceneIds, table_mat: str | None, table_tint: np.ndarray | None,
                   room_mat: str | None, room_tint: np.ndarray | None) -> None:
    """Swap the table / room materials (None keeps them) and tint them (material rgba multiplies the texture)."""
    for geom, mat, tint in ((ids.table_geom, table_mat, table_tint), (ids.room_geom, room_mat, room_tint)):
        if mat is not None:
            model.geom_matid[geom] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, mat)
        if tint is not None:
            model.mat_rgba[model.geom_matid[geom], :3] = np.clip(tint, 0, 1)


def _tint(rng: np.random.Generator, strength: float) -> np.ndarray:
    return (1 - strength) + strength * _hue(rng)


@dataclass(frozen=True)
class Perturbation:
    """One evaluation condition: `axis` in AXES, `level` in 0..5 (0 = none), `seed` picks the instance."""

    axis: str | None
    level: int = 0
    seed: int = 0

    def __post_init__(self):
        if self.axis is not None and self.axis not in AXES:
            raise ValueError(f"unknown axis {self.axis!r}; choose from {AXES}")
        if self.level not in (0, *LEVELS):
            raise ValueError(f"level must be 0..5, got {self.level}")

    @property
    def active(self) -> bool:
        return self.axis is not None and self.level > 0

    def _rng(self, *extra: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, AXES.index(self.axis) if self.axis else 99, self.level, *extra])

    @cached_property
    def params(self) -> dict:
        """The drawn parameters of this condition (for docs, logs and tests)."""
        if not self.active:
            return {}
        rng, lv = self._rng(), self.level
        if self.axis == "camera":
            look_mag, look_dir = _band(rng, lv, 2.0, signed=False), rng.uniform(0, 2 * np.pi)
            return {"d_azimuth": _band(rng, lv, 15.0), "d_elevation": _band(rng, lv, 3.0),
                    "distance_scale": 1.0 + _band(rng, lv, 0.2, signed=False),
                    "look_azimuth": look_mag * np.cos(look_dir), "look_elevation": look_mag * np.sin(look_dir)}
        if self.axis == "robot":
            d = rng.normal(size=3) * np.array([1.0, 1.0, 0.6])
            # level 1 starts at 0.021 m: every offset then leaves the training starts' +-1 cm box in some coordinate
            # (|v|_inf >= |v|_2 / sqrt 3 > 0.012), and the env adds no start jitter under it (docs/protocol.md)
            norm = float(rng.uniform(max(ROBOT_MIN_OFFSET, 0.03 * lv - 0.02), 0.03 * lv))
            return {"offset": d / np.linalg.norm(d) * norm, "d_yaw": _band(rng, lv, 0.1)}
        if self.axis == "light":
            axis = np.array([*rng.normal(size=2), 0.0])
            return {"intensity": float(np.exp(_band(rng, lv, 0.15))), "tint": _hue(rng), "tint_strength": 0.08 * lv,
                    "axis": axis, "angle": float(np.deg2rad(_band(rng, lv, 12.0, signed=False)))}
        if self.axis == "background":
            alts = list(rng.permutation(BACKGROUND_ALTERNATIVES))
            strength = {1: (0.25, 0.0), 2: (0.4, 0.25), 3: (0.2, 0.3), 4: (0.3, 0.3), 5: (0.5, 0.5)}[lv]
            return {"table_mat": alts[0] if lv >= 3 else None, "room_mat": alts[1] if lv >= 4 else None,
                    "table_tint": _tint(rng, strength[0]), "room_tint": _tint(rng, strength[1])}
        if self.axis == "noise":
            return {"kind": image_noise.KINDS[int(rng.integers(len(image_noise.KINDS)))],
                    "angle": float(rng.uniform(0, np.pi))}
        if self.axis == "layout":
            return {"extra_distractors": LAYOUT_EXTRA[lv], "displaced": lv >= LAYOUT_DISPLACED_FROM}
        return {}  # language draws per task, see `instruction`

    # --- hooks the env calls -----------------------------------------------------------------------------------

    def layout(self) -> tuple[int, bool]:
        if self.axis != "layout" or not self.active:
            return 0, False
        return self.params["extra_distractors"], self.params["displaced"]

    def robot_offset(self) -> tuple[np.ndarray, float]:
        if self.axis != "robot" or not self.active:
            return np.zeros(3), 0.0
        return np.asarray(self.params["offset"]), float(self.params["d_yaw"])

    def camera_pose(self, pose: CameraPose) -> CameraPose:
        if self.axis != "camera" or not self.active:
            return pose
        p = self.params
        pose = pose.orbit(p["d_azimuth"], p["d_elevation"], p["distance_scale"])
        return pose.look_offset(p["look_azimuth"], p["look_elevation"])

    def apply_scene(self, model: mujoco.MjModel, ids: S.SceneIds) -> None:
        if not self.active:
            return
        p = self.params
        if self.axis == "light":
            set_light(model, ids, p["intensity"], p["tint"], p["tint_strength"], p["axis"], p["angle"])
        elif self.axis == "background":
            set_background(model, ids, p["table_mat"], p["table_tint"], p["room_mat"], p["room_tint"])

    def instruction(self, task: str, episode, default: str) -> str:
        if self.axis != "language" or not self.active:
            return default
        rng = self._rng(TASK_ORDER.index(task))
        return paraphrase(task, self.level, rng, episode.target, episode.goal, episode.direction)

    def corrupt_image(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.axis != "noise" or not self.active:
            return img
        return image_noise.corrupt(img, self.params["kind"], self.level, self.params["angle"], rng)


NONE = Perturbation(None, 0, 0)

# ---- the training pool (the tabletop's): what randomized training data may draw ----------------------------------
# Zero-shot protocol (docs/protocol.md): every training-time randomization draws from these, the evaluation's axes
# never do. Camera and light are regions of the drawn parameters chosen off the evaluation's level bands (which move
# every parameter up together: level L has |d_azimuth| in [15(L-1), 15L], |d_elevation| in [3(L-1), 3L], distance
# scale in [1 + 0.2(L-1), 1 + 0.2L]; |log intensity| in [0.15(L-1), 0.15L] with a turn of [12(L-1), 12L] degrees):
# camera A turns far with little tilt, camera B moves closer than the base view (every evaluation view is farther);
# light A turns far with little change of intensity, light B changes intensity much with little turn. Backgrounds
# swap only in TRAIN_MATERIALS, and a surface kept on its default material keeps its default colour (the evaluation's
# levels 1-2 tint the default table). `test_protocol.py` draws both sides and proves them disjoint.
TRAIN_CAMERA_REGIONS = (
    {"abs_d_azimuth": (32.0, 60.0), "abs_d_elevation": (0.0, 5.0), "distance_scale": (0.85, 1.5)},
    {"abs_d_azimuth": (0.0, 60.0), "abs_d_elevation": (0.0, 15.0), "distance_scale": (0.80, 0.97)},
)
TRAIN_LIGHT_REGIONS = (
    {"abs_log_intensity": (0.0, 0.27), "angle_deg": (27.0, 50.0)},
    {"abs_log_intensity": (0.33, 0.7), "angle_deg": (0.0, 21.0)},
)
TRAIN_POOL = {
    "look_offset": (-5.0, 5.0),
    "lookat_jitter": 0.04,
    "light_tint": (0.0, 0.35),
    "background_tint": (0.0, 0.45),
    "p_material_swap": 0.6,
}


def _draw_region(rng: np.random.Generator, regions: tuple[dict, ...]) -> dict:
    """One point of one of `regions` (picked uniformly): each "abs_" range is drawn with a random sign."""
    region = regions[int(rng.integers(len(regions)))]
    out = {}
    for k, (lo, hi) in region.items():
        v = float(rng.uniform(lo, hi))
        if k.startswith("abs_"):
            k, v = k[4:], v if rng.random() < 0.5 else -v
        out[k] = v
    return out


def in_region(point: dict, regions: tuple[dict, ...]) -> bool:
    """Whether `point` (signed values) lies inside any of `regions`."""
    def inside(region):
        for k, (lo, hi) in region.items():
            v = abs(point[k[4:]]) if k.startswith("abs_") else point[k]
            if not lo <= v <= hi:
                return False
        return True
    return any(inside(r) for r in regions)


def train_camera_draw(rng: np.random.Generator, regions: tuple[dict, ...] = TRAIN_CAMERA_REGIONS) -> dict:
    """The camera of one training-pool randomization: a look-at jitter (m), a point of one of `regions` (orbit
    d_azimuth / d_elevation in degrees, distance_scale) and a look-direction turn `look` (degrees)."""
    r = TRAIN_POOL
    jitter = rng.uniform(-r["lookat_jitter"], r["lookat_jitter"], 3) * np.array([1.0, 1.0, 0.3])
    cam = _draw_region(rng, regions)
    look = (float(rng.uniform(*r["look_offset"])), float(rng.uniform(*r["look_offset"])))
    return {"lookat_jitter": jitter, **cam, "look": look}


def train_draws(rng: np.random.Generator, camera_regions: tuple[dict, ...] = TRAIN_CAMERA_REGIONS) -> dict:
    """The parameters of one training-pool randomization (the tabletop's `randomize="visual"`), in the order
    `randomize_visual` draws them."""
    r = TRAIN_POOL
    cam = train_camera_draw(rng, camera_regions)
    light = _draw_region(rng, TRAIN_LIGHT_REGIONS)
    tint, tint_strength = _hue(rng), float(rng.uniform(*r["light_tint"]))
    axis = np.array([*rng.normal(size=2), 0.0])
    surfaces = []
    for _ in range(2):  # table, room
        if rng.random() < r["p_material_swap"]:
            surfaces.append((TRAIN_MATERIALS[int(rng.integers(len(TRAIN_MATERIALS)))],
                             _tint(rng, rng.uniform(*r["background_tint"]))))
        else:
            surfaces.append((None, None))  # the default material, its default colour
    return {**cam, **light, "tint": tint, "tint_strength": tint_strength, "axis": axis, "table": surfaces[0],
            "room": surfaces[1]}


# ---- Metaworld's and LIBERO's training pool (sim/metaworld/scene.py, sim/libero/scene.py `randomize_visual`) -------
# Their light axis is the tabletop's (the same level bands through `Perturbation.params`), so their training light is
# TRAIN_LIGHT_REGIONS. Metaworld's camera axis has the tabletop's bands too, so its training camera is
# TRAIN_CAMERA_REGIONS; LIBERO's has its own regions (sim/libero/scene.py). Their background axis swaps the scenes'
# own materials (Metaworld has three, all of them evaluation materials; LIBERO's five arena materials likewise), so
# training swaps no material: it dims a surface's own material, each channel to at most TRAIN_DIM["brightness"][1] of
# its default, where every evaluation tint, (1 - s) + s * hue with a fully saturated hue, keeps one channel at its
# default (and a swapped surface carries an evaluation material).
TRAIN_DIM = {"p_dim": 0.6, "brightness": (0.45, 0.85), "strength": (0.0, 0.5)}


def train_dim_tint(rng: np.random.Generator) -> np.ndarray | None:
    """One surface's training-pool tint on Metaworld or LIBERO: brightness * ((1 - s) + s * hue), or None (the
    surface keeps its default colour)."""
    r = TRAIN_DIM
    if rng.random() >= r["p_dim"]:
        return None
    brightness, strength = float(rng.uniform(*r["brightness"])), float(rng.uniform(*r["strength"]))
    return brightness * _tint(rng, strength)


def train_suite_draws(rng: np.random.Generator, camera_regions: tuple[dict, ...] = TRAIN_CAMERA_REGIONS) -> dict:
    """One training-pool randomization of Metaworld or LIBERO: `train_draws`'s camera and light (its tabletop
    materials unused), then the two surfaces' `train_dim_tint`s as "dims" (table or support surface, room)."""
    d = train_draws(rng, camera_regions)
    del d["table"], d["room"]
    return {**d, "dims": (train_dim_tint(rng), train_dim_tint(rng))}


def randomize_visual(model: mujoco.MjModel, ids: S.SceneIds, rng: np.random.Generator,
                     pose: CameraPose, move_camera: bool = True) -> CameraPose:
    """Draw camera, light and background for one episode from the training pool (`train_draws`); edits `model` in
    place, returns the camera pose (`pose` itself with move_camera=False: the light and background draws stay those
    of the same seed's moved camera)."""
    d = train_draws(rng)
    given = pose
    pose = CameraPose(tuple(float(v) for v in np.asarray(pose.lookat) + d["lookat_jitter"]), pose.distance,
                      pose.azimuth, pose.elevation)
    pose = pose.orbit(d["d_azimuth"], d["d_elevation"], d["distance_scale"]).look_offset(*d["look"])
    set_light(model, ids, float(np.exp(d["log_intensity"])), d["tint"], d["tint_strength"], d["axis"],
              float(np.deg2rad(d["angle_deg"])))
    set_background(model, ids, d["table"][0], d["table"][1], d["room"][0], d["room"][1])
    return pose if move_camera else given

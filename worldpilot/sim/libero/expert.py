"""A scripted expert for LIBERO-Object (pick the named object, place it in the basket) on privileged poses.

It reads the simulator, not the pixels: the target object's and the basket's positions and extents (from their
mesh vertices in MuJoCo's data) and the end effector's pose, and steers robosuite's OSC_POSE controller with
proportional delta actions. Phases: over the object, down to a grasp at half its height (at least 1 cm above its
bottom), close, lift clear of the basket rim, over the basket, down, open. The gripper is held pointing straight
down (a tilted start, e.g. on the robot axis, is turned back) with its fingers closing across the object's
narrower horizontal side. `noise` perturbs the executed arm action on a random half of the steps (Gaussian, std
`noise`); the clean action is the one recorded (`act_pair` -> executed, clean), as for the other suites' experts.
Only LIBERO-Object's tasks have an expert (`make_expert` refuses the others).
"""

from __future__ import annotations

import mujoco
import numpy as np

from worldpilot.sim.libero import scene as LS

POS_GAIN = 12.0  # action per metre of position error (one action unit moves the OSC goal 5 cm)
ROT_GAIN = 4.0  # action per radian of orientation error (one unit turns the goal 0.5 rad)
CLEAR = 0.05  # the object's bottom passes this far above the basket's rim
GRASP_STEPS, RELEASE_STEPS = 12, 10
# the grip site pointing down at yaw 0 (LIBERO's start): its z along world -z, its x (the fingers' closing axis) along +y
DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _body_extent(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(low corner, high corner) in world coordinates of a body's colliding geoms (the corners of their bounding
    boxes), and the yaw of its narrower horizontal side (the direction the fingers should close along)."""
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    geoms = [g for g in np.flatnonzero(model.geom_bodyid == b) if model.geom_contype[g] or model.geom_conaffinity[g]]
    p = LS.box_corners(model, data, geoms)
    rot = data.xmat[b].reshape(3, 3)
    local = (p - data.xpos[b]) @ rot  # in the body frame: which of its x / y sides is narrower
    axis = rot[:, 0] if np.ptp(local[:, 0]) < np.ptp(local[:, 1]) else rot[:, 1]
    return p.min(0), p.max(0), float(np.arctan2(axis[1], axis[0]))


def _rot_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle (world frame) of the rotation taking `current` onto `target` (3x3 matrices)."""
    r = target @ current.T
    angle = float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    return axis / n * angle if n > 1e-9 else np.zeros(3)


class LiberoObjectExpert:
    """Pick-and-place into the basket for a LIBERO-Object env (`LiberoEnv`)."""

    def __init__(self, env, noise: float = 0.0, seed: int = 0):
        if not env.task.startswith("libero_object/"):
            raise ValueError(f"task: the scripted expert covers libero_object tasks only, found {env.task!r}")
        self.env, self.noise, self._seed = env, float(noise), int(seed)
        self.target, self.basket = env.lib.env.obj_of_interest[:2]
        self._rng = np.random.default_rng([self._seed, 5])
        self.last_executed: np.ndarray | None = None
        self.last_clean: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        """Read the scene as it is after the env's reset: the target's / basket's extents, the grasp and carry heights."""
        self._rng = np.random.default_rng([self._seed, 5])
        m, d = self.env.model, self.env.data
        lo, hi, finger_yaw = _body_extent(m, d, f"{self.target}_main")
        pos = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{self.target}_main")]
        height = hi[2] - lo[2]
        self.grasp_dz = lo[2] + min(0.5 * height, max(0.01, height - 0.03)) - pos[2]  # grasp height - body origin
        self.bottom_below_grasp = self.grasp_dz + pos[2] - lo[2]
        _, basket_hi, _ = _body_extent(m, d, f"{self.basket}_main")
        self.carry_z = basket_hi[2] + CLEAR + self.bottom_below_grasp
        self.release_z = basket_hi[2] + 0.01 + self.bottom_below_grasp
        # the fingers close along the site's x axis (at yaw + 90 degrees): onto the object's narrow side, mod 180
        yaw = (finger_yaw - np.pi / 2 + np.pi / 2) % np.pi - np.pi / 2
        c, s = np.cos(yaw), np.sin(yaw)
        self.target_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ DOWN
        self.phase, self._count = "approach", 0

    def _pos(self, body: str) -> np.ndarray:
        return self.env.object_pos(body)

    def _goal(self, eef: np.ndarray) -> tuple[np.ndarray, float]:
        """The phase's target position and gripper command (-1 open, +1 closed); advances the phase."""
        obj = self._pos(self.target)
        grasp = obj + np.array([0.0, 0.0, self.grasp_dz])
        basket = self._pos(self.basket)
        if self.phase == "approach":
            goal = np.array([grasp[0], grasp[1], max(self.carry_z, grasp[2] + 0.08)])
            if np.linalg.norm((eef - goal)[:2]) < 0.01:
                self.phase = "descend"
            return goal, -1.0
        if self.phase == "descend":
            if abs(eef[2] - grasp[2]) < 0.008 or self._tick(40):
                self.phase, self._count = "grasp", 0
            return grasp, -1.0
        if self.phase == "grasp":
            if self._tick(GRASP_STEPS):
                self.phase, self._count = "lift", 0
            return grasp, 1.0
        if self.phase == "lift":
            goal = np.array([eef[0], eef[1], self.carry_z])
            if abs(eef[2] - self.carry_z) < 0.02:
                self.phase = "carry"
            return goal, 1.0
        if self.phase == "carry":
            goal = np.array([basket[0], basket[1], self.carry_z])
            if np.linalg.norm((eef - goal)[:2]) < 0.015:
                self.phase, self._count = "lower", 0
            return goal, 1.0
        if self.phase == "lower":
            goal = np.array([basket[0], basket[1], self.release_z])
            if abs(eef[2] - self.release_z) < 0.015 or self._tick(30):
                self.phase, self._count = "release", 0
            return goal, 1.0
        goal = np.array([basket[0], basket[1], self.carry_z])  # release: open, then rise
        return (goal if self._tick(RELEASE_STEPS) else np.array([basket[0], basket[1], self.release_z])), -1.0

    def _tick(self, steps: int) -> bool:
        self._count += 1
        return self._count >= steps

    def act(self, obs: dict | None = None) -> np.ndarray:
        """The clean action for the env's current state; the noisy executed one is `last_executed`."""
        d = self.env.data
        site = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
        eef, rot = np.array(d.site_xpos[site]), np.array(d.site_xmat[site]).reshape(3, 3)
        goal, grip = self._goal(eef)
        clean = np.zeros(7, np.float32)
        clean[:3] = np.clip(POS_GAIN * (goal - eef), -1, 1)
        clean[3:6] = np.clip(ROT_GAIN * _rot_error(rot, self.target_rot), -1, 1)
        clean[6] = grip
        executed = clean
        if self.noise > 0 and self._rng.random() < 0.5:
            executed = clean.copy()
            executed[:6] = np.clip(clean[:6] + self._rng.normal(0.0, self.noise, 6), -1, 1)
        self.last_clean, self.last_executed = clean, executed
        return clean

    def act_pair(self, obs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        clean = self.act(obs)
        return self.last_executed, clean

    @property
    def phase_name(self) -> str:
        return self.phase


def make_expert(env, noise: float = 0.0, seed: int = 0) -> LiberoObjectExpert:
    return LiberoObjectExpert(env, noise=noise, seed=seed)

"""`TabletopEnv`: the gymnasium environment over the tabletop scene.

Control runs at 10 Hz: each `step` moves the mocap target of the hand (clamped to the workspace and to within
`MAX_LEAD` of the actual hand, so a blocked hand does not run away), sets the finger targets and runs
`N_SUBSTEPS` physics steps. Observations: two RGB cameras, an 8-wide proprio state and the instruction.

state  = [tcp_x, tcp_y, tcp_z, sin(yaw), cos(yaw), finger_l, finger_r, grip_cmd]   (metres / unitless)
action = [dx, dy, dz, dyaw, grip] in [-1, 1]; dx..dz scale to POS_SCALE m, dyaw to YAW_SCALE rad;
         grip > 0 closes the fingers, grip <= 0 opens them.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from worldpilot.sim import perturbations as _pert
from worldpilot.sim.tabletop import scene as S
from worldpilot.sim.tabletop.layout import Episode, sample_episode
from worldpilot.sim.tabletop.render import AGENTVIEW, CameraPose, FastRenderer, RenderedEnv
from worldpilot.sim.tabletop.tasks import SUCCESS, TASKS

POS_SCALE = 0.02  # m per step at |a| = 1
YAW_SCALE = 0.15  # rad per step at |a| = 1
YAW_LIMIT = np.pi / 2
MAX_LEAD = 0.03  # mocap target stays within this of the actual TCP (per axis)
WORKSPACE_LO = np.array([-0.30, -0.40, 0.004])  # TCP bounds
WORKSPACE_HI = np.array([0.30, 0.40, 0.35])
TCP_START = np.array([-0.12, 0.0, 0.30])
STATE_NAMES = ("tcp_x", "tcp_y", "tcp_z", "sin_yaw", "cos_yaw", "finger_l", "finger_r", "grip_cmd")
ACTION_NAMES = ("dx", "dy", "dz", "dyaw", "grip")
STATE_LOW = np.array([-0.5, -0.5, -0.1, -1, -1, 0, 0, -1], np.float32)  # loose: the workspace plus a margin
STATE_HIGH = np.array([0.5, 0.5, 0.5, 1, 1, 0.06, 0.06, 1], np.float32)

# Model arrays that perturbations / visual randomization modify; restored on every reset.
_MUTABLE = ("light_dir", "light_pos", "light_diffuse", "light_ambient", "light_specular", "geom_matid", "geom_rgba",
            "mat_rgba", "body_pos", "geom_contype", "geom_conaffinity", "geom_group", "body_gravcomp")


class TabletopEnv(RenderedEnv, gym.Env):
    """Language-conditioned tabletop manipulation; see docs/sim.md for tasks, layouts and perturbations."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}
    camera_names = ("agentview", "wrist")
    state_dim = len(STATE_NAMES)
    action_dim = len(ACTION_NAMES)
    randomize_modes = ("visual", "appearance")

    def __init__(self, task: str, image_size: int = 64, perturbation=None, randomize: str | None = None):
        if task not in TASKS:
            raise KeyError(f"unknown task {task!r}; choose from {sorted(TASKS)}")
        self.check_randomize(randomize)
        self.task, self.spec_ = task, TASKS[task]
        self.image_size, self.randomize = image_size, randomize
        self.set_perturbation(perturbation)
        self.max_steps = self.spec_.max_steps
        self.render_mode = "rgb_array"
        self.model, self.ids = S.build_model(buffer_size=image_size)
        self.data = mujoco.MjData(self.model)
        self._defaults = {k: getattr(self.model, k).copy() for k in _MUTABLE}
        self._renderer = FastRenderer(self.model, image_size)
        img = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "agentview": img,
                "wrist": img,
                "state": gym.spaces.Box(STATE_LOW, STATE_HIGH, (self.state_dim,), np.float32),
                "instruction": gym.spaces.Text(max_length=256, charset=_CHARSET),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        self.episode: Episode | None = None
        self.camera_pose: CameraPose = AGENTVIEW
        self.instruction = ""
        self._target = TCP_START.copy()
        self._yaw_target = 0.0
        self._grip = -1.0
        self._t = 0
        self._init_pos: dict[str, np.ndarray] = {}
        self._noise_rng = np.random.default_rng(0)

    # --- gymnasium API ------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        ep_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        rng = np.random.default_rng(ep_seed)
        m, d = self.model, self.data
        for k, v in self._defaults.items():
            getattr(m, k)[:] = v
        mujoco.mj_resetData(m, d)
        pose = AGENTVIEW
        if self.randomize is not None:  # "appearance": the same draws as "visual", the camera kept
            pose = _pert.randomize_visual(m, self.ids, np.random.default_rng([ep_seed, 7]), pose,
                                          move_camera=self.randomize == "visual")
        p = self.perturbation
        extra, displaced = p.layout() if p is not None else (0, False)
        self.episode = sample_episode(self.task, rng, extra_distractors=extra, displaced=displaced)
        self._lay_out(self.episode)
        offset, dyaw = p.robot_offset() if p is not None else (np.zeros(3), 0.0)
        jitter = rng.uniform(-_pert.TRAIN_START_JITTER, _pert.TRAIN_START_JITTER, 3)
        if np.any(offset):  # the robot axis: its offset alone, so the start leaves the training starts' box
            jitter = np.zeros(3)
        tcp0 = np.clip(TCP_START + jitter + offset, WORKSPACE_LO, WORKSPACE_HI)
        self._set_hand(tcp0, float(np.clip(dyaw, -YAW_LIMIT, YAW_LIMIT)))
        if p is not None:
            p.apply_scene(m, self.ids)
            pose = p.camera_pose(pose)
        self.camera_pose = pose
        self._renderer.set_pose(pose)
        self.instruction = self.episode.instruction
        if p is not None:
            self.instruction = p.instruction(self.task, self.episode, self.instruction)
        self._noise_rng = np.random.default_rng([ep_seed, 11] + ([p.seed] if p is not None else []))
        for _ in range(S.N_SUBSTEPS):  # let objects settle with the hand held still
            mujoco.mj_step(m, d)
        self._t = 0
        self._init_pos = {n: self.object_pos(n).copy() for n in self.episode.objects}
        return self._obs(), self._info()

    def _advance(self, action) -> bool:
        """One control step without rendering (what `step` does before it renders); returns success."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.action_dim), -1.0, 1.0)
        tcp = self.tcp
        target = np.clip(self._target + a[:3] * POS_SCALE, WORKSPACE_LO, WORKSPACE_HI)
        self._target = np.clip(target, tcp - MAX_LEAD, tcp + MAX_LEAD)
        self._yaw_target = float(np.clip(self._yaw_target + a[3] * YAW_SCALE, -YAW_LIMIT, YAW_LIMIT))
        self._grip = 1.0 if a[4] > 0 else -1.0
        self._apply_controls()
        for _ in range(S.N_SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        self._t += 1
        return bool(SUCCESS[self.task](self))

    # --- privileged accessors (experts, success predicates, tests) ---------------------------------------------

    @property
    def tcp(self) -> np.ndarray:
        return self.data.xpos[self.ids.hand_body] - np.array([0.0, 0.0, S.TCP_OFFSET])

    @property
    def yaw(self) -> float:
        return S.quat_yaw(self.data.xquat[self.ids.hand_body])

    @property
    def finger_gap(self) -> float:
        ql, qr = (self.data.qpos[i] for i in self.ids.finger_qpos)
        return float(2 * S.FINGER_OPEN - ql - qr)

    @property
    def gripper_closed(self) -> bool:
        return self._grip > 0

    @property
    def drawer_q(self) -> float:
        return float(self.data.qpos[self.ids.drawer_qpos])

    @property
    def steps(self) -> int:
        return self._t

    def object_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.ids.objects[name]]

    def object_yaw(self, name: str) -> float:
        return S.quat_yaw(self.data.xquat[self.ids.objects[name]])

    def initial_object_pos(self, name: str) -> np.ndarray:
        return self._init_pos[name]

    def plate_pos(self, color: str) -> np.ndarray:
        return self.data.xpos[self.ids.plates[color]]

    def container_pos(self) -> np.ndarray:
        return self.data.xpos[self.ids.container]

    def drawer_pos(self) -> np.ndarray:
        """Centre of the drawer tray (moves as the drawer opens)."""
        return self.data.xpos[self.ids.drawer_body]

    def handle_pos(self) -> np.ndarray:
        ox = S.TRAY_IN_X + 2 * S.TRAY_WALL
        return self.drawer_pos() + np.array([-ox - S.HANDLE_OUT, 0.0, S.HANDLE_Z])

    def touching(self, name: str) -> bool:
        """Whether either finger (or the palm) is in contact with the object."""
        g = self.ids.object_geom[name]
        hand = self.ids.hand_geoms
        for pair in self.data.contact.geom[: self.data.ncon]:
            if (pair[0] == g and pair[1] in hand) or (pair[1] == g and pair[0] in hand):
                return True
        return False

    # --- internals -----------------------------------------------------------------------------------------------

    def _lay_out(self, ep: Episode) -> None:
        m, d, ids = self.model, self.data, self.ids
        for name, body in ids.objects.items():
            qa = ids.object_qpos[name]
            g = ids.object_geom[name]
            if name in ep.objects:
                x, y, yaw = ep.objects[name]
                d.qpos[qa : qa + 3] = (x, y, S.OBJECT_HALF + 0.0005)
                d.qpos[qa + 3 : qa + 7] = S.yaw_quat(yaw)
            else:  # parked below the floor, no contacts, weightless
                m.geom_contype[g] = m.geom_conaffinity[g] = 0
                m.geom_group[g] = S.HIDDEN_GROUP
                m.body_gravcomp[body] = 1.0
                d.qpos[qa : qa + 3] = (3.0 + 0.2 * list(ids.objects).index(name), 3.0, -2.0)
        for color, body in ids.plates.items():
            x, y = ep.plates.get(color, (3.0, -3.0 - 0.2 * list(ids.plates).index(color)))
            m.body_pos[body] = (x, y, 0.0 if color in ep.plates else -2.0)
            if color not in ep.plates:
                m.geom_group[self.ids.plate_geom[color]] = S.HIDDEN_GROUP
        for name, color in ep.eval_colors.items():  # the layout axis's evaluation-only objects (reset next episode)
            m.geom_rgba[ids.geom_of(name), :3] = S.EVAL_COLORS[color]
        m.body_pos[ids.container] = (*ep.container, 0.0)
        m.body_pos[ids.housing] = (*ep.housing, 0.0)
        d.qpos[ids.drawer_qpos] = ep.drawer_q

    def _set_hand(self, tcp: np.ndarray, yaw: float) -> None:
        d = self.data
        pos = tcp + np.array([0.0, 0.0, S.TCP_OFFSET])
        qa = self.ids.hand_qpos
        d.qpos[qa : qa + 3], d.qpos[qa + 3 : qa + 7] = pos, S.yaw_quat(yaw)
        self._target, self._yaw_target, self._grip = tcp.copy(), yaw, -1.0
        self._apply_controls()
        mujoco.mj_forward(self.model, d)

    def _apply_controls(self) -> None:
        d = self.data
        d.mocap_pos[self.ids.mocap] = self._target + np.array([0.0, 0.0, S.TCP_OFFSET])
        d.mocap_quat[self.ids.mocap] = S.yaw_quat(self._yaw_target)
        d.ctrl[:] = S.FINGER_TRAVEL if self._grip > 0 else 0.0

    def _state(self) -> np.ndarray:
        yaw = self.yaw
        ql, qr = (self.data.qpos[i] for i in self.ids.finger_qpos)
        s = (*self.tcp, np.sin(yaw), np.cos(yaw), S.FINGER_OPEN - ql, S.FINGER_OPEN - qr, self._grip)
        return np.asarray(s, dtype=np.float32)

    def _obs(self) -> dict:
        agent = self._renderer.render(self.data)
        wrist = self._renderer.render(self.data, self.ids.wrist_cam)
        if self.perturbation is not None:
            agent = self.perturbation.corrupt_image(agent, self._noise_rng)
        return {"agentview": agent, "wrist": wrist, "state": self._state(), "instruction": self.instruction}

    def _info(self, success: bool = False) -> dict:
        return {"success": success, "task": self.task, "steps": self._t}


_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.'-!?;:"

"""`MetaworldEnv`: a Metaworld (v3) task behind the tabletop's env interface, for collect, eval and the demo.

Observations as the tabletop gives them: `agentview` (a free corner camera over the table, so the camera axis
can orbit it) and `wrist` (Metaworld's gripperPOV camera), uint8 HxWx3 at `image_size`; `state` float32
[hand_x, hand_y, hand_z, gripper_open] (Metaworld's proprioception: end-effector position in metres and the
normalised finger opening, 0 closed .. 1 open); `instruction`. Action: Metaworld's own 4-D [dx, dy, dz, grip]
in [-1, 1] (xyz scaled by the task's action_scale, 1 cm; grip > 0 closes). Control at Metaworld's 80 Hz
(frame_skip 5 at 2.5 ms). `reset(seed)` seeds the task's object / goal sampling (`_freeze_rand_vec` off), so
a seed reproduces a scene and another seed moves the objects. Of Metaworld's sites only the task's goal markers are drawn (a
reach or push goal is otherwise invisible).
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from worldpilot.sim.metaworld import scene as MS
from worldpilot.sim.metaworld.tasks import ALL_TASKS, check_task, instruction, paraphrase
from worldpilot.sim.tabletop.render import CameraPose, FastRenderer, RenderedEnv

STATE_NAMES = ("hand_x", "hand_y", "hand_z", "gripper_open")
ACTION_NAMES = ("dx", "dy", "dz", "grip")
MAX_STEPS = 500  # Metaworld's max_path_length
LAYOUT_SCALE_PER_LEVEL = 0.2  # layout axis: the object / goal sampling box grows by this per level
_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.'-!?;:"


def _make_task_env(task: str):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[task]()
    env._partially_observable = False  # the goal is in the 39-D vector the scripted policies read ...
    del env.sawyer_observation_space  # ... and in the (cached) bounds Metaworld clips that vector to
    env._freeze_rand_vec = False  # new object positions on every reset ...
    env.seeded_rand_vec = True  # ... drawn from env.np_random, which reset(seed) seeds
    env._set_task_called = True
    env.max_path_length = 10**9  # episode length is ours (max_steps); Metaworld would raise at its own limit
    env.np_random = np.random.default_rng(0)
    env.reset()  # sets the goal (whose sites stay drawn), the initial qpos and the hand's start
    return env


class MetaworldEnv(RenderedEnv, gym.Env):
    """One Metaworld task; see docs/metaworld.md for cameras, perturbation axes and expert success."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 80}
    camera_names = ("agentview", "wrist")
    state_dim = len(STATE_NAMES)
    action_dim = len(ACTION_NAMES)

    def __init__(self, task: str, image_size: int = 64, perturbation=None, randomize: str | None = None,
                 max_steps: int = MAX_STEPS):
        check_task(task)
        self.check_randomize(randomize)
        self.task, self.image_size, self.randomize, self.max_steps = task, image_size, randomize, int(max_steps)
        self.set_perturbation(perturbation)
        self.render_mode = "rgb_array"
        self.mw = _make_task_env(task)
        self.model, self.data = self.mw.model, self.mw.data
        self.model.vis.quality.offsamples = 0
        self._defaults = {k: getattr(self.model, k).copy() for k in MS.MUTABLE}
        self._headlight = MS.headlight(self.model)
        self._hand_init = np.array(self.mw.hand_init_pos, float)
        self._reset_space = (self.mw._random_reset_space.low.copy(), self.mw._random_reset_space.high.copy())
        self._renderer = FastRenderer(self.model, image_size)
        _show_only_goal_sites(self.model, self.mw)
        self.wrist_cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, MS.WRIST_CAMERA)
        MS.group_arm_links(self.model)  # the arm behind the gripper camera: skipped there (same pixels, ~3x faster)
        self._renderer.option.geomgroup[MS.ARM_GROUP] = 1
        self._renderer.skip_group(self.wrist_cam, MS.ARM_GROUP)
        img = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict({
            "agentview": img, "wrist": img,
            "state": gym.spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
            "instruction": gym.spaces.Text(max_length=256, charset=_CHARSET)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        self.camera_pose: CameraPose = MS.AGENTVIEW
        self.instruction = instruction(task)
        self.raw_obs = np.zeros(39)
        self.episode_seed: int | None = None
        self._t = 0
        self._noise_rng = np.random.default_rng(0)

    # --- gymnasium API ------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        ep_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        self.episode_seed = ep_seed
        m, p = self.model, self.perturbation
        for k, v in self._defaults.items():
            getattr(m, k)[:] = v
        MS.restore_headlight(m, self._headlight)
        self._place_robot_and_layout(p)
        self.mw.np_random = np.random.default_rng([ep_seed, 3])  # the task's object / goal sampling
        self.raw_obs, _ = self.mw.reset()
        pose = MS.AGENTVIEW
        if self.randomize == "visual":
            pose = MS.randomize_visual(m, np.random.default_rng([ep_seed, 7]), pose)
        self.instruction = instruction(self.task)
        if p is not None:
            self._apply_scene(p)
            pose = _camera_pose(p, pose)
            if p.axis == "language":
                self.instruction = paraphrase(self.task, p.level, p._rng(ALL_TASKS.index(self.task)))
        self.camera_pose = pose
        self._renderer.set_pose(pose)
        mujoco.mj_forward(m, self.data)
        self._noise_rng = np.random.default_rng([ep_seed, 11] + ([p.seed] if p is not None else []))
        self._t = 0
        return self._obs(), self._info()

    def _advance(self, action) -> bool:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action: expected {self.action_dim} values {ACTION_NAMES}, found shape {a.shape}")
        self.raw_obs, _, _, _, info = self.mw.step(np.clip(a, -1.0, 1.0))
        self._t += 1
        return bool(info["success"])

    def close(self) -> None:
        super().close()
        self.mw.close()

    # --- accessors (experts, tests) -----------------------------------------------------------------------------

    @property
    def steps(self) -> int:
        return self._t

    @property
    def hand_pos(self) -> np.ndarray:
        return np.asarray(self.raw_obs[:3], np.float64)

    def object_pos(self) -> np.ndarray:
        """The main object's position (Metaworld's observation slot 4:7)."""
        return np.asarray(self.raw_obs[4:7], np.float64)

    @property
    def goal(self) -> np.ndarray:
        return np.asarray(self.mw._target_pos, np.float64)

    @property
    def reset_space(self) -> tuple[np.ndarray, np.ndarray]:
        return self.mw._random_reset_space.low.copy(), self.mw._random_reset_space.high.copy()

    # --- internals -----------------------------------------------------------------------------------------------

    def _place_robot_and_layout(self, p) -> None:
        """Robot axis: shift the hand's start; layout axis: widen the object / goal sampling box and draw only
        outside the task's own box (where no training scene puts its objects and goal)."""
        from gymnasium.spaces import Box

        offset, _ = p.robot_offset() if p is not None else (np.zeros(3), 0.0)  # Metaworld's hand has no yaw
        self.mw.hand_init_pos = np.clip(self._hand_init + offset, self.mw.mocap_low, self.mw.mocap_high)
        low, high = self._reset_space
        self.mw.__dict__.pop("_get_state_rand_vec", None)  # the task's own sampler, unless the layout axis is on
        if p is not None and p.axis == "layout":
            low, high = MS.widen_reset_space(low, high, 1.0 + LAYOUT_SCALE_PER_LEVEL * p.level)
            train_low, train_high, mw = *self._reset_space, self.mw

            def outside() -> np.ndarray:  # the evaluation pool: every draw outside the training scenes' box
                mw._last_rand_vec = MS.outside_training_box(mw.np_random, low, high, train_low, train_high)
                return mw._last_rand_vec

            self.mw._get_state_rand_vec = outside
        self.mw._random_reset_space = Box(low, high, dtype=np.float64)

    def _apply_scene(self, p) -> None:
        prm = p.params
        if p.axis == "light":
            MS.set_light(self.model, prm["intensity"], prm["tint"], prm["tint_strength"], prm["axis"], prm["angle"])
        elif p.axis == "background":
            MS.set_background(self.model, _pick(prm["table_mat"], MS.TABLE_ALTERNATIVES), prm["table_tint"],
                              _pick(prm["room_mat"], MS.ROOM_ALTERNATIVES), prm["room_tint"])

    def _state(self) -> np.ndarray:
        return np.asarray(self.raw_obs[:4], dtype=np.float32)

    def _obs(self) -> dict:
        agent = self._renderer.render(self.data)
        wrist = self._renderer.render(self.data, self.wrist_cam)
        if self.perturbation is not None:
            agent = self.perturbation.corrupt_image(agent, self._noise_rng)
        return {"agentview": agent, "wrist": wrist, "state": self._state(), "instruction": self.instruction}

    def _info(self, success: bool = False) -> dict:
        return {"success": success, "task": self.task, "steps": self._t}


def _pick(tabletop_name: str | None, choices: tuple[str, ...]) -> str | None:
    """The background axis draws a tabletop material name (or None); map it onto a Metaworld material."""
    from worldpilot.sim.perturbations import BACKGROUND_ALTERNATIVES

    if tabletop_name is None:
        return None
    return choices[BACKGROUND_ALTERNATIVES.index(tabletop_name) % len(choices)]


def _show_only_goal_sites(model: mujoco.MjModel, mw) -> None:
    """Hide every site except the task's goal markers (Metaworld's `_target_site_config`)."""
    goals = {name for name, _ in mw._target_site_config}
    for i in range(model.nsite):
        if model.site(i).name not in goals:
            model.site_rgba[i, 3] = 0.0


def _camera_pose(p, pose: CameraPose) -> CameraPose:
    """The camera axis on the corner view. Its azimuth offset always turns away from the robot (an orbit the
    other way runs the camera into the arm's base within 20 degrees); the rest is as on the tabletop."""
    if p.axis != "camera":
        return pose
    prm = p.params
    pose = pose.orbit(abs(prm["d_azimuth"]), prm["d_elevation"], prm["distance_scale"])
    return pose.look_offset(prm["look_azimuth"], prm["look_elevation"])

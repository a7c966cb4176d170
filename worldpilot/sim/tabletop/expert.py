"""Scripted experts: waypoint state machines over privileged sim state, one plan per task.

Each phase names a TCP goal (recomputed every step from live object / drawer positions, so the expert
recovers when pushed off course), a yaw goal, the gripper command and when it is done. `noise` perturbs the
executed action on a random half of the steps (Gaussian, std `noise`) while `act` keeps returning the clean
action for recording; the perturbed one is `last_executed` (or use `act_pair`).

`kick` is DART-style: near an approach's end (the hand within KICK_RADIUS of where the phase takes it, in the
phases that line the hand up over an object or a goal) each step starts, with probability `kick`, a short lateral
shove of the executed action (1-2 steps at 1-2 cm a step, a random direction). The recorded clean action is the
correction from wherever the shove left the hand, so the demonstrations show what to do 1-4 cm off the line
during a descent, states the clean expert never visits and a learned policy lands in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from worldpilot.sim.rollout import start_expert
from worldpilot.sim.tabletop import scene as S
from worldpilot.sim.tabletop.env import POS_SCALE, YAW_LIMIT, YAW_SCALE, TabletopEnv
from worldpilot.sim.tabletop.tasks import PUSH_TRAVEL, SUCCESS

OPEN, CLOSE = -1.0, 1.0
HOVER_Z = 0.13  # TCP height for moving around
GRASP_Z = 0.012  # TCP (fingertip) height when closing on an object resting on the table
CARRY_OFFSET = S.OBJECT_HALF - GRASP_Z  # object centre above the TCP once grasped
MAX_RETRIES = 3
KICK_PHASES = ("above", "descend", "carry", "lower")  # where the hand lines up over an object or a goal
KICK_RADIUS = 0.06  # m: kicks start only this close (xy) to the phase's target
MAX_KICKS = 6  # per episode


@dataclass
class Phase:
    """One waypoint: go to `target()` with `yaw()` and gripper `grip`; done after `wait` steps within tolerance."""

    name: str
    target: Callable[[], np.ndarray]
    grip: float
    yaw: Callable[[], float] | None = None
    tol: float = 0.006
    wait: int = 0
    max_steps: int = 50
    speed: float = 1.0  # fraction of the max step
    until: Callable[[], bool] | None = None  # replaces the position test when given
    holding: str | None = None  # this object must stay in the hand, else the plan restarts
    restart: bool = False  # a retry (lost grasp, failed placement) starts again at the last such phase


def _wrap90(a: float) -> float:
    """Angle modulo 90 degrees into [-45, 45) degrees (a block looks the same every quarter turn)."""
    return float((a + np.pi / 4) % (np.pi / 2) - np.pi / 4)


class ScriptedExpert:
    """`act(obs) -> clean action`; re-plans automatically when the env starts a new episode."""

    def __init__(self, env: TabletopEnv, noise: float = 0.0, seed: int = 0, retries: int = MAX_RETRIES,
                 kick: float = 0.0):
        self.env, self.noise, self.retries, self.kick = env, float(noise), int(retries), float(kick)
        self._rng = np.random.default_rng(seed)
        self._episode = None
        self.last_executed: np.ndarray | None = None
        self.phases: list[Phase] = []
        self._i = self._n = self._hold = self._retries = 0
        self._kick_left = self._kicks = 0
        self._kick_xy = np.zeros(2, np.float32)
        self._err = np.zeros(3)  # the current phase's target - tcp, from the last `_clean_action`

    def reset(self) -> None:
        self._episode = self.env.episode
        self.phases = _PLANS[self.env.task](self.env)
        self._i = self._n = self._hold = self._retries = 0
        self._kick_left = self._kicks = 0

    @property
    def phase(self) -> str:
        return self.phases[self._i].name if self._i < len(self.phases) else "done"

    def act(self, obs: dict | None = None) -> np.ndarray:
        if self._episode is not self.env.episode:
            self.reset()
        clean = self._clean_action()
        executed = clean
        if self.noise > 0 and self._rng.random() < 0.5:
            executed = np.clip(clean + self._rng.normal(0.0, self.noise, clean.shape), -1, 1).astype(np.float32)
        if self.kick > 0:
            executed = self._kicked(executed)
        self.last_executed = executed
        return clean

    def _kicked(self, executed: np.ndarray) -> np.ndarray:
        """`executed` with its xy replaced by the current shove, if one runs or starts now."""
        if self._kick_left == 0 and self._kicks < MAX_KICKS and self._i < len(self.phases):
            p = self.phases[self._i]
            near = np.hypot(*self._err[:2]) < KICK_RADIUS  # the phase's target, as `_clean_action` just saw it
            if p.name in KICK_PHASES and near and self._rng.random() < self.kick:
                angle = self._rng.uniform(0, 2 * np.pi)
                self._kick_xy = (self._rng.uniform(0.5, 1.0) * np.array([np.cos(angle), np.sin(angle)])).astype(np.float32)
                self._kick_left, self._kicks = int(self._rng.integers(1, 3)), self._kicks + 1
        if self._kick_left == 0:
            return executed
        self._kick_left -= 1
        out = executed.copy()
        out[:2] = self._kick_xy
        return out

    def act_pair(self, obs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(executed, clean): step the env with the first, record the second."""
        clean = self.act(obs)
        return self.last_executed, clean

    def _restart(self) -> bool:
        if self._retries >= self.retries:
            return False
        self._retries += 1
        self._i = max((j for j, q in enumerate(self.phases[: self._i + 1]) if q.restart), default=0)
        self._n = self._hold = 0
        return True

    def _held(self, name: str) -> bool:
        d = self.env.object_pos(name) - (self.env.tcp + np.array([0.0, 0.0, CARRY_OFFSET]))
        return bool(np.hypot(d[0], d[1]) < 0.025 and abs(d[2]) < 0.03)

    def _clean_action(self) -> np.ndarray:
        env = self.env
        while self._i <= len(self.phases):
            # plan finished: try again if the task is not done
            if self._i == len(self.phases) and (SUCCESS[env.task](env) or not self._restart()):
                break
            p = self.phases[self._i]
            if p.holding is not None and not self._held(p.holding) and self._restart():
                continue
            err = self._err = p.target() - env.tcp
            yaw_err = 0.0 if p.yaw is None else p.yaw() - env.yaw
            reached = p.until() if p.until is not None else (np.abs(err).max() < p.tol and abs(yaw_err) < 0.05)
            self._n += 1
            self._hold = self._hold + 1 if reached else 0
            if self._hold > p.wait or self._n > p.max_steps:
                self._i, self._n, self._hold = self._i + 1, 0, 0
                continue
            a = np.zeros(5, np.float32)
            a[:3] = np.clip(err / POS_SCALE, -p.speed, p.speed)
            a[3] = np.clip(yaw_err / YAW_SCALE, -1.0, 1.0)
            a[4] = p.grip
            return a
        return np.array([0, 0, 0, 0, OPEN], np.float32)


def make_expert(env: TabletopEnv, noise: float = 0.0, seed: int = 0, retries: int = MAX_RETRIES,
                kick: float = 0.0) -> ScriptedExpert:
    """The scripted expert for `env.task`; `retries` caps how often a failed pick / push / pull starts over;
    `kick` the per-step chance of a DART-style lateral shove near an approach's end (see the module's docstring)."""
    return ScriptedExpert(env, noise=noise, seed=seed, retries=retries, kick=kick)


# --- plans ---------------------------------------------------------------------------------------------------------


def expert_steps(env: TabletopEnv, seed: int, noise: float = 0.0):
    """Reset `env` with `seed` and run its expert without rendering (the executed actions carry `noise`, seeded
    as `collect` seeds them); yields the step index before each action, in the state the action is taken from,
    and ends with the episode (success or the step limit). sim/rollout.py's loop, physics only."""
    for step in start_expert(env, make_expert, seed, noise, render=False):  # privileged: no rendered observation
        yield step.t


def _xy_z(xy_fn: Callable[[], np.ndarray], z: float) -> Callable[[], np.ndarray]:
    return lambda: np.array([*xy_fn()[:2], z])


def _grasp_yaw(env: TabletopEnv, name: str) -> Callable[[], float]:
    if name.endswith("cylinder"):
        return lambda: 0.0
    return lambda: _wrap90(env.object_yaw(name))


def _pick(env: TabletopEnv, name: str) -> list[Phase]:
    obj = lambda: env.object_pos(name)
    grasp_at = lambda: np.array([*obj()[:2], max(GRASP_Z, obj()[2] - CARRY_OFFSET)])
    yaw = _grasp_yaw(env, name)
    return [
        Phase("above", _xy_z(obj, HOVER_Z), OPEN, yaw, tol=0.01, max_steps=40, restart=True),
        Phase("descend", grasp_at, OPEN, yaw, tol=0.005, max_steps=25),
        Phase("grasp", grasp_at, CLOSE, yaw, tol=1.0, wait=3),
        Phase("lift", _xy_z(obj, HOVER_Z), CLOSE, None, tol=0.015, max_steps=25, holding=name),
    ]


def _place(env: TabletopEnv, name: str, goal: Callable[[], np.ndarray], release_z: float,
           yaw: Callable[[], float] | None = None) -> list[Phase]:
    held = lambda: env.object_pos(name)

    def carry() -> np.ndarray:  # aim the held object, not the hand, at the goal
        return np.array([*(goal()[:2] - held()[:2] + env.tcp[:2]), HOVER_Z])

    def lower() -> np.ndarray:
        return np.array([*(goal()[:2] - held()[:2] + env.tcp[:2]), release_z])

    return [
        Phase("carry", carry, CLOSE, yaw, tol=0.006, max_steps=40, holding=name),
        Phase("lower", lower, CLOSE, yaw, tol=0.004, max_steps=25, speed=0.7, holding=name),
        Phase("release", lower, OPEN, None, tol=1.0, wait=2),
        Phase("retreat", lambda: np.array([*env.tcp[:2], max(HOVER_Z, env.object_pos(name)[2] + 0.1)]), OPEN,
              None, tol=0.01, max_steps=20),
    ]


def _plan_pick_place(env: TabletopEnv) -> list[Phase]:
    ep = env.episode
    z = 2 * S.PLATE_HALF_H + S.OBJECT_HALF - CARRY_OFFSET + 0.004
    return _pick(env, ep.target) + _place(env, ep.target, lambda: env.plate_pos(ep.goal), z)


def _plan_container(env: TabletopEnv) -> list[Phase]:
    ep = env.episode
    z = S.BOX_HEIGHT + 0.012  # release above the walls; the object drops in
    return _pick(env, ep.target) + _place(env, ep.target, env.container_pos, z)


def _plan_stack(env: TabletopEnv) -> list[Phase]:
    ep = env.episode
    base = lambda: env.object_pos(ep.goal)
    z = S.OBJECT_HALF * 2 + S.OBJECT_HALF - CARRY_OFFSET + 0.004
    align = lambda: env.yaw + _wrap90(env.object_yaw(ep.goal) - env.object_yaw(ep.target))
    if ep.target.endswith("cylinder"):
        align = None
    return _pick(env, ep.target) + _place(env, ep.target, base, z, align)


def _plan_push(env: TabletopEnv) -> list[Phase]:
    ep = env.episode
    d = 1.0 if ep.direction == "left" else -1.0
    y0 = float(env.object_pos(ep.target)[1])
    obj = lambda: env.object_pos(ep.target)
    back = S.OBJECT_HALF + S.FINGER_HALF[0] + 0.03  # fingers side by side (yaw 90 deg) make a 4 cm pusher
    yaw = lambda: YAW_LIMIT
    start = lambda: np.array([obj()[0], obj()[1] - d * back, 0.0])
    end_y = y0 + d * (PUSH_TRAVEL - S.OBJECT_HALF - S.FINGER_HALF[0])
    return [
        Phase("above", _xy_z(start, 0.1), CLOSE, yaw, tol=0.01, max_steps=40, restart=True),
        Phase("descend", _xy_z(start, 0.014), CLOSE, yaw, tol=0.005, max_steps=25),
        Phase("push", lambda: np.array([obj()[0], end_y, 0.014]), CLOSE, yaw, tol=0.004, max_steps=30, speed=0.6),
        Phase("back", lambda: np.array([obj()[0], end_y - d * 0.03, 0.014]), CLOSE, yaw, tol=0.006, max_steps=10),
        Phase("retreat", lambda: np.array([*env.tcp[:2], 0.12]), CLOSE, None, tol=0.01, max_steps=15),
    ]


def _hook(env: TabletopEnv) -> Callable[[], np.ndarray]:
    """The middle of the gap between the handle bar and the drawer front."""
    return lambda: env.handle_pos() + np.array([0.006 + (S.HANDLE_OUT - 0.006) / 2, 0.0, 0.0])


def _open_phases(env: TabletopEnv, until_q: float) -> list[Phase]:
    hook = _hook(env)
    z = S.HANDLE_Z - 0.022
    yaw = lambda: 0.0
    pull = lambda: np.array([*(hook()[:2] - np.array([0.05, 0.0])), z])
    return [
        Phase("above_handle", _xy_z(hook, 0.11), CLOSE, yaw, tol=0.006, max_steps=40, restart=True),
        Phase("into_gap", _xy_z(hook, z), CLOSE, yaw, tol=0.005, max_steps=25),
        Phase("pull", pull, CLOSE, yaw, max_steps=40, speed=0.8, until=lambda: env.drawer_q >= until_q),
        Phase("off_handle", lambda: np.array([hook()[0], hook()[1], 0.12]), OPEN, None, tol=0.01, max_steps=20),
    ]


def _plan_open(env: TabletopEnv) -> list[Phase]:
    return _open_phases(env, 0.13)


def _plan_close(env: TabletopEnv) -> list[Phase]:
    bar = env.handle_pos
    z = S.HANDLE_Z - 0.015
    front = lambda: bar() - np.array([0.03, 0.0, 0.0])
    push = lambda: np.array([bar()[0] + 0.01, bar()[1], z])
    yaw = lambda: 0.0
    return [
        Phase("above_front", _xy_z(front, 0.11), CLOSE, yaw, tol=0.008, max_steps=40, restart=True),
        Phase("descend", _xy_z(front, z), CLOSE, yaw, tol=0.006, max_steps=25),
        Phase("push", push, CLOSE, yaw, max_steps=40, speed=0.8, until=lambda: env.drawer_q <= 0.003),
        Phase("back", lambda: np.array([bar()[0] - 0.04, bar()[1], z]), CLOSE, yaw, tol=0.008, max_steps=10),
        Phase("retreat", lambda: np.array([*env.tcp[:2], 0.12]), CLOSE, None, tol=0.01, max_steps=15),
    ]


def _plan_drawer_place(env: TabletopEnv) -> list[Phase]:
    ep = env.episode
    z = S.TRAY_TOP + 0.014
    return _open_phases(env, 0.14) + _pick(env, ep.target) + _place(env, ep.target, env.drawer_pos, z)


_PLANS: dict[str, Callable[[TabletopEnv], list[Phase]]] = {
    "pick_place": _plan_pick_place,
    "place_in_container": _plan_container,
    "push": _plan_push,
    "stack": _plan_stack,
    "open_drawer": _plan_open,
    "close_drawer": _plan_close,
    "drawer_place": _plan_drawer_place,
}

"""Metaworld's own scripted policies (`metaworld.policies`) as the suite's experts.

They read Metaworld's 39-D state vector (the env keeps it as `raw_obs`), not the rendered observation. `noise`
perturbs the executed action on a random half of the steps (Gaussian, std `noise`, clipped to [-1, 1]) as the
tabletop expert does, while the clean action is the one recorded (`act_pair` -> executed, clean).

Two of MT10's policies get a small fix (`patched=True`, the default; docs/metaworld.md has the numbers): door-open
drops onto the handle only within 3 cm of its approach point (Metaworld's drops within 12 cm and can land on the
door's edge and stall there), and peg-insert-side, once the peg is lifted, keeps carrying it while the peg hangs
up to 5 cm below the hand (Metaworld's 2.5 cm sends the hand back down to the slipping peg for good).
"""

from __future__ import annotations

import functools
import warnings

import numpy as np

from worldpilot.sim.metaworld.tasks import check_task


def policy_for(task: str, patched: bool = True):
    """Metaworld's scripted policy object for `task` (e.g. pick-place-v3 -> SawyerPickPlaceV3Policy); with
    `patched`, the fixed version where there is one (see the module docstring)."""
    import metaworld.policies as P

    check_task(task)
    if patched and task in _PATCHES:
        return _patched_class(task)()
    name = "Sawyer" + "".join(w.capitalize() for w in task.split("-")) + "Policy"
    cls = getattr(P, name, None)
    if cls is None:  # a few class names do not follow the pattern (e.g. peg-insert-side -> PegInsertionSide)
        cls = _ODD_NAMES.get(task) and getattr(P, _ODD_NAMES[task])
    if cls is None:
        raise KeyError(f"task: no scripted Metaworld policy found for {task!r} (looked for {name})")
    return cls()


# Metaworld's policies clip their own gains to [-1, 1] and warn about it on every new episode; the clip is intended
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)

_ODD_NAMES = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}


class _DoorOpen:
    """door-open-v3: approach above the handle's front edge until within 3 cm (xy), then drop and pull."""

    @staticmethod
    def desired(o_d: dict) -> np.ndarray:
        pos_curr, pos_door = o_d["hand_pos"], o_d["door_pos"].copy()
        pos_door[0] -= 0.05
        approach = pos_door + np.array([0.06, 0.02, 0.0])
        if np.linalg.norm(pos_curr[:2] - approach[:2]) > 0.03:
            return approach + np.array([0.0, 0.0, 0.2])
        if abs(pos_curr[2] - pos_door[2]) > 0.04:
            return approach
        return pos_door


class _PegInsertSide:
    """peg-insert-side-v3 with a memory: once the peg is off the table it is carried while it hangs <= 5 cm below."""

    def __init__(self):
        self.carrying = False

    def desired(self, o_d: dict) -> np.ndarray:
        pos_curr, pos_peg = o_d["hand_pos"], o_d["peg_pos"]
        self.carrying = self.carrying or pos_peg[2] > 0.045
        pos_hole = np.array([-0.35, o_d["goal_pos"][1], 0.16])
        if np.linalg.norm(pos_curr[:2] - pos_peg[:2]) > 0.04:
            return pos_peg + np.array([0.0, 0.0, 0.3])
        if abs(pos_curr[2] - pos_peg[2]) > (0.05 if self.carrying else 0.025):
            return pos_peg
        if np.linalg.norm(pos_peg[1:] - pos_hole[1:]) > 0.03:
            return pos_hole + np.array([0.4, 0.0, 0.0])
        return pos_hole


# task -> (Metaworld's policy class, the fix that supplies its target position)
_PATCHES = {"door-open-v3": ("SawyerDoorOpenV3Policy", _DoorOpen),
            "peg-insert-side-v3": ("SawyerPegInsertionSideV3Policy", _PegInsertSide)}


@functools.cache
def _patched_class(task: str):
    """A subclass of the task's Metaworld policy whose target position comes from its fix's `desired`."""
    import metaworld.policies as P

    base, fix = getattr(P, _PATCHES[task][0]), _PATCHES[task][1]

    def __init__(self):
        base.__init__(self)
        self._fix = fix()

    return type(f"Patched{base.__name__}", (base,),
                {"__init__": __init__, "_desired_pos": lambda self, o_d: self._fix.desired(o_d)})


class MetaworldExpert:
    """The scripted policy of `env.task`, with executed-action noise."""

    def __init__(self, env, noise: float = 0.0, seed: int = 0, patched: bool = True):
        self.env, self.noise, self.patched = env, float(noise), bool(patched)
        self.policy = policy_for(env.task, patched)
        self._seed = int(seed)
        self._rng = np.random.default_rng([self._seed, 5])
        self.last_executed: np.ndarray | None = None
        self.last_clean: np.ndarray | None = None

    def reset(self) -> None:
        self._rng = np.random.default_rng([self._seed, 5])
        self.policy = policy_for(self.env.task, self.patched)  # fresh memory (peg-insert-side's)

    @property
    def phase(self) -> str:
        return f"step {self.env.steps}"

    def act(self, obs: dict | None = None) -> np.ndarray:
        """The clean action for the env's current state; the noisy executed one is `last_executed`."""
        clean = np.clip(self.policy.get_action(self.env.raw_obs.copy()), -1.0, 1.0).astype(np.float32)
        executed = clean
        if self.noise > 0 and self._rng.random() < 0.5:
            executed = np.clip(clean + self._rng.normal(0.0, self.noise, clean.shape), -1, 1).astype(np.float32)
        self.last_clean, self.last_executed = clean, executed
        return clean

    def act_pair(self, obs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        clean = self.act(obs)
        return self.last_executed, clean


def make_expert(env, noise: float = 0.0, seed: int = 0, patched: bool = True) -> MetaworldExpert:
    return MetaworldExpert(env, noise=noise, seed=seed, patched=patched)

"""Metaworld's own scripted policies (`metaworld.policies`) as the suite's experts.

They read Metaworld's 39-D state vector (the env keeps it as `raw_obs`), not the rendered observation. `noise`
perturbs the executed action on a random half of the steps (Gaussian, std `noise`, clipped to [-1, 1]) as the
tabletop expert does, while the clean action is the one recorded (`act_pair` -> executed, clean).
"""

from __future__ import annotations

import warnings

import numpy as np

from worldpilot.sim.metaworld.tasks import check_task


def policy_for(task: str):
    """Metaworld's scripted policy object for `task` (e.g. pick-place-v3 -> SawyerPickPlaceV3Policy)."""
    import metaworld.policies as P

    check_task(task)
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


class MetaworldExpert:
    """The scripted policy of `env.task`, with executed-action noise."""

    def __init__(self, env, noise: float = 0.0, seed: int = 0):
        self.env, self.noise = env, float(noise)
        self.policy = policy_for(env.task)
        self._seed = int(seed)
        self._rng = np.random.default_rng([self._seed, 5])
        self.last_executed: np.ndarray | None = None
        self.last_clean: np.ndarray | None = None

    def reset(self) -> None:
        self._rng = np.random.default_rng([self._seed, 5])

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


def make_expert(env, noise: float = 0.0, seed: int = 0) -> MetaworldExpert:
    return MetaworldExpert(env, noise=noise, seed=seed)

"""The one loop that steps a sim env with an actor: every expert rollout goes through `Rollout`.

`collect` records rendered observations and clean actions (sim/collect.py: `rollout`), the grounding sets take
frames of noisy expert episodes with physics only between them (sim/shards.py: `expert_frames`, the tabletop's
through it too), `expert_steps` walks a tabletop expert episode without rendering, and the oracle prior looks
ahead along the clean expert (sim/tabletop/oracle.py). Evaluation's batched policy loop (eval/rollout.py) steps
many envs in lockstep with action chunks and is its own.

An actor is anything with `act_pair(obs) -> (executed, clean)` (every suite's scripted expert): the env is stepped
with the first, the second is what a dataset records. `start_expert` resets an env and starts its expert the way
all of these do.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np


@dataclass
class Step:
    """One step, handed out before its action is taken: `t` counts from 0; `obs` is the observation the action is
    taken from (what `reset` or the last `step` returned; None when the loop runs physics only). `executed` and
    `clean` are filled in when the loop goes on to take the action (so every step but the one a caller stopped at
    has them)."""

    t: int
    obs: dict | None
    executed: np.ndarray | None = None
    clean: np.ndarray | None = None


class Rollout:
    """Step `env` with `actor` from its current state until the episode ends, yielding a `Step` before each action.

    With `obs` (the observation `reset` returned) each step is `env.step` (rendered), the actor sees its
    observation, and the episode ends when the env says terminated or truncated; without, each step is the env's
    `_advance` (physics only, -> success), the actor gets None, and the episode ends at success. It also ends when
    `until(env)` holds after a step, and after `max_steps` steps (default `env.max_steps`). Afterwards `success` is
    the last step's (`info["success"]` when rendered), `info` the last step's info (rendered only) and `t` the number
    of steps taken. A caller may stop iterating at any step; the actor is then not asked for that step's action.
    A step's actions are set when the loop goes on past it: read them after the loop, e.g. from `run()`."""

    def __init__(self, env, actor, obs: dict | None = None, until: Callable | None = None,
                 max_steps: int | None = None):
        self.env, self.actor, self.obs, self.until = env, actor, obs, until
        self.render = obs is not None
        self.max_steps = env.max_steps if max_steps is None else int(max_steps)
        self.success, self.info, self.t = False, {}, 0

    def __iter__(self) -> Iterator[Step]:
        env = self.env
        for t in range(self.max_steps):
            step = Step(t, self.obs)
            yield step
            step.executed, step.clean = self.actor.act_pair(self.obs)
            self.t = t + 1
            if self.render:
                self.obs, _, terminated, truncated, self.info = env.step(step.executed)
                self.success, over = bool(self.info["success"]), terminated or truncated
            else:
                self.success = over = bool(env._advance(step.executed))
            if over or (self.until is not None and self.until(env)):
                return

    def run(self) -> list[Step]:
        """The whole episode: every step with its observation and the actions taken from it."""
        return list(self)


def start_expert(env, make_expert: Callable, seed: int, noise: float, render: bool = True,
                 until: Callable | None = None, **expert_kwargs) -> Rollout:
    """Reset `env` with `seed` and start its expert, `make_expert(env, noise=noise, seed=seed, **expert_kwargs)`
    (seeded alike, re-planned for the new episode): the `Rollout` of that episode, rendered or physics only."""
    obs, _ = env.reset(seed=seed)
    expert = make_expert(env, noise=noise, seed=seed, **expert_kwargs)
    expert.reset()
    return Rollout(env, expert, obs if render else None, until)


class CleanActor:
    """`expert` stepping the env with its clean action (the oracle's lookahead): `act_pair` -> (clean, clean)."""

    def __init__(self, expert):
        self.expert = expert

    def act_pair(self, obs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        a = self.expert.act(obs)
        return a, a

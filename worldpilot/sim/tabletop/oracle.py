"""The scripted expert's own next actions from the simulator's current state, without disturbing the episode.

`expert_lookahead(env, expert, k)` runs the expert forward `k` control steps (no rendering) on a copy of the
MuJoCo data, with the env's controller targets and the expert's plan position saved, then puts all of it back:
the episode goes on bit for bit as if nothing had run (tested). The expert must follow the real episode (its
`act()` called once before every real step, whatever action is then taken), so that its plan advances with it.
It is the online half of the `full@oracle-prior` ceiling (`eval --oracle-prior`): Ã is what the expert would do
from here.
"""

from __future__ import annotations

import copy

import numpy as np

from worldpilot.sim.rollout import CleanActor, Rollout

_ENV_FIELDS = ("_target", "_yaw_target", "_grip", "_t")
_EXPERT_FIELDS = ("_i", "_n", "_hold", "_retries", "_kick_left", "_kicks", "_kick_xy", "_err", "phases",
                  "last_executed")  # (its `_episode` is compared by identity: kept as it is, never copied)


def expert_lookahead(env, expert, k: int) -> np.ndarray:
    """(k, A) float32: the expert's clean actions for the next k steps from env's current state (the last one
    repeated once the episode would succeed); env and expert are left exactly as they were."""
    # the expert runs on a copy of the whole MjData, derived quantities included (after a step they lag the state
    # by a substep, mj_step's forward pass coming first, and the expert reads them), swapped in for the lookahead:
    # the episode's own MjData is never touched
    d = env.data
    env.data = copy.copy(d)
    saved_env = {f: copy.copy(getattr(env, f)) for f in _ENV_FIELDS}
    if expert._episode is not env.episode:  # a new episode: the expert plans it now, as its next act would
        expert.reset()
    saved_expert = {f: copy.copy(getattr(expert, f)) for f in _EXPERT_FIELDS}
    rng_state = copy.deepcopy(expert._rng.bit_generator.state)
    try:  # the clean action, executed (collect records the same); sim/rollout.py's loop, physics only
        steps = Rollout(env, CleanActor(expert), max_steps=k).run()
    finally:
        env.data = d
        for f, v in saved_env.items():
            setattr(env, f, v)
        for f, v in saved_expert.items():
            setattr(expert, f, v)
        expert._rng.bit_generator.state = rng_state
    out = [np.asarray(step.clean, np.float32) for step in steps]
    while len(out) < k:
        out.append(out[-1])
    return np.stack(out)

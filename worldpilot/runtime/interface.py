"""`BatchPolicy`: what evaluation (`eval/rollout.py`) and the policy server (`serve/server.py`) drive.

`Policy` (runtime/policy.py) is one; a user's own policy (a wrapper, another model, a replay of recorded chunks)
serves and evaluates once it has these four members. They are asked for by name, never by inspecting
signatures:

    metadata                      {"action_horizon", "action_dim", "camera_names", "image_size", "state_dim", ...}
    infer(obs, noise, stream)     one observation dict -> {"actions": (K, A), ...}
    infer_batch(obs_list, noise, streams)   several at once -> one such dict each
    reset()                       start of an episode (re-seed, forget held priors)

`noise` is the flow's starting noise, (K, A) for `infer` and (B, K, A) for `infer_batch`, or None for the policy's
own seeded draw; a policy that samples no noise ignores it. `stream` / `streams` name each observation's robot,
env slot or episode, so a policy that keeps state per stream (a reused WAM prior) keeps them apart; one that keeps
none ignores them. Torch-free, like the rest of what the server and the client import.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

MEMBERS = ("metadata", "infer", "infer_batch", "reset")


@runtime_checkable
class BatchPolicy(Protocol):
    @property
    def metadata(self) -> dict: ...

    def infer(self, obs: dict, noise: np.ndarray | None = None, stream: str | None = None) -> dict: ...

    def infer_batch(self, obs_list: list[dict], noise: np.ndarray | None = None,
                    streams: list[str] | None = None) -> list[dict]: ...

    def reset(self) -> None: ...


def require_batch_policy(policy, who: str) -> BatchPolicy:
    """`policy`, checked to be a BatchPolicy; else a TypeError naming what it lacks."""
    missing = [m for m in MEMBERS if not hasattr(policy, m)]
    if missing:
        raise TypeError(f"{who}: {type(policy).__name__} is not a BatchPolicy: it lacks {', '.join(missing)} "
                        "(worldpilot/runtime/interface.py lists what eval and serve call)")
    return policy

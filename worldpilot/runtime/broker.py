"""Chunk-to-step execution: hand out one action per control step, asking the policy for a new chunk every n.

    broker = ActionChunkBroker(policy, replan_every=5)   # policy: in-process Policy or WebsocketClientPolicy
    broker.reset()
    action = broker.act(obs)                             # (A,) float32 for this step

The policy returns a (K, A) chunk; the broker executes its first `replan_every` actions (by default the policy's
metadata's `replan_every`, how its checkpoint is meant to run, else K, the whole chunk) and then asks again with
the observation of that step. Keeping this out of the model is the openpi convention (openpi's action-chunk
broker). Numpy only, so the light client can use it.

A caller that computes the chunks itself (evaluation asks for many envs' chunks in one batched call) passes no
policy and drives the same schedule by hand: `needs_chunk` says when to replan, `set_chunk(chunk)` hands the
chunk over, `step()` takes this control step's slice. The broker is the only place that counts the steps.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ActionChunkBroker"]


class ActionChunkBroker:
    """Wraps anything with `infer(obs) -> {"actions": (K, A), ...}` and `reset()`, or nothing (see above)."""

    def __init__(self, policy=None, replan_every: int | None = None):
        if replan_every is not None and replan_every < 1:
            raise ValueError(f"replan_every: expected >= 1, found {replan_every}")
        if replan_every is None and policy is not None:  # the checkpoint's record, sent in the metadata
            meta = getattr(policy, "metadata", None)
            replan_every = meta.get("replan_every") if isinstance(meta, dict) else None
            if replan_every is not None and (not isinstance(replan_every, int) or replan_every < 1):
                raise ValueError(f"policy metadata 'replan_every': expected an integer >= 1, found {replan_every!r}")
        self.policy, self.replan_every = policy, replan_every
        self._chunk: dict | None = None
        self._step = 0  # index of the next action in the current chunk
        self.num_inferences = 0

    @property
    def needs_chunk(self) -> bool:
        """True when the current chunk is used up (or none was given yet): this step asks for a new one."""
        return self._chunk is None

    def set_chunk(self, chunk: dict) -> None:
        """Start executing `chunk` (a policy's `infer` answer) from its first action."""
        horizon = len(chunk["actions"])
        if self.replan_every is not None and self.replan_every > horizon:
            raise ValueError(f"replan_every ({self.replan_every}) exceeds the policy's chunk of {horizon} actions")
        self._chunk, self._step = chunk, 0
        self.num_inferences += 1

    def step(self) -> dict:
        """This control step's slice of the current chunk (see `infer`); the chunk is dropped once used up."""
        if self._chunk is None:
            raise RuntimeError("ActionChunkBroker.step: no chunk to execute (check needs_chunk and call set_chunk)")
        k = len(self._chunk["actions"])
        out = {key: (v[self._step] if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == k else v)
               for key, v in self._chunk.items()}
        out["chunk_step"] = self._step
        self._step += 1
        if self._step >= (self.replan_every or k):
            self._chunk = None
        return out

    def infer(self, obs: dict) -> dict:
        """openpi-style: the current chunk's dict with every (K, ...) array sliced at this step (so "actions"
        is (A,)), plus `chunk_step` (0 right after a replan). Other entries (timing) pass through."""
        if self._chunk is None:
            if self.policy is None:
                raise RuntimeError("ActionChunkBroker.infer: no policy to ask; call set_chunk before step")
            self.set_chunk(self.policy.infer(obs))
        return self.step()

    def act(self, obs: dict) -> np.ndarray:
        """This step's action, (A,) float32."""
        return np.asarray(self.infer(obs)["actions"], dtype=np.float32)

    def reset(self) -> None:
        """New episode: drop the current chunk and reset the policy."""
        self._chunk = None
        self._step = 0
        if self.policy is not None:
            self.policy.reset()

"""Adaptive WAM querying: reuse a stream's last prior while its scene has not changed much.

The paper runs the frozen WAM at every decision step (section 3.4), which costs about as much as the VLA itself on
this machine. `PriorReuse` keeps, per *stream* (one robot, env slot or episode), the last prior the WAM gave and
how many decisions ago; a stream gets a fresh prior when its prior is `every` decisions old, or (with `trigger`)
when the robot's normalized state has moved by more than `trigger` (L2) since that prior was computed, and at the
start of each stream. `every=1` without a trigger is the paper: a fresh prior at every decision.

    reuse = PriorReuse(every=4)
    need = reuse.need(["env0", "env1"], states)   # which samples must query the WAM now
    ... reuse.store(stream, prior_of_that_sample, state) for each of them ...
    prior, ages = reuse.take(["env0", "env1"])     # the batched prior, each sample's age in decisions
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from worldpilot.types import Observation, WamPrior

PRIOR_FIELDS = ("latent", "trajectory", "trajectory_mask", "image", "uncertainty")  # what a held prior keeps


def select_prior(prior: WamPrior, idx: list[int]) -> WamPrior:
    """The rows `idx` of a batched prior."""
    return WamPrior(**{f: None if getattr(prior, f) is None else getattr(prior, f)[idx] for f in PRIOR_FIELDS})


def stack_priors(priors: list[WamPrior]) -> WamPrior:
    """Batched priors (each of batch 1 or more) joined along the batch."""
    fields = {}
    for f in PRIOR_FIELDS:
        parts = [getattr(p, f) for p in priors]
        if any(x is None for x in parts) and not all(x is None for x in parts):
            raise ValueError(f"stack_priors: WamPrior.{f} is given for some samples and not for others")
        fields[f] = None if parts[0] is None else torch.cat(parts)
    return WamPrior(**fields)


def select_observation(obs: Observation, idx: list[int]) -> Observation:
    """The rows `idx` of a batched observation (without its precomputed encoder outputs)."""
    pick = (lambda t: None if t is None else t[idx])  # noqa: E731
    return Observation(obs.images[idx], [obs.instruction[i] for i in idx], pick(obs.state), None, pick(obs.proprio))


def _device(prior: WamPrior):
    return next((getattr(prior, f).device for f in PRIOR_FIELDS if getattr(prior, f) is not None), "cpu")


@dataclass
class _Held:
    prior: WamPrior  # batch 1
    state: torch.Tensor | None  # the normalized state it was computed at
    age: int = 0  # decisions since it was computed


class PriorReuse:
    def __init__(self, every: int = 1, trigger: float | None = None):
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"prior_every: expected an integer >= 1 (1 = a fresh WAM prior at every decision), "
                             f"found {every!r}")
        if trigger is not None and not trigger > 0:
            raise ValueError(f"prior_trigger: expected a state change > 0 (normalized units) or None, found {trigger!r}")
        self.every, self.trigger = every, trigger
        self._held: dict[str, _Held] = {}

    @property
    def active(self) -> bool:
        """Whether priors are ever reused (else every decision queries the WAM, as in the paper)."""
        return self.every > 1 or self.trigger is not None

    @property
    def settings(self) -> dict | None:
        return {"every": self.every, "trigger": self.trigger} if self.active else None

    def reset(self, stream: str | None = None) -> None:
        """Forget one stream's prior (its next decision queries the WAM), or every stream's."""
        if stream is None:
            self._held.clear()
        else:
            self._held.pop(str(stream), None)

    def need(self, streams: list[str], states: torch.Tensor | None) -> list[bool]:
        """Per sample: True when its stream must query the WAM at this decision."""
        if len(set(streams)) != len(streams):
            raise ValueError(f"streams: each sample of a batch needs its own stream id, found {list(streams)}")
        out = []
        for i, s in enumerate(streams):
            h = self._held.get(str(s))
            moved = (self.trigger is not None and states is not None and h is not None and h.state is not None
                     and float((states[i].float().cpu() - h.state).norm()) > self.trigger)
            out.append(h is None or h.age >= self.every or moved)
        return out

    def store(self, stream: str, prior: WamPrior, state: torch.Tensor | None) -> None:
        """A fresh prior (batch 1) for `stream`, computed at normalized `state` (S,) or None."""
        self._held[str(stream)] = _Held(prior, None if state is None else state.float().cpu().clone())

    def take(self, streams: list[str]) -> tuple[WamPrior, list[int]]:
        """The held priors of `streams` as one batch and their ages (decisions since computed); each then ages by
        one decision."""
        held = [self._held[str(s)] for s in streams]
        ages = [h.age for h in held]
        for h in held:
            h.age += 1
        prior = stack_priors([h.prior for h in held])
        return replace(prior, age=torch.tensor(ages, dtype=torch.long, device=_device(prior))), ages

"""Adaptive WAM querying: reuse a stream's last prior while its scene has not changed much.

The paper runs the frozen WAM at every decision step (section 3.4), which costs about as much as the VLA itself on
this machine. `PriorReuse` keeps, per *stream* (one robot, env slot or episode), the last prior the WAM gave and
how many decisions ago; a stream gets a fresh prior when its prior is `every` decisions old, or (with `trigger`)
when the robot's normalized state has moved by more than `trigger` (L2) since that prior was computed, and at the
start of each stream. With `feature_trigger` it re-queries when the VLA's own features (the backbone's H, mean-pooled) have moved by more
than that fraction of their norm. `every=1` without a trigger is the paper: a fresh prior at every decision.
`worldpilot.runtime.prior_plan.PriorPlan` gathers these settings with the WAM's stop step and the asynchronous mode, as
`eval` and `serve` pass them to `Policy`.

    reuse = PriorReuse(every=4)
    need = reuse.need(["env0", "env1"], states)   # which samples must query the WAM now
    ... reuse.store(stream, prior_of_that_sample, state) for each of them ...
    prior, ages = reuse.take(["env0", "env1"])     # the batched prior, each sample's age in decisions
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from worldpilot.runtime.prior_plan import check_reuse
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


def _with_ages(priors: list[WamPrior], ages: list[int]) -> WamPrior:
    """Held priors (batch 1 each) as one batch, each with its age in decisions (WamPrior.age)."""
    prior = stack_priors(priors)
    device = next((getattr(prior, f).device for f in PRIOR_FIELDS if getattr(prior, f) is not None), "cpu")
    return replace(prior, age=torch.tensor(ages, dtype=torch.long, device=device))


def _check_streams(streams: list[str]) -> None:
    if len(set(streams)) != len(streams):
        raise ValueError(f"streams: each sample of a batch needs its own stream id, found {list(streams)}")


@dataclass
class _Held:
    prior: WamPrior  # batch 1
    state: torch.Tensor | None  # the normalized state it was computed at
    feature: torch.Tensor | None = None  # the VLA's pooled features (d,) at that decision
    age: int = 0  # decisions since it was computed


def _moved(now: torch.Tensor | None, then: torch.Tensor | None, limit: float | None, relative: bool) -> bool:
    if limit is None or now is None or then is None:
        return False
    change = float((now.float().cpu() - then).norm())
    return change > limit * (float(then.norm()) if relative else 1.0)


class PriorReuse:
    def __init__(self, every: int = 1, trigger: float | None = None, feature_trigger: float | None = None):
        check_reuse(every, trigger, feature_trigger)
        self.every, self.trigger, self.feature_trigger = every, trigger, feature_trigger
        self._held: dict[str, _Held] = {}

    @property
    def active(self) -> bool:
        """Whether priors are ever reused (else every decision queries the WAM, as in the paper)."""
        return self.every > 1 or self.trigger is not None or self.feature_trigger is not None

    @property
    def settings(self) -> dict | None:
        if not self.active:
            return None
        return {"every": self.every, "trigger": self.trigger,
                **({"feature_trigger": self.feature_trigger} if self.feature_trigger is not None else {})}

    def reset(self, stream: str | None = None) -> None:
        """Forget one stream's prior (its next decision queries the WAM), or every stream's."""
        if stream is None:
            self._held.clear()
        else:
            self._held.pop(str(stream), None)

    def need(self, streams: list[str], states: torch.Tensor | None,
             features: torch.Tensor | None = None) -> list[bool]:
        """Per sample: True when its stream must query the WAM at this decision. `features` (B, d): the VLA's
        pooled features of this decision (for `feature_trigger`)."""
        _check_streams(streams)
        out = []
        for i, s in enumerate(streams):
            h = self._held.get(str(s))
            if h is None or h.age >= self.every:
                out.append(True)
                continue
            out.append(_moved(None if states is None else states[i], h.state, self.trigger, False)
                       or _moved(None if features is None else features[i], h.feature, self.feature_trigger, True))
        return out

    def store(self, stream: str, prior: WamPrior, state: torch.Tensor | None,
              feature: torch.Tensor | None = None) -> None:
        """A fresh prior (batch 1) for `stream`, computed at normalized `state` (S,) or None (and with the VLA's
        pooled `feature` (d,) of that decision, or None)."""
        keep = (lambda t: None if t is None else t.detach().float().cpu().clone())  # noqa: E731
        self._held[str(stream)] = _Held(prior, keep(state), keep(feature))

    def take(self, streams: list[str]) -> tuple[WamPrior, list[int]]:
        """The held priors of `streams` as one batch and their ages (decisions since computed); each then ages by
        one decision."""
        held = [self._held[str(s)] for s in streams]
        ages = [h.age for h in held]
        for h in held:
            h.age += 1
        return _with_ages([h.prior for h in held], ages), ages


class AsyncPriors:
    """The WAM beside the policy, on one background thread: each decision of a stream takes the freshest prior that
    has finished for it and, unless the WAM is already busy with that stream, starts it on the current observation.
    A stream's first decision waits for its prior. A prior's age counts the stream's decisions since the observation
    it was computed from. Latency per decision is then the VLA's alone once a stream has started; the price is a
    prior one or more decisions old, and results that depend on timing (not for reproducible evaluation).

    `compute(obs, seeds)` -> the batched prior of `obs` (the WAM's observation) with per-sample noise seeds.
    """

    def __init__(self, compute):
        import threading
        from concurrent.futures import ThreadPoolExecutor

        self.compute = compute
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="worldpilot-wam")
        self._lock = threading.RLock()  # a job that is already done runs its callback in the submitting thread
        self._held: dict[str, tuple[WamPrior, int]] = {}  # stream -> (prior, decision of its observation)
        self._busy: dict[str, object] = {}  # stream -> the Future computing its next prior
        self._count: dict[str, int] = {}  # stream -> decisions so far
        self._epoch = 0  # bumped by reset(): results of jobs started before it are dropped

    def reset(self, stream: str | None = None) -> None:
        with self._lock:
            if stream is None:
                self._held.clear()
                self._count.clear()
                self._epoch += 1
            else:
                self._held.pop(str(stream), None)
                self._count.pop(str(stream), None)

    def _finish(self, stream: str, epoch: int, decision: int, future) -> None:
        with self._lock:
            self._busy.pop(stream, None)
            if epoch == self._epoch and stream in self._count and future.exception() is None:
                self._held[stream] = (future.result(), decision)

    def prior(self, streams: list[str], obs: Observation, seeds: list[int]) -> tuple[WamPrior, list[bool], list[int]]:
        """The batch's priors, which samples waited for the WAM, and each prior's age in decisions."""
        streams = [str(s) for s in streams]
        _check_streams(streams)
        with self._lock:
            now = {s: self._count.get(s, 0) for s in streams}
            first = [i for i, s in enumerate(streams) if s not in self._held]
        if first:  # nothing to reuse yet: wait for these, as one batch
            fresh = self.compute(select_observation(obs, first), [seeds[i] for i in first])
            with self._lock:
                for j, i in enumerate(first):
                    self._held[streams[i]] = (select_prior(fresh, [j]), now[streams[i]])
                    self._count.setdefault(streams[i], 0)
        with self._lock:
            held = [self._held[s] for s in streams]
            for i, s in enumerate(streams):
                self._count[s] = now[s] + 1
                if i not in first and s not in self._busy:
                    fut = self._pool.submit(self.compute, select_observation(obs, [i]), [seeds[i]])
                    self._busy[s] = fut
                    fut.add_done_callback(lambda f, s=s, e=self._epoch, d=now[s]: self._finish(s, e, d, f))
        ages = [now[s] - d for s, (_, d) in zip(streams, held, strict=True)]
        return _with_ages([p for p, _ in held], ages), [i in first for i in range(len(streams))], ages

    def wait(self) -> None:
        """Until the WAM has finished every prior it is computing (tests, shutdown)."""
        import concurrent.futures

        with self._lock:
            running = list(self._busy.values())
        concurrent.futures.wait(running)

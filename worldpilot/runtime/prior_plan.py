"""How an online policy gets its WAM priors, as settings: `PriorPlan`, its command-line flags and their checks.

Torch-free, so the command-line parsers of `eval` and `serve` can take the flags without importing torch (each
nests a `PriorPlan` in its settings: `EvalRun`, `ServeRun`; worldpilot/settings.py derives the flags); the
machinery that acts on a plan is `worldpilot.runtime.prior_reuse` (reuse, triggers, async) and `worldpilot.runtime.policy`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from worldpilot.settings import setting

DROPPABLE = ("latent", "trajectory")  # what `--drop-prior` can remove from the WAM's prior at test time


def _names(text: str) -> tuple[str, ...]:
    """`--drop-prior latent,trajectory` -> ("latent", "trajectory")."""
    return tuple(d for d in text.split(",") if d)


def check_reuse(every, trigger, feature_trigger) -> None:
    """A ValueError naming the flag when a reuse setting is out of range."""
    if not isinstance(every, int) or every < 1:
        raise ValueError(f"prior_every: expected an integer >= 1 (1 = a fresh WAM prior at every decision), "
                         f"found {every!r}")
    if trigger is not None and not trigger > 0:
        raise ValueError(f"prior_trigger: expected a state change > 0 (normalized units) or None, found {trigger!r}")
    if feature_trigger is not None and not feature_trigger > 0:
        raise ValueError(f"prior_feature_trigger: expected a relative change of the VLA's features > 0 (e.g. "
                         f"0.1) or None, found {feature_trigger!r}")


@dataclass(frozen=True)
class PriorPlan:
    """How an online policy gets its WAM priors (docs/adaptive_priors.md). The default is the paper's: the WAM's
    whole denoising schedule at every decision.

    every            reuse a stream's prior for up to this many decisions (1: a fresh prior at every decision)
    trigger          ... and re-query when the normalized robot state moved more than this (L2)
    feature_trigger  ... and re-query when the VLA's pooled features moved more than this fraction of their norm
    stop_step        run only the WAM's first k denoising steps; latent and trajectory are its clean predictions
                     after step k (the latent after min(k, the checkpoint's latent step)); None: all of them
    asynchronous     the WAM on a background thread, each decision taking the freshest finished prior (`serve`)
    overlap          the WAM on a second thread while the policy's own encoder reads the same frames; the decision
                     waits for both (fresh priors, the same values as in turn; meant for models whose ops are long)
    """

    every: int | None = setting(None, "reuse each episode's (eval) or connection's (serve) WAM prior for up to N "
                                      "decisions (1: a fresh prior at every decision, as the paper; default: the "
                                      "checkpoint's, which `train --stale-prior M` records as M, else 1; "
                                      "docs/adaptive_priors.md)", kind=int, flag="--prior-every", metavar="N")
    trigger: float | None = setting(None, "with reuse: also re-query the WAM when the robot state moved more than "
                                          "this (L2 in normalized units) since the held prior", kind=float,
                                    flag="--prior-trigger", metavar="DIST")
    feature_trigger: float | None = setting(None, "with reuse: also re-query the WAM when the VLA's own (mean-pooled) "
                                                  "features moved more than this fraction of their norm since the "
                                                  "held prior (e.g. 0.1)", kind=float, flag="--prior-feature-trigger",
                                            metavar="FRAC")
    stop_step: int | None = setting(None, "run only the WAM's first k denoising steps: the prior is its clean "
                                          "prediction after step k (cheaper; docs/adaptive_priors.md). Default: the "
                                          "whole schedule", kind=int, flag="--wam-stop-step", metavar="K")
    asynchronous: bool = False  # serve's own --prior-async sets it (serve/server.py's `ServeRun`)
    overlap: bool = setting(False, "run the WAM on a second thread while the policy's own encoder reads the same "
                                   "frames, then the head on both: the same actions, a fresh prior at every decision. "
                                   "Meant for models whose ops are long (a transformers VLM, a GPU); on the embedded "
                                   "tiny model it gave no reliable gain (docs/adaptive_priors.md)", flag="--wam-overlap")
    # priors removed at test time ("latent", "trajectory"): the learned null takes their place
    drop: tuple[str, ...] = setting((), "remove these priors (comma-separated) at test time: the policy's learned "
                                        "null takes their place, as for a dropped condition in training; shows what "
                                        "a steered policy uses (docs/wam.md)", kind=_names,
                                    flag="--drop-prior", metavar="latent|trajectory")
    # Ã is the scripted expert's own next actions (observation key "oracle_trajectory")
    oracle: bool = setting(False, "the trajectory prior is the scripted expert's own next actions, run forward on a "
                                  "copy of the simulator's state (the full@oracle-prior ceiling; tabletop; the WAM "
                                  "still gives Z)", flag="--oracle-prior")

    def resolved(self, run_with: dict) -> PriorPlan:
        """This plan with `every` filled in where no flag set it: the checkpoint's recorded `prior_every`
        (`worldpilot.model.checkpoint.run_with`), else 1; an asynchronous plan reuses nothing."""
        if self.every is not None:
            return self
        every = 1 if self.asynchronous else int(run_with.get("prior_every", 1))
        return dataclasses.replace(self, every=every)

    def __post_init__(self):
        object.__setattr__(self, "drop", tuple(self.drop or ()))
        bad = [d for d in self.drop if d not in DROPPABLE]
        if bad:
            raise ValueError(f"drop_prior: expected names from {list(DROPPABLE)}, found {bad}")
        check_reuse(1 if self.every is None else self.every, self.trigger, self.feature_trigger)
        if self.stop_step is not None and (not isinstance(self.stop_step, int) or self.stop_step < 1):
            raise ValueError(f"wam_stop_step: expected an integer >= 1 (the WAM's last denoising step) or None, "
                             f"found {self.stop_step!r}")
        if self.overlap and self.asynchronous:
            raise ValueError("wam_overlap: the WAM already runs beside the policy with prior_async; give one of them")
        if self.asynchronous and self.reuses:
            raise ValueError("prior_async: the WAM beside the policy takes no prior_every / prior_trigger / "
                             "prior_feature_trigger (it refreshes each stream's prior as fast as it can)")

    @property
    def reuses(self) -> bool:
        return (self.every or 1) > 1 or self.trigger is not None or self.feature_trigger is not None

    @property
    def record(self) -> dict | None:
        """What an evaluation's eval_config.json records (None: the paper's setting)."""
        if not (self.reuses or self.stop_step is not None or self.asynchronous or self.drop or self.oracle):
            return None
        rec = {"every": self.every or 1, "trigger": self.trigger}  # the two keys records before the others had
        rec.update({k: v for k, v in (("feature_trigger", self.feature_trigger), ("stop_step", self.stop_step),
                                      ("asynchronous", self.asynchronous or None),
                                      ("drop", list(self.drop) or None), ("oracle", self.oracle or None))
                    if v is not None})
        return rec

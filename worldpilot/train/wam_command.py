"""`worldpilot train-wam`: train the embedded world-action model, the feature WAM (default) or the VAE WAM.

`--kind feature` (train/feature_wam.py) post-trains a feature-space WAM on a frozen pretrained encoder: an action
model trained with the policy's own recipe and a world predictor of the encoder's tokens ahead. `--kind vae`
(train/vae_wam.py) trains the conv VAE + latent DiT on a randomized corpus and the demonstrations. docs/wam.md.

The command's settings are `WamRun` (the data, the shared options, the VAE's phases) nesting `FeatureOptions`
(what only `--kind feature` reads); its flags are derived from them (worldpilot/settings.py).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace

from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.errors import UserError
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.train.vae_wam import TrainOptions
from worldpilot.wam.config import WAM_SIZES

_V = TrainOptions()  # the VAE WAM's defaults
# what --batch-size, --lr and --traj-len default to per kind (the feature WAM's action model is a policy: its K)
KIND_DEFAULTS = {"vae": {"batch_size": _V.batch, "lr": _V.lr, "traj_len": _V.traj_len},
                 "feature": {"batch_size": 64, "lr": 5e-4, "traj_len": 10}}


@dataclass(frozen=True)
class FeatureOptions:
    """`--kind feature` only: the frozen encoder, the action model's recipe and the world predictor's."""

    encoder: str | None = setting(None, "the frozen pretrained encoder (default: the shipped WAM encoder, "
                                        "worldpilot/pretrained/tabletop_wam_encoder)", kind=str)
    trajectory: str = setting("policy", "where the trajectory comes from. inverse: the world model itself, inverse "
                                        "dynamics on its own predicted future (the world predictor trained on --data, "
                                        "--extra-data and the action-free --pretrain-data, then the inverse dynamics "
                                        "on its predictions for the frames with actions: a world-action model, "
                                        "docs/wam.md v4); policy: a separate action model, a `baseline` policy "
                                        "trained on --data + --extra-data (v3)",
                              choices=("policy", "inverse"))
    action_steps: int = setting(3500, "training steps of the action model (trajectory policy)")
    extra_data: tuple[str, ...] = setting(
        (), "another demonstration dataset the action model also trains on (repeat for more; e.g. demonstrations "
            "collected with `collect --randomize visual`, the shipped WAM's broad data, docs/wam.md); the world "
            "predictor and the mean chunk use --data only", repeat=True, metavar="DATA")
    lead_weight: float = setting(8.0, "the action model's weight on its executed actions")
    lead_steps: int = setting(2, "... its first this many actions (eval's --replan-every)")
    world_steps: int = setting(1500, "training steps of the world predictor")
    world_lr: float = setting(1e-3)
    world_batch: int = setting(128, "(with --pretrain-data, half of it from the action-free corpus)")
    inverse_steps: int = setting(4000, "trajectory inverse: training steps of the inverse dynamics, on the world "
                                       "predictor's cached predictions")
    inverse_lr: float = setting(1e-3)
    inverse_noise: float = setting(0.3, "trajectory inverse: Gaussian noise of this std (standardized token units) on "
                                        "the inverse dynamics' inputs in training (0.3 chosen on the validation "
                                        "split, docs/wam.md; 0 fits its demonstrations tightest)")
    inverse_batch: int = setting(256)
    cross_fit: int = setting(0, "trajectory inverse: also train this many fold WAMs (2 or more), fold k's without "
                                "fold k's demonstration episodes, into OUT/cross_fit; `precompute` then gives each "
                                "demonstration the priors of the fold WAM that never saw it, so a policy trains on "
                                "out-of-sample priors, as it gets online (docs/wam.md, cross-fitting). With --resume "
                                "on a finished WAM, only the missing folds are trained")
    traj_sampling: str = setting("mean", "mean: the clean prediction at tau = 0 from zero noise (one call); euler: the "
                                         "whole flow from zero noise; both deterministic", choices=("mean", "euler"))
    eval_data: str | None = setting(None, "another dataset whose frames the WAM never saw: its trajectory error there "
                                          "is the held-out figure of report.json", kind=str)
    store_dtype: str = setting("float32", "weights on disk (float16 for a shipped WAM)", choices=("float32", "float16"))


@dataclass(frozen=True)
class WamRun:
    """One `worldpilot train-wam` run. From Python: `run_job(WamRun(data=..., out=..., kind="vae", steps=60))`."""

    kind: str = setting("feature", "feature (default): predicts in a frozen pretrained encoder's feature space, its "
                                   "trajectory from an action model trained with the policy's recipe (docs/wam.md); "
                                   "vae: the conv VAE + latent DiT (needed by the decoded-image preset)",
                        choices=("feature", "vae"))
    data: str = setting(None, "demonstrations (LeRobot dataset) for action post-training", kind=str, required=True)
    key_map: str | None = setting(None, KEY_MAP_HELP, kind=str)
    pretrain_data: str | None = setting(None, "visually randomized corpus for phase 1 (action-free); default: the "
                                              "demonstrations themselves (in-distribution control WAM)", kind=str)
    out: str = setting(None, "output WAM directory", kind=str, required=True)
    steps: int | None = setting(None, "total optimizer steps, split over vae/pretrain/posttrain like the defaults "
                                      f"({_V.vae_steps}/{_V.pretrain_steps}/{_V.posttrain_steps}); the per-phase "
                                      "flags win", kind=int)
    vae_steps: int | None = setting(None, f"steps of phase vae (unset: {_V.vae_steps}, or its share of --steps)",
                                    kind=int)
    pretrain_steps: int | None = setting(None, f"steps of phase pretrain (unset: {_V.pretrain_steps}, or its share "
                                               "of --steps)", kind=int)
    posttrain_steps: int | None = setting(None, f"steps of phase posttrain (unset: {_V.posttrain_steps}, or its "
                                                "share of --steps)", kind=int)
    action_free: bool = setting(False, "no trajectory: the Cosmos-Predict analogue")
    size: str = setting(_V.size, choices=tuple(sorted(WAM_SIZES)))
    batch_size: int | None = setting(None, f"(default: vae {_V.batch}, feature 64)", kind=int)
    lr: float | None = setting(None, f"(default: vae {_V.lr}, feature 5e-4)", kind=float)
    traj_len: int | None = setting(None, f"Tw, the trajectory horizon (default: vae {_V.traj_len}; feature 10, the "
                                         "policy's K)", kind=int)
    future_offset: int = setting(_V.future_offset, "frames ahead of the future latent")
    holdout: float = setting(_V.holdout, "fraction of demo episodes held out")
    max_frames: int = setting(_V.max_frames, "cap per dataset (whole episodes)")
    save_every: int = setting(_V.save_every)
    seed: int = setting(_V.seed)
    resume: bool = setting(False, "continue OUT/train_state")
    threads: int = setting(0, "torch threads (0: torch's default)")
    no_progress: bool = setting(False)
    feature: FeatureOptions = field(default_factory=FeatureOptions)

    def resolved(self) -> WamRun:
        """This run with --batch-size, --lr and --traj-len set to the kind's defaults where unset."""
        return replace(self, **{k: v for k, v in KIND_DEFAULTS[self.kind].items() if getattr(self, k) is None})


NESTED = {"feature": (FeatureOptions, "--kind feature")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_fields(parser, WamRun, NESTED)


def run_job(job: WamRun) -> int:
    job = job.resolved()
    if job.kind == "feature":
        from worldpilot.train.feature_wam import run_feature

        if job.action_free or (job.pretrain_data and job.feature.trajectory != "inverse"):
            raise UserError("train-wam --kind feature: --pretrain-data (an action-free corpus for the world "
                             "predictor) needs --trajectory inverse, and --action-free is for --kind vae; found "
                             f"--pretrain-data {job.pretrain_data!r}, --action-free {job.action_free}, "
                             f"--trajectory {job.feature.trajectory}")
        if job.feature.cross_fit and (job.feature.cross_fit < 2 or job.feature.trajectory != "inverse"):
            raise UserError(f"train-wam --cross-fit: expected 0, or 2 or more folds with --trajectory inverse; found "
                             f"--cross-fit {job.feature.cross_fit} with --trajectory {job.feature.trajectory}")
        return run_feature(job)
    from worldpilot.train.vae_wam import run_vae

    return run_vae(job)


def run(args) -> int:
    return run_job(from_args(args, WamRun, NESTED))

"""What one `worldpilot train` run is, written once: `TrainRun` (the data, the strategy, the run's own switches),
nesting `ModelOptions` (the policy's model and loss options, mapped onto `ModelConfig` in one place,
`ModelOptions.overrides`) and `TrainConfig` (the optimization).

Every field carries its default, its help and, where it is not the field's name, its flag (`setting(...)`, from
worldpilot/settings.py); the command line is derived from the three dataclasses (`add_arguments`, `run_from_args`),
so a setting is one field: its flag, default and help come with it, and the trainer reads it as
`job.model.lead_weight`.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field

from worldpilot.config import PRESETS, SIZES, VARIANTS, FlowConfig, SteeringConfig
from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.errors import UserError
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.train.schedule import warmup_cosine_lr
from worldpilot.wam.common import WAM_HELP, wam_ref


@dataclass(frozen=True)
class TrainConfig:
    steps: int = setting(2000)
    batch_size: int = setting(32, "per rank, per micro-step")
    grad_accum: int = setting(1, "micro-batches per optimizer step (their union is the step's batch)")
    lr: float = setting(3e-4)
    backbone_lr: float | None = setting(None, "peak learning rate of the VLM backbone's parameters, the rest taking "
                                              "--lr on the same schedule (default: --lr for every parameter; the "
                                              "authors' release: 3e-5 beside --lr 1e-4)", kind=float)
    beta2: float = setting(0.999, "AdamW's beta2 (the authors' release: 0.95)")
    weight_decay: float = setting(0.01)
    warmup: int = setting(100)
    min_lr_ratio: float = setting(0.1)
    clip: float = setting(1.0, "gradient-norm clip (w(tau) reaches 400 near tau = 1: clipping keeps AdamW stable)")
    ema_decay: float = setting(0.995)
    save_every: int = setting(500)
    log_every: int = setting(20)
    seed: int = setting(0)
    snapshot_every: int = setting(0, "also keep the EMA policy every N steps in RUN/snapshots/step_N (with its "
                                     "training seconds, for a learning curve: `worldpilot eval --checkpoint "
                                     "RUN/snapshots/step_N`); 0 = off")

    def __post_init__(self):
        for name in ("steps", "batch_size", "grad_accum", "save_every", "log_every", "snapshot_every"):
            if getattr(self, name) < (0 if name in ("steps", "snapshot_every") else 1):
                raise ValueError(f"--{name.replace('_', '-')}: expected a positive integer, found {getattr(self, name)}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"--ema-decay: expected in [0, 1), found {self.ema_decay}")
        if not 0 < self.beta2 < 1:
            raise ValueError(f"--beta2: expected in (0, 1), found {self.beta2}")
        if self.backbone_lr is not None and not self.backbone_lr > 0:
            raise ValueError(f"--backbone-lr: expected a positive learning rate, found {self.backbone_lr}")

    def record(self) -> dict:
        """What a run records of its optimization (and a --resume must match); the options added since runs were
        first recorded appear only when set, so that those runs resume as they were."""
        rec = asdict(self)
        for name in ("backbone_lr", "beta2"):
            if rec[name] == getattr(TrainConfig, name):
                del rec[name]
        return rec

    def lr_at(self, step: int) -> float:
        return warmup_cosine_lr(step, self.steps, self.lr, self.warmup, self.min_lr_ratio)


def _given(**options) -> dict:
    """The options a flag set (not None): the rest keep the preset's own defaults (worldpilot/config.py)."""
    return {k: v for k, v in options.items() if v is not None}


@dataclass(frozen=True)
class ModelOptions:
    """The policy's model and loss options a run sets; `overrides` maps them onto the ModelConfig sub-configs."""

    backbone: str = setting("tiny", choices=("tiny", "hf"))
    hf_path: str | None = setting(None, "local transformers VLM directory for --backbone hf (Qwen3-VL)", kind=str)
    freeze_backbone: bool = setting(False)
    patch: int = setting(8, "tiny backbone: image downsampling (64 px / 8 = 8x8 tokens)")
    encoder: str | None = setting(None, "tiny backbone: start from this pretrained grounded encoder (`worldpilot "
                                        "pretrain-encoder`); it stays frozen and its outputs are cached once, unless "
                                        "--tune-encoder", kind=str)
    tune_encoder: bool = setting(False, "train the --encoder with the policy (no feature cache)")
    state_dropout: float = setting(0.0, "probability of replacing the state token by a learned null per training "
                                        "sample")
    lead_weight: float = setting(1.0, "weight of the chunk's first --lead-steps actions in the loss against the "
                                      "others (those executed before the next replan; 1 = the paper's uniform loss; "
                                      "the demo uses 8)")
    lead_steps: int = setting(2, "how many leading actions --lead-weight covers; also the replan interval the "
                                 "checkpoint records, which eval and serve take unless given --replan-every")
    uncertainty_gate: bool = setting(False, "learn a gate that scales the steering down when the WAM is unsure (its "
                                            "spread over noise draws, from a cache made with `precompute "
                                            "--uncertainty-draws N`; docs/adaptive_priors.md)")
    stale_prior: int = setting(0, "train the policy to read reused priors: each sample's prior comes from k "
                                  "decisions earlier in its episode (k uniform in 0..M-1), its age k given to the "
                                  "model; the checkpoint records M as eval's and serve's default --prior-every (0 = "
                                  "off, the paper)", metavar="M")
    min_one_minus_tau: float = setting(0.05, "clamp of (1 - tau) in w(tau) = 1/(1 - tau)^2 (larger: less weight on "
                                             "nearly clean samples)")
    euler_steps: int | None = setting(None, "the policy's Euler integration steps from noise to the clean chunk at "
                                            "inference, recorded in the checkpoint, so eval and serve run it so "
                                            f"(default: the preset's, {FlowConfig.num_steps})", kind=int)
    dropout: float | None = setting(None, f"condition dropout per sample (default: the preset's, "
                                          f"{SteeringConfig.dropout}; full@release 0.2)", kind=float)
    dropout_mode: str | None = setting(None, "independent: each prior dropped on its own draw (both present in "
                                             "49 %% of samples at 0.3); joint: one draw drops both (both present in "
                                             "70 %%, as at test time); per-batch: one draw for the whole (global) "
                                             "batch drops both, removing their tokens (the authors' release); "
                                             f"docs/design.md (default: the preset's, {SteeringConfig.dropout_mode}; "
                                             "full@release per-batch)",
                                       kind=str, choices=("independent", "joint", "per-batch"))
    action_horizon: int = setting(10, "K")

    def overrides(self, num_views: int, image_size: int, hand: dict, prior_info: dict) -> dict:
        """make_config's keyword overrides: these options, the dataset's views and image size, the encoder's hand
        state width (`hand`) and the priors' latent width and trajectory rate (`prior_info`)."""
        enc = dict(encoder_path=str(self.encoder), freeze_encoder=not self.tune_encoder) if self.encoder else {}
        return dict(action_horizon=self.action_horizon,
                    backbone=dict(kind=self.backbone, hf_path=self.hf_path, freeze=self.freeze_backbone,
                                  patch=self.patch, num_views=num_views, image_size=image_size, **hand, **enc),
                    head=dict(state_dropout=self.state_dropout, lead_weight=self.lead_weight,
                              lead_steps=self.lead_steps),
                    flow=dict(min_one_minus_tau=self.min_one_minus_tau, **_given(num_steps=self.euler_steps)),
                    steering=dict(latent_dim=int(prior_info.get("latent_dim", 16)),
                                  trajectory_rate=prior_info.get("trajectory_rate"), max_prior_age=self.stale_prior,
                                  uncertainty_gate=self.uncertainty_gate,
                                  **_given(dropout=self.dropout, dropout_mode=self.dropout_mode)))


@dataclass(frozen=True)
class TrainRun:
    """One `worldpilot train` run: what to train on, the model's options (`model`), the optimization (`optim`).

    Built from the command line by `run_from_args`; from Python, `train(TrainRun(data=..., out=..., preset=...,
    model=ModelOptions(lead_weight=8)))`.
    """

    data: str = setting(None, "LeRobot v3 dataset directory (from `worldpilot collect`)", kind=str, required=True)
    out: str = setting(None, "run directory", kind=str, required=True)
    extra_data: tuple[str, ...] = setting(
        (), "another dataset whose frames are added to --data's (repeat for more): batches are drawn from the union, "
            "normalized with the frame-weighted merge of their statistics; the datasets must agree on cameras, image "
            "shape, state and action widths and fps. A preset with a WAM takes each one's own prior cache "
            "(--extra-priors, in the same order); --online-wam is refused", repeat=True, metavar="DATA")
    extra_priors: tuple[str, ...] = setting(
        (), "the prior cache of each --extra-data dataset, in the same order (from `worldpilot precompute` on that "
            "dataset, by the same WAM as --priors): a sample's prior comes from its own dataset's cache",
        repeat=True, metavar="DIR")
    key_map: str | None = setting(None, KEY_MAP_HELP, kind=str)
    preset: str = setting("full", "ablation preset (docs/design.md §3), or a variant of one (full@release: the "
                                  "authors' release, docs/libero.md)", choices=tuple(sorted(PRESETS) + sorted(VARIANTS)))
    priors: str | None = setting(None, "prior cache directory (from `worldpilot precompute`); not needed by baseline",
                                 kind=str)
    size: str = setting("tiny", "model size", choices=tuple(sorted(SIZES)))
    wam: str | None = setting(None, f"the WAM for --online-wam and for evaluation: {WAM_HELP} (default: the "
                                    "cache's)", kind=wam_ref)
    online_wam: bool = setting(False, "run the WAM in the loop instead of the cache")
    feature_cache: str | None = setting(None, "keep the frozen encoder's feature cache in DIR (keyed by encoder "
                                              "weights and dataset) and reuse it in later runs on the same encoder "
                                              "and data (`worldpilot study` shares one)", kind=str, metavar="DIR")
    stale_stride: int = setting(0, "frames per decision for --stale-prior (0: --lead-steps, set to eval's "
                                   "--replan-every)")
    shift_aug: int = setting(0, "random-shift image augmentation, pixels (0 = off)")
    view_swap: float = setting(0.0, "share of training samples whose images (their encoding) are another sample's, "
                                    "the instruction, state, actions and WAM priors kept: teaches a steered policy to "
                                    "fall back on the priors when its own view disagrees with them (0 = off; "
                                    "docs/design.md)", metavar="P")
    view_swap_views: str = setting("all", "which views --view-swap swaps: all, or the agentview only (what a moved "
                                          "camera changes; the wrist camera rides on the arm)",
                                   choices=("all", "agentview"))
    model: ModelOptions = field(default_factory=ModelOptions)
    optim: TrainConfig = field(default_factory=TrainConfig)
    streaming: bool = setting(False, "read camera frames on demand through a small cache instead of decoding every "
                                     "frame into RAM at open (memory stays flat with the dataset's size; "
                                     "docs/data.md)")
    loader_workers: int = setting(0, "DataLoader processes that make the batches ahead of the step (0: in this "
                                     "process); the batches are the same for any N", metavar="N")
    resume: bool = setting(False, "continue a killed or finished-early run in --out")
    device: str = setting("auto", "auto | cpu | cuda")
    threads: int = setting(0, "torch CPU threads (0: torch's default)")
    no_progress: bool = setting(False, "no progress bar")
    verify_sync: bool = setting(False, "DDP: at the end, check that every rank holds identical weights (writes "
                                       "RUN/sync.json)")
    strategy: str = setting("ddp", "ddp: every rank a full replica; fsdp: FSDP2, parameters, gradients and AdamW "
                                   "moments sharded across ranks (docs/scale.md)", choices=("ddp", "fsdp"))
    fsdp_param_dtype: str = setting("float32", "fsdp: dtype of the gathered parameters for compute (master weights "
                                               "and gradient reduction stay float32)", choices=("float32", "bfloat16"))
    activation_checkpointing: bool = setting(False, "fsdp: recompute each VLM decoder layer / vision block and head "
                                                    "block in backward")

    def __post_init__(self):
        object.__setattr__(self, "extra_data", tuple(str(d) for d in self.extra_data or ()))
        object.__setattr__(self, "extra_priors", tuple(str(d) for d in self.extra_priors or ()))
        if self.data is None or self.out is None:
            raise UserError("TrainRun: data and out are required (--data DIR --out DIR)")
        if self.loader_workers < 0:
            raise UserError(f"--loader-workers: expected >= 0, found {self.loader_workers}")
        if not 0.0 <= self.view_swap < 1.0:
            raise UserError(f"--view-swap: expected a share in [0, 1), found {self.view_swap}")

    @property
    def stale(self) -> tuple[int, int] | None:
        """(max age, frames per decision) of --stale-prior, or None when it is off."""
        m = self.model
        return (m.stale_prior, self.stale_stride or m.lead_steps) if m.stale_prior else None


NESTED = {"model": ModelOptions, "optim": TrainConfig}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Every field of TrainRun and of the dataclasses it nests, as a flag (`setting`'s metadata)."""
    add_fields(p, TrainRun, NESTED)


def run_from_args(args: argparse.Namespace) -> TrainRun:
    """The parsed command line (`add_arguments`) as a TrainRun."""
    return from_args(args, TrainRun, NESTED)

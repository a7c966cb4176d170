"""What one `worldpilot train` run is: `TrainRun` (the data, the model's options, the strategy) with its
optimization `TrainConfig`, and the command line that builds one (`add_arguments`, `run_from_args`).

The flags default to the dataclasses' fields, so a default is written once (here); the trainer (trainer.py) only
reads a `TrainRun`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from worldpilot.config import PRESETS, SIZES
from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.errors import UserError
from worldpilot.schedule import warmup_cosine_lr


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 32  # per rank, per micro-step
    grad_accum: int = 1
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 100
    min_lr_ratio: float = 0.1
    clip: float = 1.0  # w(tau) reaches 400 near tau = 1: clipping keeps AdamW stable
    ema_decay: float = 0.995
    save_every: int = 500
    log_every: int = 20
    seed: int = 0
    snapshot_every: int = 0  # keep RUN/snapshots/step_N (the EMA policy, training seconds) every N steps; 0 = off

    def __post_init__(self):
        for name in ("steps", "batch_size", "grad_accum", "save_every", "log_every", "snapshot_every"):
            if getattr(self, name) < (0 if name in ("steps", "snapshot_every") else 1):
                raise ValueError(f"--{name.replace('_', '-')}: expected a positive integer, found {getattr(self, name)}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"--ema-decay: expected in [0, 1), found {self.ema_decay}")

    def lr_at(self, step: int) -> float:
        return warmup_cosine_lr(step, self.steps, self.lr, self.warmup, self.min_lr_ratio)


@dataclass(frozen=True)
class TrainRun:
    """One `worldpilot train` run: what to train on, the model's options and the optimization (`optim`).

    Built from the command line by `run_from_args`; from Python, `train(TrainRun(data=..., out=..., preset=...))`.
    """

    data: str
    out: str
    extra_data: tuple[str, ...] = ()  # more datasets whose frames join --data's (a preset without a WAM only)
    key_map: str | None = None  # 'libero' or KEY=ROLE,...: a foreign dataset's cameras, state and action
    preset: str = "full"
    priors: str | None = None  # prior cache directory; not needed by presets without a WAM
    size: str = "tiny"
    wam: str | None = None  # WAM checkpoint for online_wam and for evaluation (default: the cache's)
    online_wam: bool = False
    backbone: str = "tiny"
    hf_path: str | None = None
    freeze_backbone: bool = False
    patch: int = 8
    encoder: str | None = None  # a pretrained grounded encoder for the tiny backbone
    tune_encoder: bool = False
    feature_cache: str | None = None  # directory keeping the frozen encoder's feature cache across runs
    state_dropout: float = 0.0
    lead_weight: float = 1.0  # HeadConfig.lead_weight: the chunk loss's weight on its first lead_steps actions
    lead_steps: int = 2
    uncertainty_gate: bool = False  # gate the steering by the WAM's uncertainty (SteeringConfig.uncertainty_gate)
    stale_prior: int = 0  # > 0: train on priors up to this many decisions old (for eval/serve --prior-every)
    stale_stride: int = 0  # frames per decision for --stale-prior (0: --lead-steps, i.e. eval's --replan-every)
    min_one_minus_tau: float = 0.05
    dropout: float = 0.3
    dropout_mode: str = "independent"  # SteeringConfig.dropout_mode: "joint" drops both priors with one draw
    shift_aug: int = 0
    view_swap: float = 0.0  # share of samples shown another sample's view (the priors kept): BatchLoader.view_swap
    view_swap_views: str = "all"  # which views --view-swap swaps: "all" or "agentview"
    action_horizon: int = 10
    optim: TrainConfig = TrainConfig()
    streaming: bool = False  # read camera frames on demand (data/frames.py) instead of decoding all at open
    loader_workers: int = 0  # DataLoader processes making batches ahead (0: in the training process)
    resume: bool = False
    device: str = "auto"
    threads: int = 0  # torch CPU threads (0: torch's default)
    quiet: bool = False
    verify_sync: bool = False
    strategy: str = "ddp"  # ddp | fsdp (worldpilot/train/fsdp.py)
    fsdp_param_dtype: str = "float32"  # fsdp: the dtype parameters are gathered in for compute
    activation_checkpointing: bool = False  # fsdp: recompute every sharded block in backward

    def __post_init__(self):
        object.__setattr__(self, "extra_data", tuple(str(d) for d in self.extra_data or ()))
        if self.loader_workers < 0:
            raise UserError(f"--loader-workers: expected >= 0, found {self.loader_workers}")
        if not 0.0 <= self.view_swap < 1.0:
            raise UserError(f"--view-swap: expected a share in [0, 1), found {self.view_swap}")

    @property
    def stale(self) -> tuple[int, int] | None:
        """(max age, frames per decision) of --stale-prior, or None when it is off."""
        return (self.stale_prior, self.stale_stride or self.lead_steps) if self.stale_prior else None


def run_from_args(args: argparse.Namespace) -> TrainRun:
    """The parsed command line (`add_arguments`) as a TrainRun."""
    optim = TrainConfig(**{f: getattr(args, f) for f in TrainConfig.__dataclass_fields__})
    return TrainRun(**{f: getattr(args, f) for f in TrainRun.__dataclass_fields__ if f != "optim"}, optim=optim)


def _add_model_arguments(p: argparse.ArgumentParser) -> None:
    """The model and loss options of `train`."""
    p.add_argument("--state-dropout", type=float, default=TrainRun.state_dropout,
                   help="probability of replacing the state token by a learned null per training sample")
    p.add_argument("--lead-weight", type=float, default=TrainRun.lead_weight,
                   help="weight of the chunk's first --lead-steps actions in the loss against the others (those "
                        "executed before the next replan; 1 = the paper's uniform loss; the demo uses 8)")
    p.add_argument("--lead-steps", type=int, default=TrainRun.lead_steps,
                   help="how many leading actions --lead-weight covers (set it to eval's --replan-every)")
    p.add_argument("--uncertainty-gate", action="store_true",
                   help="learn a gate that scales the steering down when the WAM is unsure (its spread over noise "
                        "draws, from a cache made with `precompute --uncertainty-draws N`; docs/adaptive_priors.md)")
    p.add_argument("--stale-prior", type=int, default=TrainRun.stale_prior, metavar="M",
                   help="train the policy to read reused priors: each sample's prior comes from k decisions earlier "
                        "in its episode (k uniform in 0..M-1), its age k given to the model; pair with eval/serve "
                        "--prior-every M (0 = off, the paper)")
    p.add_argument("--stale-stride", type=int, default=TrainRun.stale_stride,
                   help="frames per decision for --stale-prior (0: --lead-steps, set to eval's --replan-every)")
    p.add_argument("--min-one-minus-tau", type=float, default=TrainRun.min_one_minus_tau,
                   help="clamp of (1 - tau) in w(tau) = 1/(1 - tau)^2 (larger: less weight on nearly clean samples)")
    p.add_argument("--dropout", type=float, default=TrainRun.dropout, help="condition dropout per sample")
    p.add_argument("--dropout-mode", default=TrainRun.dropout_mode, choices=("independent", "joint"),
                   help="independent: each prior dropped on its own draw (both present in 49 %% of samples at 0.3); "
                        "joint: one draw drops both (both present in 70 %%, as at test time); docs/design.md")
    p.add_argument("--shift-aug", type=int, default=TrainRun.shift_aug,
                   help="random-shift image augmentation, pixels (0 = off)")
    p.add_argument("--view-swap", type=float, default=TrainRun.view_swap, metavar="P",
                   help="share of training samples whose images (their encoding) are another sample's, the "
                        "instruction, state, actions and WAM priors kept: teaches a steered policy to fall back "
                        "on the priors when its own view disagrees with them (0 = off; docs/design.md)")
    p.add_argument("--view-swap-views", default=TrainRun.view_swap_views, choices=("all", "agentview"),
                   help="which views --view-swap swaps: all, or the agentview only (what a moved camera changes; "
                        "the wrist camera rides on the arm)")
    p.add_argument("--action-horizon", type=int, default=TrainRun.action_horizon, help="K")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="LeRobot v3 dataset directory (from `worldpilot collect`)")
    p.add_argument("--extra-data", action="append", default=None, metavar="DATA",
                   help="another dataset whose frames are added to --data's (repeat for more): batches are drawn "
                        "from the union, normalized with the frame-weighted merge of their statistics; the datasets "
                        "must agree on cameras, image shape, state and action widths and fps. Only for presets "
                        "without a WAM (baseline): prior caches are per dataset, so --priors and --online-wam are refused")
    p.add_argument("--key-map", default=None, help=KEY_MAP_HELP)
    p.add_argument("--priors", help="prior cache directory (from `worldpilot precompute`); not needed by baseline")
    p.add_argument("--preset", default=TrainRun.preset, choices=sorted(PRESETS),
                   help="ablation preset (docs/design.md §3)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--size", default=TrainRun.size, choices=sorted(SIZES), help="model size")
    p.add_argument("--wam", help="WAM directory (or ws://HOST:PORT of `worldpilot serve-wam`) for --online-wam and "
                   "for evaluation (default: the cache's)")
    p.add_argument("--online-wam", action="store_true", help="run the WAM in the loop instead of the cache")
    p.add_argument("--backbone", default=TrainRun.backbone, choices=["tiny", "hf"])
    p.add_argument("--hf-path", help="local transformers VLM directory for --backbone hf (Qwen3-VL)")
    p.add_argument("--freeze-backbone", action="store_true")
    p.add_argument("--patch", type=int, default=TrainRun.patch,
                   help="tiny backbone: image downsampling (64 px / 8 = 8x8 tokens)")
    p.add_argument("--encoder", default=None,
                   help="tiny backbone: start from this pretrained grounded encoder (`worldpilot pretrain-encoder`); "
                        "it stays frozen and its outputs are cached once, unless --tune-encoder")
    p.add_argument("--tune-encoder", action="store_true", help="train the --encoder with the policy (no feature cache)")
    p.add_argument("--feature-cache", default=None, metavar="DIR",
                   help="keep the frozen encoder's feature cache in DIR (keyed by encoder weights and dataset) and "
                        "reuse it in later runs on the same encoder and data (`worldpilot study` shares one)")
    _add_model_arguments(p)
    for f in ("steps", "batch_size", "grad_accum", "warmup", "save_every", "log_every", "seed"):
        p.add_argument(f"--{f.replace('_', '-')}", type=int, default=getattr(TrainConfig, f))
    p.add_argument("--snapshot-every", type=int, default=TrainConfig.snapshot_every,
                   help="also keep the EMA policy every N steps in RUN/snapshots/step_N (with its training seconds, "
                        "for a learning curve: `worldpilot eval --checkpoint RUN/snapshots/step_N`); 0 = off")
    for f in ("lr", "weight_decay", "min_lr_ratio", "clip", "ema_decay"):
        p.add_argument(f"--{f.replace('_', '-')}", type=float, default=getattr(TrainConfig, f))
    p.add_argument("--streaming", action="store_true",
                   help="read camera frames on demand through a small cache instead of decoding every frame into RAM "
                        "at open (memory stays flat with the dataset's size; docs/data.md)")
    p.add_argument("--loader-workers", type=int, default=TrainRun.loader_workers, metavar="N",
                   help="DataLoader processes that make the batches ahead of the step (0: in this process); the "
                        "batches are the same for any N")
    p.add_argument("--resume", action="store_true", help="continue a killed or finished-early run in --out")
    p.add_argument("--device", default=TrainRun.device, help="auto | cpu | cuda")
    p.add_argument("--threads", type=int, default=TrainRun.threads, help="torch CPU threads (0: torch's default)")
    p.add_argument("--no-progress", dest="quiet", action="store_true", help="no progress bar")
    p.add_argument("--verify-sync", action="store_true",
                   help="DDP: at the end, check that every rank holds identical weights (writes RUN/sync.json)")
    p.add_argument("--strategy", default=TrainRun.strategy, choices=["ddp", "fsdp"],
                   help="ddp: every rank a full replica; fsdp: FSDP2, parameters, gradients and AdamW moments "
                        "sharded across ranks (docs/scale.md)")
    p.add_argument("--fsdp-param-dtype", default=TrainRun.fsdp_param_dtype, choices=["float32", "bfloat16"],
                   help="fsdp: dtype of the gathered parameters for compute (master weights and gradient "
                        "reduction stay float32)")
    p.add_argument("--activation-checkpointing", action="store_true",
                   help="fsdp: recompute each VLM decoder layer / vision block and head block in backward")

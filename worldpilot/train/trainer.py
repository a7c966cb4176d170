"""Train a World Pilot policy (any preset) on a LeRobot dataset joined with its WAM prior cache.

AdamW with linear warmup and cosine decay, gradient clipping, EMA, gradient accumulation; periodic
checkpoints and an exact `--resume` (same step, optimizer, EMA and RNG state). Launch on several
devices with `torchrun --nproc_per_node=N -m worldpilot.cli train ...` (DDP; gloo on CPU, nccl on CUDA).

    RUN/checkpoint/   the policy to evaluate or serve (EMA weights, normalization, config)
    RUN/state/        what --resume needs: raw weights, EMA, optimizer moments, RNG, step
    RUN/log.jsonl     one JSON line per logged step;  RUN/tb/  TensorBoard event files
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
from tqdm import tqdm

from worldpilot.checkpoint import save_policy
from worldpilot.config import ACTION_FREE_PRESETS, PRESETS, SIZES, make_config
from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.data.normalize import ACTION_KEY, STATE_KEY, Normalizer
from worldpilot.errors import UserError
from worldpilot.fileio import atomic_dir, write_json
from worldpilot.schedule import warmup_cosine_lr
from worldpilot.train import distributed as D
from worldpilot.train.loader import BatchLoader
from worldpilot.train.state import TrainState, load_train_state, save_rng, save_train_state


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


class _Loss(nn.Module):
    """DDP wraps a module's forward; the policy's interface is compute_loss."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return self.model.compute_loss(batch)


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
    p.add_argument("--wam", help="WAM checkpoint for --online-wam and for evaluation (default: the cache's)")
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


def build_priors(dataset, preset: str, priors: str | None = None, wam: str | None = None, online: bool = False,
                 uncertainty: bool = False):
    """The prior source for a preset: None (no WAM needed), the cache, or the WAM online (`uncertainty`: with the
    WAM's uncertainty, for an uncertainty-gated policy)."""
    cfg = make_config(preset)
    if not cfg.needs_prior:
        if uncertainty:
            raise UserError(f"--uncertainty-gate: preset {preset!r} reads no WAM prior, so there is nothing to gate")
        return None, {}
    from worldpilot.train.priors import open_prior_source

    source, info = open_prior_source(dataset, priors=priors, wam=wam, online=online, need_image=cfg.needs_image,
                                     need_uncertainty=uncertainty)
    if preset in ACTION_FREE_PRESETS and not info.get("action_free"):
        print(f"warning: preset {preset!r} stands for an action-free WAM, but the priors come from a WAM trained "
              "with actions (train one with `worldpilot train-wam --action-free`)")
    return source, info


def train(job: TrainRun) -> Path:
    """Train `job` into `job.out`; -> the run directory (RUN/checkpoint is the policy to evaluate or serve)."""
    from worldpilot.train import fsdp

    fsdp.check_strategy(job.strategy, job.fsdp_param_dtype, job.activation_checkpointing, job.verify_sync)
    info = D.init_distributed(job.device)
    if job.strategy == "ddp":
        return _train(job, info)
    own_group = fsdp.init_group(info)
    try:
        return _train(job, info)
    finally:
        if own_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _train(job: TrainRun, info) -> Path:
    if job.threads:
        torch.set_num_threads(job.threads)
    tc = job.optim
    out = Path(job.out)
    ds = training_dataset(job)
    priors, prior_info = build_priors(ds, job.preset, job.priors, job.wam, job.online_wam, job.uncertainty_gate)
    image_size = int(ds[0]["images"].shape[1])
    encoder = _pretrained_encoder(job)
    cfg = _model_config(job, ds, prior_info, image_size, None if encoder is None else encoder[1])
    modes = {ACTION_KEY: "mean_std", **({STATE_KEY: "mean_std"} if ds.state_dim else {})}
    normalizer = Normalizer.from_dataset_stats(ds.stats, modes)
    extra, settings = _run_records(job, ds, cfg, prior_info, image_size, info.world_size)

    model = _build_model(job, cfg, tc.seed, encoder).to(info.device)
    if cfg.wam_only:  # nothing to train: the checkpoint carries the statistics and the WAM to execute
        if info.is_main:
            save_policy(out / "checkpoint", model, 0, normalizer, extra)
        D.cleanup(info)
        return out
    sharded = job.strategy == "fsdp"
    if sharded:  # the loader first: a frozen encoder's feature cache runs the encoder outside the root forward
        loader = _batch_loader(job, cfg, model, ds, normalizer, priors, info)
        step_fn = _shard(job, model, info)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    ema = {k: v.detach().clone().float() for k, v in model.state_dict().items()}
    torch.manual_seed(tc.seed + 1 + info.rank)  # flow noise, tau and dropout differ across ranks
    state = _start_or_resume(job, model, opt, ema, settings, info)
    if not sharded:
        step_fn = _step_module(model, info)
        loader = _batch_loader(job, cfg, model, ds, normalizer, priors, info)
    save = functools.partial(_save_sharded if sharded else _save, out, model, opt, ema, settings, normalizer,
                             extra, info)
    _fit(job, model, step_fn, loader, opt, params, ema, state, save, info)
    if job.verify_sync:
        _verify_sync(model, out, state.step, info)
    D.cleanup(info)
    return out


def training_dataset(job: TrainRun):
    """The frames to train on: the LeRobotDataset of --data, or with --extra-data the ConcatDataset of --data and
    every extra dataset (worldpilot/data/concat.py), after refusing what extra datasets cannot go with."""
    from worldpilot.data.reader import LeRobotDataset

    if job.extra_data:
        _check_extra_data(job)
    ds = LeRobotDataset(job.data, action_horizon=job.action_horizon, key_map=job.key_map)
    if not job.extra_data:
        return ds
    from worldpilot.data.concat import ConcatDataset

    extras = [LeRobotDataset(d, action_horizon=job.action_horizon, key_map=job.key_map) for d in job.extra_data]
    return ConcatDataset([ds, *extras], [str(job.data), *job.extra_data])


def _check_extra_data(job: TrainRun) -> None:
    """--extra-data: no WAM prior (its caches are per dataset) and no dataset twice."""
    wam = [f for f, on in (("--priors", job.priors), ("--online-wam", job.online_wam)) if on]
    if make_config(job.preset).needs_prior or wam:
        found = " ".join([f"--preset {job.preset}", *wam])
        raise UserError("train --extra-data: WAM priors are cached per dataset, so extra datasets need a preset "
                         f"without a WAM (e.g. --preset baseline) and no --priors or --online-wam; found {found}")
    seen = {Path(job.data).resolve(): "--data"}
    for d in job.extra_data:
        if Path(d).resolve() in seen:
            raise UserError(f"train --extra-data {d}: expected a dataset not given before, found the same "
                             f"directory as {seen[Path(d).resolve()]} (its frames would count twice)")
        seen[Path(d).resolve()] = f"--extra-data {d}"


def _pretrained_encoder(job: TrainRun) -> tuple[dict, dict] | None:
    """(weights, encoder.json) of `job.encoder`, read and hash-checked once; None without one."""
    if not job.encoder:
        return None
    from worldpilot.train.pretrain_encoder import load_encoder

    return load_encoder(job.encoder)


def _run_records(job: TrainRun, ds, cfg, prior_info: dict, image_size: int, world_size: int) -> tuple[dict, dict]:
    """(what the policy checkpoint records beside the weights, the settings a --resume must match; an fsdp run's
    also name the strategy and its options)."""
    tc = job.optim
    extra = {"camera_names": ds.camera_names, "image_size": image_size,
             "wam_dir": prior_info.get("wam_dir"), "wam_steps": prior_info.get("steps", 5),
             "latent_step": prior_info.get("latent_step", 5), "dataset": str(job.data),
             "uncertainty_draws": prior_info.get("uncertainty_draws", 0),
             "dataset_fingerprint": ds.fingerprint, "train": asdict(tc)}
    if job.extra_data:  # only then, so that a one-dataset run records and resumes as before
        extra["extra_datasets"] = list(job.extra_data)
    settings = {"preset": job.preset, "size": job.size, "data": str(job.data), "priors": job.priors,
                "shift_aug": job.shift_aug, "encoder": job.encoder,
                "model": cfg.to_dict(), "train": asdict(tc), "world_size": world_size}
    if job.key_map:
        settings["key_map"] = job.key_map
    if job.extra_data:
        settings["extra_data"] = list(job.extra_data)
    if job.stale_prior:  # only then, so that runs from before the option resume as they were
        settings["stale"] = list(job.stale)
    if job.view_swap:  # the same
        settings["view_swap"] = job.view_swap
        if job.view_swap_views != "all":
            settings["view_swap_views"] = job.view_swap_views
    if job.strategy != "ddp":
        settings["strategy"] = job.strategy
        settings["fsdp"] = {"param_dtype": job.fsdp_param_dtype,
                            "activation_checkpointing": job.activation_checkpointing}
    return extra, settings


def _start_or_resume(job: TrainRun, model, opt, ema: dict, settings: dict, info) -> TrainState:
    """The state to train from: RUN/state loaded into `model`, `opt` and `ema` with --resume, else step 0 (and
    RUN/train_config.json written)."""
    out = Path(job.out)
    if (out / "state" / "state.json").exists():
        if not job.resume:
            raise UserError(f"{out}: a run already exists here; pass --resume to continue it, or choose another --out")
        if job.strategy == "fsdp":
            return _load_sharded(out / "state", model, opt, ema, settings, info)
        return load_train_state(out / "state", model, opt, ema, settings, info)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "train_config.json", settings)
    return TrainState(step=0)


def _step_module(model, info) -> nn.Module:
    """The module whose forward is the loss: DDP-wrapped when distributed."""
    step_fn = _Loss(model)
    if info.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        step_fn = DDP(step_fn, find_unused_parameters=True)  # a dropped condition leaves some weights unused
    return step_fn


class _FsdpLoss(_Loss):
    """The FSDP root: `no_sync` as DDP's, for gradient accumulation."""

    def no_sync(self):
        from worldpilot.train.fsdp import no_sync

        return no_sync(self)


def _shard(job: TrainRun, model, info) -> nn.Module:
    from worldpilot.train.fsdp import FsdpOptions, shard

    return shard(_FsdpLoss(model), model, FsdpOptions(job.fsdp_param_dtype, job.activation_checkpointing), info)


def _load_sharded(directory: Path, model, opt, ema: dict, settings: dict, info) -> TrainState:
    from worldpilot.train.fsdp import load_sharded_state
    from worldpilot.train.state import check_resume, load_rng

    check_resume(directory, settings)
    step = load_sharded_state(directory, model, opt, ema, info)
    load_rng(directory, info)
    return TrainState(step=step)


def _batch_loader(job: TrainRun, cfg, model, ds, normalizer, priors, info) -> BatchLoader:
    """This rank's batches; a frozen tiny encoder's features are computed once here instead of every step."""
    features = None
    if cfg.backbone.kind == "tiny" and cfg.backbone.freeze_encoder:
        from worldpilot.train.loader import encode_frames, shared_encode_frames

        progress = info.is_main and not job.quiet
        features = (shared_encode_frames(model.backbone.encoder, ds, job.feature_cache, progress) if job.feature_cache
                    else encode_frames(model.backbone.encoder, ds, progress=progress))
    tc = job.optim
    return BatchLoader(ds, normalizer, priors, tc.batch_size, tc.seed, cfg.action_dim, cfg.state_dim,
                       info.rank, info.world_size, shift=job.shift_aug, features=features, stale=job.stale,
                       view_swap=job.view_swap, swap_views=job.view_swap_views)


def _fit(job: TrainRun, model, step_fn, loader, opt, params, ema: dict, state: TrainState, save, info) -> None:
    """The step loop, from `state.step` to `job.optim.steps`: a log row every `log_every` steps and `save(state)`
    every `save_every` steps and at the last."""
    tc, out = job.optim, Path(job.out)
    log = _Logger(out, info.is_main, state.step)
    t_run = time.perf_counter() - log.train_s  # training seconds so far count across --resume
    bar = tqdm(total=tc.steps, initial=state.step, desc=f"train {job.preset}", unit="step", mininterval=2.0,
               disable=not info.is_main or job.quiet, dynamic_ncols=True)
    autocast = _autocast(job, info)
    live = model.state_dict()  # after any resume: load_state_dict copies in place
    model.train()
    t_last, n_last = time.perf_counter(), 0
    while state.step < tc.steps:
        for g in opt.param_groups:
            g["lr"] = tc.lr_at(state.step)
        logs_acc, grad_norm = _optimizer_step(step_fn, loader, opt, params, state.step, tc, info, autocast)
        state.step += 1
        _ema_update(ema, live, tc.ema_decay, state.step)
        n_last += tc.batch_size * tc.grad_accum * info.world_size
        if state.step % tc.log_every == 0 or state.step == tc.steps:
            dt = time.perf_counter() - t_last
            row = {"step": state.step, **{k: D.all_reduce_mean(v, info) for k, v in logs_acc.items()},
                   "lr": opt.param_groups[0]["lr"], "grad_norm": grad_norm, "samples_per_s": n_last / max(dt, 1e-9),
                   "train_s": time.perf_counter() - t_run}
            if info.device.startswith("cuda"):  # this rank's peak, for benchmarks/gpu_check.sh
                row["peak_mem_gb"] = torch.cuda.max_memory_allocated() / 1e9
            log.write(row)
            bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{row['samples_per_s']:.0f}")
            t_last, n_last = time.perf_counter(), 0
        bar.update(1)
        snap = tc.snapshot_every and (state.step % tc.snapshot_every == 0 or state.step == tc.steps)
        if state.step % tc.save_every == 0 or state.step == tc.steps or snap:
            save(state)
        if snap and info.is_main:
            _snapshot(out, state.step, time.perf_counter() - t_run)
    bar.close()
    log.close()


def _snapshot(out: Path, step: int, train_s: float) -> None:
    """RUN/checkpoint (just saved) copied to RUN/snapshots/step_N, with the training seconds it took
    (snapshot.json); written beside and renamed into place, so a crash leaves no half snapshot."""
    def write(tmp: Path) -> None:
        shutil.copytree(out / "checkpoint", tmp)
        write_json(tmp / "snapshot.json", {"step": step, "train_seconds": round(train_s, 3)})

    atomic_dir(out / "snapshots" / f"step_{step:06d}", write)


def _autocast(job: TrainRun, info):
    if job.strategy == "fsdp":
        from worldpilot.train.fsdp import FsdpOptions, autocast

        return autocast(info, FsdpOptions(job.fsdp_param_dtype, job.activation_checkpointing))
    return torch.autocast("cuda", dtype=torch.bfloat16, enabled=info.device.startswith("cuda"))


def _save_sharded(out: Path, model, opt, ema: dict, settings: dict, normalizer, extra: dict, info,
                  state: TrainState) -> None:
    """FSDP: RUN/state as sharded DCP (every rank writes its shards) and RUN/checkpoint gathered into the format
    of a DDP run's (the EMA weights, full tensors, rank 0)."""
    from worldpilot.train.fsdp import full_state, save_sharded_state

    save_rng(out / "state", info)
    save_sharded_state(out / "state", model, opt, ema, settings, state.step, info)
    weights = full_state(ema)
    if info.is_main:
        dtypes = {k: v.dtype for k, v in model.state_dict().items()}
        save_policy(out / "checkpoint", model, state.step, normalizer, extra,
                    state_dict={k: v.to(dtypes[k]) for k, v in weights.items()})
    torch.distributed.barrier()


def _save(out: Path, model, opt, ema: dict, settings: dict, normalizer, extra: dict, info, state: TrainState) -> None:
    """RUN/state (what --resume needs, every rank's RNG) and RUN/checkpoint (the EMA weights) at `state.step`."""
    save_rng(out / "state", info)
    D.barrier(info)
    if info.is_main:
        save_train_state(out / "state", model, opt, ema, settings, state, info)
        save_policy(out / "checkpoint", model, state.step, normalizer, extra, state_dict=_ema_state(ema, model))
    D.barrier(info)


def _model_config(job: TrainRun, ds, prior_info: dict, image_size: int, enc_meta: dict | None):
    """The policy's ModelConfig: the preset and options of `job`, the widths of the dataset and the priors (and,
    with a pretrained encoder, `enc_meta` = its encoder.json, the width of the hand state it reads)."""
    hand = {}
    if enc_meta is not None:  # a pretrained encoder that reads the hand state fixes its width
        hand_dim = int(enc_meta["backbone"].get("hand_state_dim", 0))
        if hand_dim and hand_dim != ds.state_dim:
            raise UserError(f"train: --encoder {job.encoder} reads a proprio state of width {hand_dim}, the dataset's "
                             f"observation.state has width {ds.state_dim}; pretrain an encoder with --no-hand-state")
        hand = {"hand_state_dim": hand_dim}
    return make_config(job.preset, job.size, action_dim=ds.action_dim, state_dim=ds.state_dim,
                       action_horizon=job.action_horizon,
                       backbone=dict(kind=job.backbone, hf_path=job.hf_path, freeze=job.freeze_backbone,
                                     patch=job.patch, num_views=len(ds.camera_keys), image_size=image_size, **hand,
                                     **(dict(encoder_path=str(job.encoder), freeze_encoder=not job.tune_encoder)
                                        if job.encoder else {})),
                       head=dict(state_dropout=job.state_dropout, lead_weight=job.lead_weight,
                                 lead_steps=job.lead_steps),
                       flow=dict(min_one_minus_tau=job.min_one_minus_tau),
                       steering=dict(latent_dim=int(prior_info.get("latent_dim", 16)), dropout=job.dropout,
                                     dropout_mode=job.dropout_mode,
                                     trajectory_rate=prior_info.get("trajectory_rate"),
                                     max_prior_age=job.stale_prior, uncertainty_gate=job.uncertainty_gate))


def _build_model(job: TrainRun, cfg, seed: int, encoder: tuple[dict, dict] | None):
    """The initial policy: the same weights on every rank (seeded here), the tiny backbone's encoder from
    `encoder` = (weights, encoder.json) of `job.encoder`."""
    from worldpilot.model.world_pilot import WorldPilot

    torch.manual_seed(seed)  # identical initial weights on every rank
    model = WorldPilot(cfg)
    if encoder is not None:
        if job.backbone != "tiny":
            raise UserError("train: --encoder is for the tiny backbone (an hf VLM is pretrained already)")
        from worldpilot.train.pretrain_encoder import check_encoder_config

        check_encoder_config(encoder[1], cfg.backbone, Path(job.encoder) / "encoder.json")
        model.load_encoder(encoder[0])
    return model


def _optimizer_step(step_fn, loader, opt, params, step: int, tc: TrainConfig, info, autocast) -> tuple[dict, float]:
    """One optimizer step over `tc.grad_accum` micro-batches (DDP syncs gradients on the last one only);
    -> (the step's mean logs, the gradient norm before clipping)."""
    logs_acc = {}
    for micro in range(tc.grad_accum):
        batch = loader(step, micro).to(info.device)
        sync = micro == tc.grad_accum - 1 or not info.enabled
        ctx = step_fn.no_sync() if not sync else contextlib.nullcontext()
        with ctx, autocast:
            loss, logs = step_fn(batch)
            (loss / tc.grad_accum).backward()
        for k, v in logs.items():
            logs_acc[k] = logs_acc.get(k, 0.0) + v / tc.grad_accum
    grad_norm = _clip_grad_norm(params, tc.clip)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return logs_acc, grad_norm


def _clip_grad_norm(params, clip: float) -> float:
    norm = torch.nn.utils.clip_grad_norm_(params, clip)
    return (norm.full_tensor() if hasattr(norm, "full_tensor") else norm).item()  # FSDP: a DTensor over the shards


def _verify_sync(model, out: Path, step: int, info) -> None:
    """All ranks' weights must agree after an optimizer step; a DDP bug shows here, not in the loss."""
    flat = torch.cat([p.detach().double().flatten() for p in model.parameters()])
    mine = torch.stack([flat.sum(), (flat * torch.arange(1, flat.numel() + 1, dtype=torch.float64)).sum()])
    mine = mine.to(info.device)
    gathered = [torch.zeros_like(mine) for _ in range(info.world_size)]
    if info.enabled:
        torch.distributed.all_gather(gathered, mine)
    else:
        gathered = [mine]
    sums = [g.cpu().tolist() for g in gathered]
    in_sync = all(s == sums[0] for s in sums)
    if info.is_main:
        write_json(out / "sync.json", {"step": step, "world_size": info.world_size, "checksums": sums,
                                       "in_sync": in_sync})
    if not in_sync:
        raise RuntimeError(f"DDP ranks diverged at step {step}: weight checksums {sums}")


@torch.no_grad()
def _ema_update(ema: dict, live: dict, decay: float, step: int) -> None:
    """live: the model's state dict, built once; its tensors share storage with the parameters."""
    d = min(decay, (1 + step) / (10 + step))  # short runs: the EMA warms up instead of lagging far behind
    for k, v in live.items():
        if v.dtype.is_floating_point:
            ema[k].mul_(d).add_(v.detach().float(), alpha=1 - d)
        else:
            ema[k].copy_(v)


def _ema_state(ema: dict, model) -> dict:
    ref = model.state_dict()
    return {k: v.to(ref[k].dtype) for k, v in ema.items()}


class _Logger:
    """JSON lines + TensorBoard event files, rank 0 only; a resumed run appends after its last step."""

    def __init__(self, out: Path, enabled: bool, start_step: int):
        self.enabled, self.train_s = enabled, 0.0  # train_s: the training seconds of the last kept row
        if not enabled:
            return
        from tensorboardX import SummaryWriter

        path = out / "log.jsonl"
        if path.exists():  # drop lines past the resumed step (logged after the last save of a killed run)
            keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start_step]
            path.write_text("".join(ln + "\n" for ln in keep))
            if keep:
                self.train_s = float(json.loads(keep[-1]).get("train_s", 0.0))
        self.f = open(path, "a")
        self.tb = SummaryWriter(str(out / "tb"), purge_step=start_step + 1 if start_step else None)

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()
        for k, v in row.items():
            if k != "step":
                self.tb.add_scalar(f"train/{k}", v, row["step"])

    def close(self) -> None:
        if self.enabled:
            self.f.close()
            self.tb.close()


def run(args) -> int:
    out = train(run_from_args(args))
    print(f"policy checkpoint: {out / 'checkpoint'}")
    return 0

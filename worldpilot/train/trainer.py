"""Train a World Pilot policy (any preset) on a LeRobot dataset joined with its WAM prior cache.

AdamW with linear warmup and cosine decay, gradient clipping, EMA, gradient accumulation; periodic
checkpoints and an exact `--resume` (same step, optimizer, EMA and RNG state). Launch on several
devices with `torchrun --nproc_per_node=N -m worldpilot.cli train ...` (DDP; gloo on CPU, nccl on CUDA;
`--strategy fsdp` shards). The run's settings are run_config.py's `TrainRun`; what DDP and FSDP do differently
is strategy.py's; the state a resume reads is state.py's; the log and snapshots are run_log.py's.

    RUN/checkpoint/   the policy to evaluate or serve (EMA weights, normalization, config)
    RUN/state/        what --resume needs: raw weights, EMA, optimizer moments, RNG, step
    RUN/log.jsonl     one JSON line per logged step;  RUN/tb/  TensorBoard event files
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import torch
from tqdm import tqdm

from worldpilot.config import ACTION_FREE_PRESETS, make_config
from worldpilot.data.normalize import ACTION_KEY, STATE_KEY, Normalizer
from worldpilot.errors import UserError
from worldpilot.fileio import write_json
from worldpilot.model.checkpoint import save_policy
from worldpilot.train import distributed as D
from worldpilot.train.loader import BatchLoader, PrefetchedBatches
from worldpilot.train.run_config import ModelOptions, TrainConfig, TrainRun, add_arguments, run_from_args  # noqa: F401 - the API
from worldpilot.train.run_log import RunLog, snapshot
from worldpilot.train.state import TrainState, ema_update


def build_priors(dataset, preset: str, priors: str | None = None, wam: str | None = None, online: bool = False,
                 uncertainty: bool = False, extra_priors: tuple = ()):
    """The prior source for a preset: None (no WAM needed), the cache, or the WAM online (`uncertainty`: with the
    WAM's uncertainty, for an uncertainty-gated policy); with `extra_priors` (a ConcatDataset `dataset`), each
    dataset's own cache (`open_concat_priors`)."""
    cfg = make_config(preset)
    if not cfg.needs_prior:
        if uncertainty:
            raise UserError(f"--uncertainty-gate: preset {preset!r} reads no WAM prior, so there is nothing to gate")
        return None, {}
    from worldpilot.train.priors import open_concat_priors, open_prior_source

    if extra_priors:
        source, info = open_concat_priors(dataset, (priors, *extra_priors), wam, cfg.needs_image, uncertainty)
    else:
        source, info = open_prior_source(dataset, priors=priors, wam=wam, online=online, need_image=cfg.needs_image,
                                         need_uncertainty=uncertainty)
    if preset in ACTION_FREE_PRESETS and not info.get("action_free"):
        print(f"warning: preset {preset!r} stands for an action-free WAM, but the priors come from a WAM trained "
              "with actions (train one with `worldpilot train-wam --action-free`)")
    return source, info


def train(job: TrainRun) -> Path:
    """Train `job` into `job.out`; -> the run directory (RUN/checkpoint is the policy to evaluate or serve)."""
    import torch.distributed as dist

    from worldpilot.train import strategy as S

    # a process group the caller made (a script under torchrun that trains twice) stays the caller's to destroy
    owned = not dist.is_initialized()
    info = D.init_distributed(job.device)
    strategy = S.for_job(job, info)
    with strategy.session():
        out = _train(job, info, strategy)
    if owned:
        D.cleanup(info)
    return out


def _train(job: TrainRun, info, strategy) -> Path:
    if job.threads:
        torch.set_num_threads(job.threads)
    tc = job.optim
    out = Path(job.out)
    ds = training_dataset(job)
    priors, prior_info = build_priors(ds, job.preset, job.priors, job.wam, job.online_wam, job.model.uncertainty_gate,
                                      job.extra_priors)
    image_size = int(ds[0]["images"].shape[1])
    encoder = _pretrained_encoder(job)
    cfg = _model_config(job, ds, prior_info, image_size, None if encoder is None else encoder[1])
    modes = {ACTION_KEY: "mean_std", **({STATE_KEY: "mean_std"} if ds.state_dim else {})}
    normalizer = Normalizer.from_dataset_stats(ds.stats, modes)
    extra, settings = _run_records(job, ds, cfg, prior_info, image_size, info.world_size)
    settings.update(strategy.settings())

    model = _build_model(job, cfg, tc.seed, encoder).to(info.device)
    if cfg.wam_only:  # nothing to train: the checkpoint carries the statistics and the WAM to execute
        if info.is_main:
            save_policy(out / "checkpoint", model, 0, normalizer, extra)
        return out
    if strategy.wraps_first:  # the loader first: a frozen encoder's feature cache runs the encoder outside the root
        loader = _batch_loader(job, cfg, model, ds, normalizer, priors, info)
        step_fn = strategy.wrap(model)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(param_groups(model, tc), lr=tc.lr, betas=(0.9, tc.beta2), weight_decay=tc.weight_decay)
    ema = {k: v.detach().clone().float() for k, v in model.state_dict().items()}
    torch.manual_seed(tc.seed + 1 + info.rank)  # flow noise, tau and dropout differ across ranks
    state = _start_or_resume(job, strategy, model, opt, ema, settings, info)
    if not strategy.wraps_first:
        step_fn = strategy.wrap(model)
        loader = _batch_loader(job, cfg, model, ds, normalizer, priors, info)
    save = functools.partial(strategy.save, out, model, opt, ema, settings, normalizer, extra)
    _fit(job, strategy, model, step_fn, loader, opt, params, ema, state, save, info)
    if job.verify_sync:
        strategy.verify_sync(model, out, state.step)
    return out


def param_groups(model, tc) -> list[dict]:
    """AdamW's parameter groups: one, or with --backbone-lr the backbone's parameters apart, their learning rate
    that share of --lr's at every step ("lr_scale")."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if tc.backbone_lr is None:
        return [{"params": [p for _, p in named]}]
    inside = [p for n, p in named if n.split(".")[0] == "backbone"]
    return [{"params": inside, "lr_scale": tc.backbone_lr / tc.lr},
            {"params": [p for n, p in named if n.split(".")[0] != "backbone"], "lr_scale": 1.0}]


def training_dataset(job: TrainRun):
    """The frames to train on: the LeRobotDataset of --data, or with --extra-data the ConcatDataset of --data and
    every extra dataset (worldpilot/data/concat.py), after refusing what extra datasets cannot go with."""
    from worldpilot.data.reader import LeRobotDataset

    if job.extra_data:
        _check_extra_data(job)
    ds = LeRobotDataset(job.data, action_horizon=job.model.action_horizon, key_map=job.key_map, streaming=job.streaming)
    if not job.extra_data:
        return ds
    from worldpilot.data.concat import ConcatDataset

    extras = [LeRobotDataset(d, action_horizon=job.model.action_horizon, key_map=job.key_map, streaming=job.streaming)
              for d in job.extra_data]
    return ConcatDataset([ds, *extras], [str(job.data), *job.extra_data])


def _check_extra_data(job: TrainRun) -> None:
    """--extra-data: with a WAM, one prior cache per dataset (--priors, then --extra-priors in order), never the
    WAM online; and no dataset twice."""
    if job.online_wam:
        raise UserError("train --extra-data: WAM priors come per dataset from their caches (--priors and "
                         "--extra-priors); found --online-wam")
    if make_config(job.preset).needs_prior:
        if not job.priors or len(job.extra_priors) != len(job.extra_data):
            raise UserError(f"train --extra-data with --preset {job.preset}: expected --priors for --data and one "
                             f"--extra-priors per --extra-data ({len(job.extra_data)}, in the same order), found "
                             f"{'--priors and ' if job.priors else 'no --priors and '}{len(job.extra_priors)} "
                             "--extra-priors")
    elif job.priors or job.extra_priors:
        found = " ".join(f for f, on in (("--priors", job.priors), ("--extra-priors", job.extra_priors)) if on)
        raise UserError(f"train --extra-data: preset {job.preset!r} reads no WAM prior; drop {found}")
    seen = {Path(job.data).resolve(): "--data"}
    for d in job.extra_data:
        if Path(d).resolve() in seen:
            raise UserError(f"train --extra-data {d}: expected a dataset not given before, found the same "
                             f"directory as {seen[Path(d).resolve()]} (its frames would count twice)")
        seen[Path(d).resolve()] = f"--extra-data {d}"


def _pretrained_encoder(job: TrainRun) -> tuple[dict, dict] | None:
    """(weights, encoder.json) of `job.model.encoder`, read and hash-checked once; None without one."""
    if not job.model.encoder:
        return None
    from worldpilot.train.pretrain_encoder import load_encoder

    return load_encoder(job.model.encoder)


def _run_records(job: TrainRun, ds, cfg, prior_info: dict, image_size: int, world_size: int) -> tuple[dict, dict]:
    """(what the policy checkpoint records beside the weights, the settings a --resume must match)."""
    tc = job.optim
    extra = {"camera_names": ds.camera_names, "image_size": image_size,
             "wam": prior_info.get("wam"), "wam_steps": prior_info.get("steps", 5),
             "latent_step": prior_info.get("latent_step", 5), "dataset": str(job.data),
             "uncertainty_draws": prior_info.get("uncertainty_draws", 0),
             "dataset_fingerprint": ds.fingerprint, "train": tc.record(),
             # how the policy is meant to run (eval and serve take it unless a flag says otherwise): the replan
             # interval its loss weighted for, the prior reuse it was trained to read
             "run_with": {"replan_every": job.model.lead_steps, "prior_every": max(1, job.model.stale_prior)}}
    if job.extra_data:  # only then, so that a one-dataset run records and resumes as before
        extra["extra_datasets"] = list(job.extra_data)
    if job.extra_priors:
        extra["extra_priors"] = list(job.extra_priors)
    settings = {"preset": job.preset, "size": job.size, "data": str(job.data), "priors": job.priors,
                "shift_aug": job.shift_aug, "encoder": job.model.encoder,
                "model": cfg.to_dict(), "train": tc.record(), "world_size": world_size}
    if job.key_map:
        settings["key_map"] = job.key_map
    if job.extra_data:
        settings["extra_data"] = list(job.extra_data)
    if job.extra_priors:
        settings["extra_priors"] = list(job.extra_priors)
    if job.model.stale_prior:  # only then, so that runs from before the option resume as they were
        settings["stale"] = list(job.stale)
    if job.view_swap:  # the same
        settings["view_swap"] = job.view_swap
        if job.view_swap_views != "all":
            settings["view_swap_views"] = job.view_swap_views
    return extra, settings  # the strategy adds its own (its settings())


def _start_or_resume(job: TrainRun, strategy, model, opt, ema: dict, settings: dict, info) -> TrainState:
    """The state to train from: RUN/state loaded into `model`, `opt` and `ema` with --resume, else step 0 (and
    RUN/train_config.json written)."""
    out = Path(job.out)
    if (out / "state" / "state.json").exists():
        if not job.resume:
            raise UserError(f"{out}: a run already exists here; pass --resume to continue it, or choose another --out")
        return strategy.resume(out / "state", model, opt, ema, settings)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "train_config.json", settings)
    return TrainState(step=0)


def _batch_loader(job: TrainRun, cfg, model, ds, normalizer, priors, info) -> BatchLoader:
    """This rank's batches; a frozen tiny encoder's features are computed once here instead of every step."""
    features = None
    if cfg.backbone.kind == "tiny" and cfg.backbone.freeze_encoder:
        from worldpilot.train.loader import encode_frames, shared_encode_frames

        progress = info.is_main and not job.no_progress
        features = (shared_encode_frames(model.backbone.encoder, ds, job.feature_cache, progress) if job.feature_cache
                    else encode_frames(model.backbone.encoder, ds, progress=progress))
    tc = job.optim
    return BatchLoader(ds, normalizer, priors, tc.batch_size, tc.seed, cfg.action_dim, cfg.state_dim,
                       info.rank, info.world_size, shift=job.shift_aug, features=features, stale=job.stale,
                       view_swap=job.view_swap, swap_views=job.view_swap_views)


def _fit(job: TrainRun, strategy, model, step_fn, loader, opt, params, ema: dict, state: TrainState, save,
         info) -> None:
    """The step loop, from `state.step` to `job.optim.steps`: a log row every `log_every` steps and `save(state)`
    every `save_every` steps and at the last."""
    tc, out = job.optim, Path(job.out)
    log = RunLog(out, info.is_main, state.step)
    t_run = time.perf_counter() - log.train_s  # training seconds so far count across --resume
    bar = tqdm(total=tc.steps, initial=state.step, desc=f"train {job.preset}", unit="step", mininterval=2.0,
               disable=not info.is_main or job.no_progress, dynamic_ncols=True)
    autocast = strategy.autocast()
    if job.loader_workers:  # the same batches, made ahead in worker processes
        loader = PrefetchedBatches(loader, state.step, tc.steps, tc.grad_accum, job.loader_workers)
    live = model.state_dict()  # after any resume: load_state_dict copies in place
    model.train()
    t_last, n_last = time.perf_counter(), 0
    while state.step < tc.steps:
        for g in opt.param_groups:
            g["lr"] = tc.lr_at(state.step) * g.get("lr_scale", 1.0)
        logs_acc, grad_norm = _optimizer_step(strategy, step_fn, loader, opt, params, state.step, tc, info,
                                              autocast)
        state.step += 1
        ema_update(ema, live, tc.ema_decay, state.step)
        n_last += tc.batch_size * tc.grad_accum * info.world_size
        if state.step % tc.log_every == 0 or state.step == tc.steps:
            dt = time.perf_counter() - t_last
            row = {"step": state.step, **{k: D.all_reduce_mean(v, info) for k, v in logs_acc.items()},
                   "lr": opt.param_groups[0]["lr"], "grad_norm": grad_norm, "samples_per_s": n_last / max(dt, 1e-9),
                   "train_s": time.perf_counter() - t_run}
            if info.device.startswith("cuda"):  # this rank's peak, for benchmarks/gpu_check_cli.sh
                row["peak_mem_gb"] = torch.cuda.max_memory_allocated() / 1e9
            log.write(row)
            bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{row['samples_per_s']:.0f}")
            t_last, n_last = time.perf_counter(), 0
        bar.update(1)
        snap = tc.snapshot_every and (state.step % tc.snapshot_every == 0 or state.step == tc.steps)
        snap_s = time.perf_counter() - t_run  # the snapshot's training seconds, before this step's save
        if state.step % tc.save_every == 0 or state.step == tc.steps or snap:
            save(state)
        if snap and info.is_main:
            snapshot(out, state.step, snap_s)
    if tc.steps == 0 and state.step == 0:  # `--steps 0`: the initialized policy (and its statistics) written
        save(state)
    bar.close()
    log.close()


def _model_config(job: TrainRun, ds, prior_info: dict, image_size: int, enc_meta: dict | None):
    """The policy's ModelConfig: the preset and options of `job`, the widths of the dataset and the priors (and,
    with a pretrained encoder, `enc_meta` = its encoder.json, the width of the hand state it reads)."""
    hand = {}
    if enc_meta is not None:  # a pretrained encoder that reads the hand state fixes its width
        hand_dim = int(enc_meta["backbone"].get("hand_state_dim", 0))
        if hand_dim and hand_dim != ds.state_dim:
            raise UserError(f"train: --encoder {job.model.encoder} reads a proprio state of width {hand_dim}, the dataset's "
                             f"observation.state has width {ds.state_dim}; pretrain an encoder with --no-hand-state")
        hand = {"hand_state_dim": hand_dim}
    return make_config(job.preset, job.size, action_dim=ds.action_dim, state_dim=ds.state_dim,
                       **job.model.overrides(len(ds.camera_keys), image_size, hand, prior_info))


def _build_model(job: TrainRun, cfg, seed: int, encoder: tuple[dict, dict] | None):
    """The initial policy: the same weights on every rank (seeded here), the tiny backbone's encoder from
    `encoder` = (weights, encoder.json) of `job.model.encoder`."""
    from worldpilot.model.world_pilot import WorldPilot

    torch.manual_seed(seed)  # identical initial weights on every rank
    model = WorldPilot(cfg)
    if encoder is not None:
        if job.model.backbone != "tiny":
            raise UserError("train: --encoder is for the tiny backbone (an hf VLM is pretrained already)")
        from worldpilot.train.pretrain_encoder import check_encoder_config

        check_encoder_config(encoder[1], cfg.backbone, Path(job.model.encoder) / "encoder.json")
        model.load_encoder(encoder[0])
    return model


def _optimizer_step(strategy, step_fn, loader, opt, params, step: int, tc: TrainConfig, info,
                    autocast) -> tuple[dict, float]:
    """One optimizer step over `tc.grad_accum` micro-batches (gradients synced on the last one only);
    -> (the step's mean logs, the gradient norm before clipping)."""
    logs_acc = {}
    for micro in range(tc.grad_accum):
        batch = loader(step, micro).to(info.device)
        with strategy.no_sync(step_fn, micro == tc.grad_accum - 1), autocast:
            loss, logs = step_fn(batch)
            (loss / tc.grad_accum).backward()
        for k, v in logs.items():
            logs_acc[k] = logs_acc.get(k, 0.0) + v / tc.grad_accum
    grad_norm = strategy.clip_grad_norm(params, tc.clip)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return logs_acc, grad_norm


def run(args) -> int:
    out = train(run_from_args(args))
    print(f"policy checkpoint: {out / 'checkpoint'}")
    return 0

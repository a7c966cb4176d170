"""`worldpilot train-wam`: train the tiny WAM in the two phases of Cosmos Policy, at CPU scale.

Phase 1, "video pretraining" analogue, on the visually randomized corpus (`--pretrain-data`; the
demonstrations themselves when absent — the in-distribution control WAM):
  1a  the conv VAE (reconstruction + KL); then the latent shift/scale are measured and frozen in;
  1b  the latent DiT, action-free: future-scene latent only.
Phase 2, "action post-training", on the demonstrations: the DiT jointly denoises the future latent and
the Tw-step action trajectory (with `--action-free`, the future latent only: the Cosmos-Predict analogue).

Held-out demonstration episodes are never trained on; the final report compares the predicted future
latent with the encoding of the true future frame (and with copying the current latent), and the
trajectory with the expert's. Checkpoints: OUT/train_state (resumable with --resume) and, at the end,
the WAM itself (OUT/model.safetensors + OUT/wam.json) and OUT/report.json.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from worldpilot.fileio import write_json
from worldpilot.train import state as S
from worldpilot.train.schedule import warmup_cosine_lr
from worldpilot.wam.config import make_wam_config
from worldpilot.wam.data import FrameTable, load_frames, split_episodes
from worldpilot.wam.tiny_wam import TinyWAM, WamCheckpointError, save_wam, tokenize

PHASES = ("vae", "pretrain", "posttrain")


@dataclass(frozen=True)
class TrainOptions:
    vae_steps: int = 500
    pretrain_steps: int = 700
    posttrain_steps: int = 700
    vae_batch: int = 16  # frames (x V views)
    batch: int = 32
    vae_lr: float = 2e-3
    lr: float = 1e-3
    size: str = "tiny"
    action_free: bool = False
    future_offset: int = 10
    traj_len: int = 16
    holdout: float = 0.1
    max_frames: int = 20000
    eval_frames: int = 256
    save_every: int = 250
    seed: int = 0

    def steps(self, phase: str) -> int:
        return getattr(self, f"{phase}_steps")


def lr_at(step: int, total: int, base: float) -> float:
    """5% linear warmup, then cosine down to 10% of base."""
    return warmup_cosine_lr(step, total, base, max(1, total // 20), 0.1)


def _generator(seed: int, phase: str, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + PHASES.index(phase) * 100_003 + step)


# ---- one step of each phase --------------------------------------------------------------------------------
def vae_step(wam: TinyWAM, table: FrameTable, opts: TrainOptions, step: int) -> tuple[torch.Tensor, dict]:
    g = _generator(opts.seed, "vae", step)
    rows = torch.randint(len(table), (opts.vae_batch,), generator=g).numpy()
    x = torch.from_numpy(table.images[rows]).flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1  # (B V, 3, H, W)
    return wam.vae.loss(x, wam.cfg.kl_weight, generator=g)


def flow_loss(wam: TinyWAM, pred: torch.Tensor, clean: torch.Tensor, tau: torch.Tensor,
              mask: torch.Tensor | None = None) -> torch.Tensor:
    """The clean-prediction loss, weighted per WamConfig.loss_weighting (see there)."""
    if wam.cfg.loss_weighting == "velocity":
        return wam.flow.loss(pred, clean, tau, mask)
    err = (pred - clean).pow(2)
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype).unsqueeze(-1)
    return (err * m).sum() / (m.sum() * err.shape[-1]).clamp_min(1.0)


def dit_step(wam: TinyWAM, table: FrameTable, latents: torch.Tensor, text: torch.Tensor, opts: TrainOptions,
             phase: str, step: int, with_actions: bool) -> tuple[torch.Tensor, dict]:
    g = _generator(opts.seed, phase, step)
    rows = torch.randint(len(table), (opts.batch,), generator=g).numpy()
    z_now, z_fut = latents[rows], latents[table.future[rows]]  # (B, Nz, Cz)
    state = wam.normalize_state(torch.from_numpy(table.state[rows]))  # (B, S) | None
    tau = wam.flow.sample_tau(len(rows), generator=g)  # (B,)
    x_z = wam.flow.interpolate(z_fut, torch.randn(z_fut.shape, generator=g), tau)
    x_a = a = mask = None
    if with_actions:
        chunk, m = table.chunks(rows, wam.cfg.traj_len)
        a = wam.normalize_action(torch.from_numpy(chunk))  # (B, Tw, Aw)
        mask = torch.from_numpy(m)  # (B, Tw)
        x_a = wam.flow.interpolate(a, torch.randn(a.shape, generator=g), tau)
    z_pred, a_pred = wam.dit(z_now, text[rows], state, x_z, tau, x_a)
    loss_z = flow_loss(wam, z_pred, z_fut, tau)
    logs = {"z": loss_z.item()}
    if not with_actions:
        return loss_z, logs
    loss_a = flow_loss(wam, a_pred, a, tau, mask)
    logs["a"] = loss_a.item()
    return loss_z + wam.cfg.action_weight * loss_a, logs


@torch.no_grad()
def encode_table(wam: TinyWAM, table: FrameTable, batch: int = 256) -> torch.Tensor:
    """Latent tokens of every frame, (N, Nz, Cz)."""
    out = [wam.encode(torch.from_numpy(table.images[i:i + batch])) for i in range(0, len(table), batch)]
    return torch.cat(out)


@torch.no_grad()
def set_latent_scale(wam: TinyWAM, table: FrameTable, max_frames: int = 2048):
    rows = np.linspace(0, len(table) - 1, min(len(table), max_frames)).round().astype(int)
    x = torch.from_numpy(table.images[rows]).flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1
    mu = torch.cat([wam.vae.encode(x[i:i + 256])[0] for i in range(0, len(x), 256)])  # (N, C, h, w)
    wam.latent_shift.copy_(mu.mean(dim=(0, 2, 3)))
    wam.latent_scale.copy_((mu - wam.latent_shift.view(1, -1, 1, 1)).std())


# ---- held-out report -------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(wam: TinyWAM, table: FrameTable, latents: torch.Tensor, opts: TrainOptions, with_actions: bool,
             steps: int = 5) -> dict:
    """Errors on held-out frames: VAE reconstruction, future latent (per latent step) and trajectory."""
    rows = np.unique(np.linspace(0, len(table) - 1, min(len(table), opts.eval_frames)).round().astype(int))
    imgs = torch.from_numpy(table.images[rows])
    z_now, z_fut = latents[rows], latents[table.future[rows]]
    recon = wam.decode(z_now).float() / 255
    report = {"frames": len(rows), "vae_recon_mse": float((recon - imgs.float() / 255).pow(2).mean())}
    report["vae_psnr_db"] = float(-10 * math.log10(max(report["vae_recon_mse"], 1e-12)))
    text = tokenize([table.instruction[r] for r in rows], wam.cfg.text_vocab, wam.cfg.text_len)
    state = wam.normalize_state(torch.from_numpy(table.state[rows]))
    noise = wam.indexed_noise(table.index[rows].tolist(), opts.seed, with_actions)
    copy = float((z_now - z_fut).pow(2).mean())
    report["latent_mse_copy_current"] = copy
    for k in sorted({1, min(3, steps), steps}):  # the last is `steps`, whose trajectory is kept
        z, traj = wam.sample(z_now, text, state, noise, steps, k)
        report[f"latent_mse_step{k}"] = float((z - z_fut).pow(2).mean())
    report["latent_mse_vs_copy"] = report[f"latent_mse_step{steps}"] / max(copy, 1e-12)
    if traj is not None:
        chunk, m = table.chunks(rows, wam.cfg.traj_len)
        expert, mask = torch.from_numpy(chunk), torch.from_numpy(m).unsqueeze(-1).float()
        pred = wam.unnormalize_action(traj)

        def masked(err):
            return float((err * mask).sum() / (mask.sum() * err.shape[-1]))

        report["traj_mse"] = masked((pred - expert).pow(2))
        report["traj_mae"] = masked((pred - expert).abs())
        report["traj_mse_mean_action"] = masked((wam.action_mean - expert).pow(2))
        k = min(10, wam.cfg.traj_len)  # the policy's horizon K
        report[f"traj_mse_first{k}"] = float(((pred - expert).pow(2) * mask)[:, :k].sum()
                                             / (mask[:, :k].sum() * expert.shape[-1]))
    return report


# ---- resumable training state ----------------------------------------------------------------------------
def save_state(out: Path, wam: TinyWAM, opt: torch.optim.Optimizer | None, phase: str, step: int,
               opts: TrainOptions, reports: dict, timings: dict):
    """OUT/train_state in the trainers' one format (train/state.py), the phase, config and reports beside."""
    S.save_state(out / "train_state", {"model": wam.state_dict()}, opt, step, json.loads(json.dumps(asdict(opts))),
                 {"phase": phase, "config": wam.cfg.to_dict(), "reports": reports, "timings": timings})


RESUMABLE_CHANGES = ("save_every", "eval_frames")  # options a resumed run may change


def load_state(out: Path, wam: TinyWAM, opts: TrainOptions) -> dict:
    """OUT/train_state's state.json with "opt_state" (the optimizer's state dict, or None), its weights loaded
    into `wam` after checking its config, options and files."""
    d = out / "train_state"
    meta = S.read_state(d)
    if meta is None:
        raise WamCheckpointError(f"{d}: no state.json; nothing to resume")
    if meta.get("config") != json.loads(json.dumps(wam.cfg.to_dict())):
        raise WamCheckpointError(f"{d}: the saved WAM config differs from the requested one; use a new --out")
    now, saved = json.loads(json.dumps(asdict(opts))), meta["settings"]
    changed = sorted(k for k in now if k not in RESUMABLE_CHANGES and saved.get(k) != now[k])
    if changed:
        raise WamCheckpointError(f"{d}: cannot resume with other settings: "
                                 + ", ".join(f"{k} was {saved.get(k)!r}, now {now[k]!r}" for k in changed))
    wam.load_state_dict(S.load_state(d, meta, ("model",))["model"])
    meta["opt_state"] = S.optimizer_state_of(d, meta)
    return meta


def make_optimizer(wam: TinyWAM, phase: str, opts: TrainOptions) -> torch.optim.Optimizer:
    params = wam.vae.parameters() if phase == "vae" else wam.dit.parameters()
    return torch.optim.AdamW(params, lr=opts.vae_lr if phase == "vae" else opts.lr, weight_decay=0.01 if phase != "vae"
                             else 0.0, betas=(0.9, 0.99))


# ---- the program -----------------------------------------------------------------------------------------
def _phase_step(wam: TinyWAM, opt, ph: str, step: int, total: int, table, latents, text, opts: TrainOptions,
                with_actions: bool):
    """One optimizer step of phase `ph` on `table` (the VAE on frames, the DiT on their latents) -> (loss, logs)."""
    for group in opt.param_groups:
        group["lr"] = lr_at(step, total, opts.vae_lr if ph == "vae" else opts.lr)
    if ph == "vae":
        loss, logs = vae_step(wam, table, opts, step)
    else:
        loss, logs = dit_step(wam, table, latents, text, opts, ph, step, with_actions)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], 1.0)
    opt.step()
    return loss, logs


def train_wam(demos, out: str | Path, pretrain=None, opts: TrainOptions = TrainOptions(), resume: bool = False,
              progress: bool = True) -> dict:
    """Train a TinyWAM on `demos` (+ `pretrain` corpus) into `out`; returns the report. Datasets have the
    LeRobotDataset interface."""
    out = Path(out)
    if (out / "train_state").exists() and not resume:
        raise WamCheckpointError(f"{out}/train_state exists: pass --resume to continue it, or choose a new --out")
    t_start, cpu_start = time.time(), time.process_time()
    train_eps, held_eps, pre, post, held = _read_tables(demos, pretrain, opts, progress)
    wam = _new_wam(opts, post)
    cfg = wam.cfg
    phase, start, reports, timings, opt_state = _starting_point(out, wam, opts, resume, t_start)
    base_wall, base_cpu = timings.get("total_s", 0.0), timings.get("cpu_s", 0.0)

    def stamp():  # totals over every invocation up to the last checkpoint (a resumed run adds to the killed one's)
        timings["total_s"] = base_wall + time.time() - t_start
        timings["cpu_s"] = base_cpu + time.process_time() - cpu_start  # all threads' CPU time

    def checkpoint(opt, ph: str, step: int) -> None:
        stamp()
        save_state(out, wam, opt, ph, step, opts, reports, timings)

    texts = {id(t): tokenize(t.instruction, cfg.text_vocab, cfg.text_len) for t in (pre, post, held)}
    latents: dict[int, torch.Tensor] = {}
    for ph in PHASES[PHASES.index(phase):] if phase in PHASES else ():
        t0 = time.time()
        with_actions = ph == "posttrain" and not cfg.action_free
        if ph != "vae" and not latents:  # the VAE is frozen from here on
            latents = {id(t): encode_table(wam, t) for t in (pre, post, held)}
        table = pre if ph in ("vae", "pretrain") else post
        _train_phase(wam, ph, start, opt_state, table, latents.get(id(table)), texts[id(table)], opts, with_actions,
                     progress, checkpoint)
        timings[f"{ph}_s"] = timings.get(f"{ph}_s", 0.0) + time.time() - t0
        if ph == "vae":
            set_latent_scale(wam, pre)
        else:
            latents = latents or {id(t): encode_table(wam, t) for t in (pre, post, held)}
            reports[ph] = evaluate(wam, held, latents[id(held)], opts, with_actions, cfg.num_steps)
        nxt = PHASES.index(ph) + 1
        checkpoint(None, PHASES[nxt] if nxt < len(PHASES) else "done", 0)
        start, opt_state = 0, None

    stamp()
    report = _final_report(cfg, opts, reports, timings, demos, pretrain, (pre, post, held), (train_eps, held_eps))
    report["wam_hash"] = save_wam(out, wam, sum(opts.steps(p) for p in PHASES), extra={"report": report})
    write_json(out / "report.json", report)
    return report


def _read_tables(demos, pretrain, opts: TrainOptions, progress: bool):
    """-> (train episodes, held-out episodes, pretraining frames, post-training frames, held-out frames); without
    held-out episodes the held-out table is the post-training one, without a corpus the pretraining one too."""
    train_eps, held_eps = split_episodes(demos, opts.holdout, opts.seed)
    post = load_frames(demos, opts.future_offset, train_eps, opts.max_frames, "reading demonstrations", progress)
    held = load_frames(demos, opts.future_offset, held_eps, None, "reading held-out episodes", progress) \
        if held_eps else post
    pre = post if pretrain is None else load_frames(pretrain, opts.future_offset, None, opts.max_frames,
                                                     "reading pretraining corpus", progress)
    return train_eps, held_eps, pre, post, held


def _starting_point(out: Path, wam: TinyWAM, opts: TrainOptions, resume: bool, t_start: float):
    """-> (phase, step, reports, timings, optimizer state) to go on from: OUT/train_state's with `resume` (its
    weights loaded into `wam`), else the start of the VAE phase; `read_s` counts the reading up to here."""
    if not (resume and (out / "train_state" / "state.json").exists()):
        return "vae", 0, {}, {"read_s": time.time() - t_start}, None
    meta = load_state(out, wam, opts)
    phase, start, reports, timings = meta["phase"], meta["step"], meta["reports"], meta["timings"]
    timings["read_s"] = timings.get("read_s", 0.0) + time.time() - t_start
    print(f"resuming at phase {phase}, step {start}")
    return phase, start, reports, timings, meta["opt_state"]


def _new_wam(opts: TrainOptions, post: FrameTable) -> TinyWAM:
    """The initial WAM for the frames of `post`, with their state and action statistics."""
    cfg = make_wam_config(opts.size, num_views=post.images.shape[1], image_size=post.images.shape[2],
                          state_dim=post.state.shape[1], action_dim=post.action.shape[1], traj_len=opts.traj_len,
                          future_offset=opts.future_offset, action_free=opts.action_free)
    with torch.random.fork_rng():  # initial weights from the seed alone, the caller's RNG untouched
        torch.manual_seed(opts.seed)
        wam = TinyWAM(cfg)
    wam.set_stats(post.state.mean(0), post.state.std(0), post.action.mean(0), post.action.std(0))
    return wam


def _train_phase(wam: TinyWAM, ph: str, start: int, opt_state: dict | None, table: FrameTable, latents, text,
                 opts: TrainOptions, with_actions: bool, progress: bool, checkpoint) -> None:
    """Steps `start`.. of phase `ph` on `table`, the optimizer resumed from `opt_state` if given;
    `checkpoint(opt, ph, step)` every `save_every` steps before the last."""
    total = opts.steps(ph)
    opt = make_optimizer(wam, ph, opts)
    if opt_state is not None:
        opt.load_state_dict(opt_state)
    wam.train()
    bar = tqdm(range(start, total), desc=f"train-wam {ph}", disable=not progress, initial=start, total=total,
               mininterval=1.0)
    ema = None
    for step in bar:
        loss, logs = _phase_step(wam, opt, ph, step, total, table, latents, text, opts, with_actions)
        ema = loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
        bar.set_postfix(loss=f"{ema:.4f}", **{k: f"{v:.4f}" for k, v in logs.items()})
        if (step + 1) % opts.save_every == 0 and step + 1 < total:
            checkpoint(opt, ph, step + 1)
    bar.close()
    wam.eval()


def _final_report(cfg, opts: TrainOptions, reports: dict, timings: dict, demos, pretrain, tables, episodes) -> dict:
    """report.json: the held-out reports, timings, options, and what was trained on (`tables` = (pre, post, held)
    frames, `episodes` = (train, held-out) episode indices)."""
    (pre, post, held), (train_eps, held_eps) = tables, episodes
    return {"held_out": reports, "timings": timings, "options": asdict(opts),
            "frames": {"pretrain": len(pre), "posttrain": len(post), "held_out": len(held)},
            "episodes": {"train": train_eps, "held_out": held_eps},  # no held-out: the report is on train frames
            "datasets": {"posttrain": getattr(demos, "fingerprint", None),
                         "pretrain": getattr(pretrain, "fingerprint", None) if pretrain is not None else None},
            "shapes": {"latent": [cfg.num_tokens, cfg.token_dim],
                       "trajectory": None if cfg.action_free else [cfg.traj_len, cfg.action_dim]}}


def options_of(job) -> TrainOptions:
    """The VAE WAM's options from a `train-wam` run (train/wam_command.py's WamRun, its kind defaults resolved): the
    three phases' steps (the defaults, or their shares of --steps; a phase's own flag wins) and the shared options."""
    d = TrainOptions()
    steps = {ph: d.steps(ph) for ph in PHASES}
    if job.steps is not None:
        total = sum(steps.values())
        steps = {ph: max(1, round(job.steps * s / total)) for ph, s in steps.items()}
    for ph in PHASES:
        if getattr(job, f"{ph}_steps") is not None:
            steps[ph] = getattr(job, f"{ph}_steps")
    return TrainOptions(**{f"{ph}_steps": s for ph, s in steps.items()}, batch=job.batch_size, lr=job.lr,
                        size=job.size, action_free=job.action_free, traj_len=job.traj_len,
                        future_offset=job.future_offset, holdout=job.holdout, max_frames=job.max_frames,
                        save_every=job.save_every, seed=job.seed)


def run_vae(job) -> int:
    """`train-wam --kind vae` (`job`: a resolved WamRun)."""
    from worldpilot.data.reader import LeRobotDataset

    if job.threads:
        torch.set_num_threads(job.threads)
    opts = options_of(job)
    demos = LeRobotDataset(job.data, key_map=job.key_map)
    pretrain = LeRobotDataset(job.pretrain_data, key_map=job.key_map) if job.pretrain_data else None
    report = train_wam(demos, job.out, pretrain, opts, resume=job.resume, progress=not job.no_progress)
    post = report["held_out"]["posttrain"]
    print(f"WAM written to {job.out} (hash {report['wam_hash'][:12]}, {report['timings']['total_s']:.0f} s)")
    print(f"held-out: future-latent mse {post['latent_mse_step5']:.4f} (copy-current {post['latent_mse_copy_current']:.4f})"
          + (f", trajectory mse {post['traj_mse']:.4f} (mean action {post['traj_mse_mean_action']:.4f})"
             if "traj_mse" in post else "") + f", VAE PSNR {post['vae_psnr_db']:.1f} dB")
    return 0

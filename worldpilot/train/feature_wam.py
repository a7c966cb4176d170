"""`worldpilot train-wam --kind feature`: post-train the feature-space WAM on demonstrations (feature_wam.py).

Two parts, both on one frozen pretrained encoder (`--encoder`; by default the shipped WAM encoder, pretrained
under the corpus's camera / light / background randomization):

1. the action model: a World Pilot `baseline` policy trained by `worldpilot train` with the policy's recipe
   (the kicked demonstrations, `--lead-weight` on the executed actions, EMA), in WAM/action (resumable: a killed
   run continues where it stopped);
2. the world predictor: the encoder's world tokens `--future-offset` frames ahead from the current ones, the
   instruction and the state, MSE in the standardized token space, on the frozen encoder's feature cache
   (seconds a hundred steps; deterministic from the seed, so it is simply redone after a crash).

Then WAM/model.safetensors + wam.json (kind "feature") and WAM/report.json: the world predictor's held-out error
against copying the present, and the trajectory's error on the training frames (in-sample) and, with
`--eval-data`, on another dataset's frames (held out), each against the mean action chunk.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from worldpilot.data.normalize import ACTION_KEY
from worldpilot.errors import UserError
from worldpilot.fileio import write_json
from worldpilot.train.schedule import warmup_cosine_lr
from worldpilot.wam.feature_wam import (
    FeatureWAM,
    FeatureWamConfig,
    InverseDynamics,
    WorldPredictor,
    pooled_text,
    save_feature_wam,
    world_tokens,
)
from worldpilot.wam.precompute import CROSS_FIT, fold_dir

PRETRAINED_WAM_ENCODER = Path(__file__).resolve().parents[1] / "pretrained" / "tabletop_wam_encoder"


def train_action_model(job, encoder: Path, out: Path) -> Path:
    """Part 1: `worldpilot train --preset baseline` into out/action; -> its checkpoint directory."""
    from worldpilot.train.trainer import ModelOptions, TrainConfig, TrainRun, train

    run, f = out / "action", job.feature
    steps = 0 if f.trajectory == "inverse" else f.action_steps  # inverse: the checkpoint only lends its encoder
    optim = TrainConfig(steps=steps, batch_size=job.batch_size, lr=job.lr, seed=job.seed,
                        save_every=max(50, steps // 10))
    model = ModelOptions(encoder=str(encoder), lead_weight=f.lead_weight, lead_steps=f.lead_steps,
                         action_horizon=job.traj_len)
    train(TrainRun(data=job.data, extra_data=f.extra_data, out=str(run), key_map=job.key_map, preset="baseline",
                   feature_cache=str(out / "features"), model=model, optim=optim,
                   resume=(run / "state" / "state.json").exists(), device="cpu", threads=job.threads,
                   no_progress=job.no_progress))
    return run / "checkpoint"


def episode_split(ds, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame positions of the training and the held-out episodes (a seeded `holdout` share of the episodes)."""
    n_ep = len(ds.episodes)
    rng = np.random.default_rng([seed, 17])
    held = set(rng.permutation(n_ep)[:max(1, round(holdout * n_ep))].tolist()) if n_ep > 1 and holdout > 0 else set()
    train, val = [], []
    for j, ep in enumerate(ds.episodes):
        (val if j in held else train).append(np.arange(ep["from"], ep["to"]))
    return np.concatenate(train), (np.concatenate(val) if val else np.zeros(0, np.int64))


def mean_chunk(ds, horizon: int) -> np.ndarray:
    """(K, A) the mean expert chunk over every frame (raw units; the last action repeated past an episode's end)."""
    return chunk_targets(ds, np.arange(len(ds)), horizon).mean(0).astype(np.float32)


def chunk_targets(ds, pos: np.ndarray, horizon: int) -> np.ndarray:
    """(N, K, A) raw expert chunks at frame positions `pos` (the last action repeated past an episode's end)."""
    acts = np.asarray(ds._actions)
    return np.stack([acts[np.minimum(pos + k, ds._ep_end[pos])] for k in range(horizon)], axis=1)


def _set_token_stats(wam: FeatureWAM, tokens: torch.Tensor) -> None:
    """The world tokens' per-(token, channel) mean and std from `tokens` (N, Nz, Cz), into the WAM's buffers."""
    std = tokens.std(0)
    wam.z_mean.copy_(tokens.mean(0))
    wam.z_std.copy_(torch.where(std < 1e-3, torch.ones_like(std), std))  # a constant channel (the padding) passes


def train_world(wam: FeatureWAM, ds, feats, job, progress: bool) -> dict:
    """Part 2, in place on `wam.world` (+ its token statistics); -> the held-out report."""
    cfg, f = wam.cfg, job.feature
    tokens = world_tokens(feats, cfg.pool)  # (N, Nz, Cz) raw
    train_pos, val_pos = episode_split(ds, job.holdout, job.seed)
    _set_token_stats(wam, tokens[torch.from_numpy(train_pos)])
    z = wam.standardize(tokens)
    future = torch.from_numpy(ds.future_frame_index(np.arange(len(ds)), cfg.future_offset))
    text = pooled_text(feats)  # (N, dt)
    state = (wam.normalize_state(torch.from_numpy(np.asarray(ds._state, np.float32))) if cfg.state_dim else None)

    def loss_at(step: int) -> torch.Tensor:
        rng = np.random.default_rng([job.seed, step, 23])
        idx = torch.from_numpy(train_pos[rng.integers(0, len(train_pos), f.world_batch)])
        pred = wam.world(z[idx], text[idx], None if state is None else state[idx])
        return (pred - z[future[idx]]).pow(2).mean()

    _minimize(wam.world, loss_at, f.world_steps, f.world_lr, 1e-4, 50, 0.05, job.seed, "world predictor", progress)
    out = {"train_frames": int(len(train_pos)), "held_out_frames": int(len(val_pos))}
    if len(val_pos):
        idx = torch.from_numpy(val_pos)
        with torch.no_grad():
            pred = wam.world(z[idx], text[idx], None if state is None else state[idx])
        target = z[future[idx]]
        out["latent_mse"] = round(float((pred - target).pow(2).mean()), 4)
        out["latent_mse_copy_current"] = round(float((z[idx] - target).pow(2).mean()), 4)
        out["geometry_token_mse"] = round(float((pred[:, -1] - target[:, -1]).pow(2).mean()), 4)
        out["geometry_token_mse_copy_current"] = round(float((z[idx][:, -1] - target[:, -1]).pow(2).mean()), 4)
    return out


class _Frames:
    """One dataset's world-model inputs on the frozen encoder's feature cache: standardized tokens, pooled text,
    normalized state, the future frame of each frame, its training positions (and, with actions, its normalized
    chunks)."""

    def __init__(self, wam: FeatureWAM, ds, feats, job, with_actions: bool):
        cfg = wam.cfg
        self.tokens = world_tokens(feats, cfg.pool)
        self.text = pooled_text(feats)
        self.state = (wam.normalize_state(torch.from_numpy(np.asarray(ds._state, np.float32))) if cfg.state_dim
                      else None)
        self.future = torch.from_numpy(ds.future_frame_index(np.arange(len(ds)), cfg.future_offset))
        self.train_pos, self.val_pos = episode_split(ds, job.holdout, job.seed)
        self.actions = None
        if with_actions:
            raw = chunk_targets(ds, np.arange(len(ds)), cfg.traj_len).astype(np.float32)
            self.actions = torch.from_numpy(wam.normalizer.normalize(ACTION_KEY, raw).astype(np.float32))

    def batch(self, z: torch.Tensor, idx: torch.Tensor):
        return z[idx], self.text[idx], None if self.state is None else self.state[idx], z[self.future[idx]]


def train_joint(wam: FeatureWAM, sets: list, job, progress: bool) -> dict:
    """trajectory "inverse", in place, in two stages. 1: the world predictor (MSE to the encoder's tokens
    `future_offset` ahead) on frames of every dataset in `sets`, the action-free corpus too, each its share of the
    batch. 2: its predictions for the frames with actions, cached, and the inverse dynamics trained on them (MSE of
    the normalized chunk, the first `lead_steps` actions weighted `lead_weight`): it learns from the future the
    predictor will hand it at run time, not the true one. -> the held-out report."""
    _set_token_stats(wam, torch.cat([s.tokens[torch.from_numpy(s.train_pos)] for s in sets]))
    zs = [wam.standardize(s.tokens) for s in sets]
    _fit_world(wam, sets, zs, job, progress)
    acted = [j for j, s in enumerate(sets) if s.actions is not None]
    preds = {j: _predicted(wam, sets[j], zs[j]) for j in acted}
    _fit_inverse(wam, sets, zs, preds, job, progress)
    return _joint_report(wam, sets, zs, preds)


def _minimize(module: torch.nn.Module, loss_at, steps: int, lr: float, weight_decay: float, warmup: int,
              floor: float, seed: int, desc: str, progress: bool) -> None:
    """AdamW on `module` for `steps` steps of warmup-cosine learning rate; `loss_at(step)` gives each step's loss.
    `seed` seeds torch (the noise a loss draws); the module is left in eval mode."""
    opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=weight_decay)
    torch.manual_seed(seed)
    module.train()
    bar = tqdm(range(steps), desc=desc, unit="step", disable=not progress, mininterval=2.0)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = warmup_cosine_lr(step, steps, lr, warmup, floor)
        loss = loss_at(step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
    module.eval()


def _fit_world(wam: FeatureWAM, sets: list, zs: list, job, progress: bool) -> None:
    f = job.feature

    def loss_at(step: int) -> torch.Tensor:
        rng = np.random.default_rng([job.seed, step, 29])
        loss = 0.0
        for j, s in enumerate(sets):  # every dataset its share of the batch
            idx = torch.from_numpy(s.train_pos[rng.integers(0, len(s.train_pos), max(1, f.world_batch // len(sets)))])
            z, text, state, target = s.batch(zs[j], idx)
            loss = loss + (wam.world(z, text, state) - target).pow(2).mean() / len(sets)
        return loss

    _minimize(wam.world, loss_at, f.world_steps, f.world_lr, 1e-4, 50, 0.05, job.seed, "world predictor", progress)


@torch.no_grad()
def _predicted(wam: FeatureWAM, s, z: torch.Tensor, batch: int = 512) -> torch.Tensor:
    """The world predictor's Z for every frame of `s` (standardized tokens)."""
    out = []
    for i in range(0, len(z), batch):
        idx = torch.arange(i, min(i + batch, len(z)))
        zn, text, state, _ = s.batch(z, idx)
        out.append(wam.world(zn, text, state))
    return torch.cat(out)


def _fit_inverse(wam: FeatureWAM, sets: list, zs: list, preds: dict, job, progress: bool) -> None:
    cfg, f = wam.cfg, job.feature
    lw = torch.ones(cfg.traj_len)
    lw[:f.lead_steps] = f.lead_weight
    lw = (lw / lw.mean())[None, :, None]

    def loss_at(step: int) -> torch.Tensor:
        rng = np.random.default_rng([job.seed, step, 31])
        loss = 0.0
        for j in preds:
            s = sets[j]
            idx = torch.from_numpy(s.train_pos[rng.integers(0, len(s.train_pos), max(1, f.inverse_batch // len(preds)))])
            z, text, state, _ = s.batch(zs[j], idx)
            fut = preds[j][idx]
            if f.inverse_noise:  # the run-time future is off by the predictor's held-out error, not its in-sample one
                z = z + f.inverse_noise * torch.randn_like(z)
                fut = fut + f.inverse_noise * torch.randn_like(fut)
            pred = wam.inverse(z, fut, text, state)
            loss = loss + ((pred - s.actions[idx]).pow(2) * lw).mean() / len(preds)
        return loss

    _minimize(wam.inverse, loss_at, f.inverse_steps, f.inverse_lr, 1e-2, 100, 0.02, job.seed + 1, "inverse dynamics",
              progress)


def episode_folds(n_episodes: int, folds: int, seed: int) -> np.ndarray:
    """(n_episodes,) the fold of each episode (its position in the dataset): a seeded permutation dealt in turn."""
    order = np.random.default_rng([seed, 41]).permutation(n_episodes)
    fold = np.empty(n_episodes, np.int64)
    fold[order] = np.arange(n_episodes) % folds
    return fold


def train_cross_fit(wam: FeatureWAM, sets: list, ds, job, out: Path, progress: bool) -> dict:
    """--cross-fit K: K more WAMs like `wam`, fold k's trained on every demonstration episode but those of fold k
    (the action-free corpus whole), into out/cross_fit/fold_<k>, then out/cross_fit.json. `precompute` computes each
    demonstration's priors with the fold WAM that never saw it, so the policy trains on priors as good as the ones
    it gets online (a WAM's priors on its own training frames are in-sample, better than it is). They share the
    WAM's encoder and token statistics; a finished fold is kept on a rerun. -> the report: per fold the chunk MSE
    (normalized) on its left-out frames, from the fold WAM (out of sample) and from `wam` (in sample)."""
    k_folds, s0 = job.feature.cross_fit, sets[0]
    fold_of = episode_folds(len(ds.episodes), k_folds, job.seed)
    pos_fold = np.empty(len(ds), np.int64)
    for j, ep in enumerate(ds.episodes):
        pos_fold[ep["from"]:ep["to"]] = fold_of[j]
    zs = [wam.standardize(s.tokens) for s in sets]
    text_width = wam.policy_cfg.backbone.text_width
    folds, report = [], []
    for k in range(k_folds):
        where = fold_dir(out, k)
        left_out = np.flatnonzero(pos_fold == k)
        if (where / "wam.json").is_file():  # finished in an earlier run
            from worldpilot.wam.tiny_wam import load_wam
            fold = load_wam(where)
        else:
            fold = copy.deepcopy(wam)
            torch.manual_seed(job.seed + 7919 * (k + 1))
            fold.world = WorldPredictor(fold.cfg, text_width)
            fold.inverse = InverseDynamics(fold.cfg, text_width)
            mine = copy.copy(s0)
            mine.train_pos = s0.train_pos[pos_fold[s0.train_pos] != k]
            fold_sets = [mine, *sets[1:]]
            _fit_world(fold, fold_sets, zs, job, progress)
            _fit_inverse(fold, fold_sets, zs, {0: _predicted(fold, mine, zs[0])}, job, progress)
            fold.eval().requires_grad_(False)
            save_feature_wam(where, fold, 0, {"cross_fit": {"fold": k, "folds": k_folds}})
        folds.append(fold)
        report.append({"fold": k, "episodes": int((fold_of == k).sum()), "frames": int(len(left_out)),
                       **_fold_errors(wam, fold, s0, zs[0], left_out)})
    write_json(out / CROSS_FIT, {
        "folds": k_folds, "seed": int(job.seed), "dataset_fingerprint": ds.fingerprint,
        "fold_episodes": [[int(ds.episodes[j]["episode_index"]) for j in np.flatnonzero(fold_of == k)]
                          for k in range(k_folds)],
        "fold_hashes": [f.hash for f in folds], "report": report})
    return {"folds": report}


@torch.no_grad()
def _fold_errors(wam: FeatureWAM, fold: FeatureWAM, s, z: torch.Tensor, pos: np.ndarray, cap: int = 4096) -> dict:
    """The normalized chunk MSE on frames `pos` of `s` from `fold` (which left them out) and from `wam` (which
    trained on them)."""
    idx = torch.from_numpy(pos[np.linspace(0, len(pos) - 1, min(cap, len(pos))).astype(np.int64)])
    zn, text, state, _ = s.batch(z, idx)
    a = s.actions[idx]
    out = {}
    for name, m in (("chunk_mse_out_of_fold", fold), ("chunk_mse_in_sample", wam)):
        out[name] = round(float((m.inverse(zn, m.world(zn, text, state), text, state) - a).pow(2).mean()), 4)
    return out


@torch.no_grad()
def _joint_report(wam: FeatureWAM, sets: list, zs: list, preds: dict) -> dict:
    """Held-out figures of the first dataset (the demonstrations): the world tokens' MSE against copying the
    present, and the chunk's MSE (normalized units) from the predicted future and from the true one."""
    s, z = sets[0], zs[0]
    out = {"train_frames": int(sum(len(x.train_pos) for x in sets)), "held_out_frames": int(len(s.val_pos)),
           "datasets": len(sets), "with_actions": int(sum(x.actions is not None for x in sets))}
    if not len(s.val_pos):
        return out
    idx = torch.from_numpy(s.val_pos)
    zn, text, state, target = s.batch(z, idx)
    pred = preds[0][idx] if 0 in preds else wam.world(zn, text, state)
    out["latent_mse"] = round(float((pred - target).pow(2).mean()), 4)
    out["latent_mse_copy_current"] = round(float((zn - target).pow(2).mean()), 4)
    if s.actions is not None:
        a = s.actions[idx]
        out["chunk_mse_normalized"] = round(float((wam.inverse(zn, pred, text, state) - a).pow(2).mean()), 4)
        out["chunk_mse_normalized_true_future"] = round(float((wam.inverse(zn, target, text, state) - a)
                                                              .pow(2).mean()), 4)
        out["chunk_mse_normalized_zero"] = round(float(a.pow(2).mean()), 4)
    return out


@torch.no_grad()
def trajectory_errors(wam, ds, max_frames: int = 512, seed: int = 0, batch: int = 64) -> dict:
    """The WAM's trajectory against the dataset's recorded chunk, on up to `max_frames` seeded frames (raw units,
    steps past an episode's end masked): MSE over the chunk, over its first 2 actions, and the mean-chunk
    baseline's MSE on the same frames."""
    from worldpilot.wam.source import samples_to_observation

    rng = np.random.default_rng([seed, 5])
    pos = np.sort(rng.choice(len(ds), size=min(max_frames, len(ds)), replace=False))
    k = wam.cfg.traj_len
    base = torch.from_numpy(mean_chunk(ds, k))
    sq, sq2, sq_base, n, n2 = 0.0, 0.0, 0.0, 0.0, 0.0
    for j in range(0, len(pos), batch):
        samples = [ds[int(i)] for i in pos[j:j + batch]]
        traj = wam.predict(samples_to_observation(samples)).trajectory.float()  # (B, Tw, Aw)
        target = torch.from_numpy(np.stack([s["actions"] for s in samples])).float()
        mask = torch.from_numpy(np.stack([s["action_mask"] for s in samples])).float()
        kk = min(k, target.shape[1])
        m = mask[:, :kk, None]
        sq += float(((traj[:, :kk] - target[:, :kk]) ** 2 * m).sum())
        sq_base += float(((base[None, :kk] - target[:, :kk]) ** 2 * m).sum())
        n += float(m.sum()) * target.shape[-1]
        sq2 += float(((traj[:, :2] - target[:, :2]) ** 2 * m[:, :2]).sum())
        n2 += float(m[:, :2].sum()) * target.shape[-1]
    return {"frames": int(len(pos)), "traj_mse": round(sq / max(n, 1), 5), "traj_mse_first2": round(sq2 / max(n2, 1), 5),
            "traj_mse_mean_chunk": round(sq_base / max(n, 1), 5)}


def _joint_sets(wam: FeatureWAM, ds, feats, job, out: Path) -> list:
    """The joint training's datasets: --data first (the report's held-out frames), then --extra-data (with actions),
    then --pretrain-data (action-free: its actions, if it has any, are never read)."""
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.train.loader import shared_encode_frames

    sets = [_Frames(wam, ds, feats, job, with_actions=True)]
    enc = wam.policy.backbone.encoder
    more = [(d, True) for d in job.feature.extra_data] + ([(job.pretrain_data, False)] if job.pretrain_data else [])
    for path, with_actions in more:
        other = LeRobotDataset(path, action_horizon=job.traj_len, key_map=job.key_map)
        if with_actions and other.action_dim != ds.action_dim:
            raise UserError(f"train-wam --extra-data {path}: expected action width {ds.action_dim} (as --data), "
                             f"found {other.action_dim}")
        f = shared_encode_frames(enc, other, out / "features", progress=not job.no_progress)
        sets.append(_Frames(wam, other, f, job, with_actions))
    return sets


def run_feature(job) -> int:
    """`train-wam --kind feature` (`job`: a resolved WamRun, train/wam_command.py)."""
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.model.checkpoint import load_policy
    from worldpilot.train.loader import shared_encode_frames

    if job.threads:
        torch.set_num_threads(job.threads)
    out = Path(job.out)
    encoder = Path(job.feature.encoder or PRETRAINED_WAM_ENCODER)
    if not (encoder / "encoder.json").is_file():
        raise UserError(f"train-wam --encoder {encoder}: expected a pretrained encoder directory with "
                         "encoder.json (`worldpilot pretrain-encoder`, or `make pretrained-wam-encoder`)")
    t0 = time.time()
    ckpt = train_action_model(job, encoder, out)
    policy, meta, normalizer = load_policy(ckpt)
    ds = LeRobotDataset(job.data, action_horizon=job.traj_len, key_map=job.key_map)
    cfg = FeatureWamConfig(num_views=len(ds.camera_keys), image_size=int(ds[0]["images"].shape[1]),
                           state_dim=ds.state_dim, action_dim=ds.action_dim, traj_len=job.traj_len,
                           future_offset=job.future_offset, grid=policy.backbone.encoder.grid,
                           feature_channels=policy.backbone.encoder.out_channels,
                           traj_sampling=job.feature.traj_sampling, trajectory=job.feature.trajectory)
    wam = FeatureWAM(cfg, policy.cfg, normalizer)
    wam.policy.load_state_dict(policy.state_dict())
    wam.mean_chunk.copy_(torch.from_numpy(mean_chunk(ds, cfg.traj_len)))
    t1 = time.time()
    feats = shared_encode_frames(wam.policy.backbone.encoder, ds, out / "features", progress=not job.no_progress)
    if cfg.trajectory == "inverse":
        sets = _joint_sets(wam, ds, feats, job, out)
        if job.resume and (out / "wam.json").is_file():  # the WAM is finished: only the missing folds are trained
            return _resume_cross_fit(out, sets, ds, job)
        world = train_joint(wam, sets, job, progress=not job.no_progress)
    else:
        world = train_world(wam, ds, feats, job, progress=not job.no_progress)
    wam.eval().requires_grad_(False)
    report = {"kind": "feature", "world_held_out": world,
              "trajectory_in_sample": trajectory_errors(wam, ds, seed=job.seed),
              "action_model": {"checkpoint": str(ckpt), "step": meta.step},
              "timings": {"action_model_s": round(t1 - t0, 1), "world_s": round(time.time() - t1, 1)}}
    if job.feature.eval_data:
        held = LeRobotDataset(job.feature.eval_data, action_horizon=job.traj_len, key_map=job.key_map)
        report["trajectory_held_out"] = {"data": str(job.feature.eval_data), **trajectory_errors(wam, held, seed=job.seed)}
    dtype = torch.float16 if job.feature.store_dtype == "float16" else torch.float32
    digest = save_feature_wam(out, wam, meta.step, {"report": report, "encoder": str(encoder)}, dtype)
    report["wam_hash"] = digest
    write_json(out / "report.json", report)
    if job.feature.cross_fit:
        report["cross_fit"] = train_cross_fit(wam, sets, ds, job, out, progress=not job.no_progress)
        write_json(out / "report.json", report)
    print(f"feature WAM written to {out} (hash {digest[:12]}); {json.dumps(report, indent=None)}")
    return 0


def _resume_cross_fit(out: Path, sets: list, ds, job) -> int:
    """train-wam --resume on a finished WAM: its folds (--cross-fit) trained where missing, the report updated."""
    from worldpilot.wam.tiny_wam import load_wam

    if not job.feature.cross_fit:
        print(f"feature WAM {out} is finished (wam.json); nothing to resume (--cross-fit 0)")
        return 0
    wam = load_wam(out)
    if wam.cfg.trajectory != "inverse":
        raise UserError(f"train-wam --resume --cross-fit: {out} holds a WAM with trajectory "
                         f"{wam.cfg.trajectory!r}; cross-fitting needs --trajectory inverse")
    path = out / "report.json"
    report = json.loads(path.read_text()) if path.is_file() else {}
    report["cross_fit"] = train_cross_fit(wam, sets, ds, job, out, progress=not job.no_progress)
    write_json(path, report)
    print(f"cross-fit folds of {out}: {json.dumps(report['cross_fit'])}")
    return 0


def _export_one(src: Path, dst: Path, encoder_ref: str | None) -> str:
    """The feature WAM of `src` written to `dst` in float16 (its step and extra kept); -> the hash."""
    from worldpilot.wam.tiny_wam import load_wam

    meta = json.loads((src / "wam.json").read_text())
    return save_feature_wam(dst, load_wam(src), meta.get("step", 0), meta.get("extra", {}), torch.float16,
                            encoder_ref)


def export_wam(src: str | Path, dst: str | Path, encoder_ref: str | None = None) -> str:
    """The feature WAM of `src` written to `dst` in float16 (the shipped form), its encoder read from the shipped
    encoder directory `encoder_ref` instead of stored twice, its cross-fit folds along; -> the hash."""
    src, dst = Path(src), Path(dst)
    digest = _export_one(src, dst, encoder_ref)
    if (src / CROSS_FIT).is_file():
        export_cross_fit(src, dst, encoder_ref)
    return digest


def export_cross_fit(src: str | Path, dst: str | Path, encoder_ref: str | None = None) -> list[str]:
    """The fold WAMs of `src` (train-wam --cross-fit) written beside the WAM in `dst` (float16, as export_wam), and
    its cross_fit.json with their new hashes; the WAM in `dst` itself is left as it is (a shipped WAM keeps its
    hash, which caches record). -> the fold hashes."""
    src, dst = Path(src), Path(dst)
    record = json.loads((src / CROSS_FIT).read_text())
    hashes = [_export_one(fold_dir(src, k), fold_dir(dst, k), encoder_ref) for k in range(record["folds"])]
    write_json(dst / CROSS_FIT, {**record, "fold_hashes": hashes})
    return hashes

"""Pretrain the tiny backbone's image-language encoder on the grounding set (`worldpilot pretrain-encoder`).

The paper's VLA starts from a pretrained VLM that already knows which pixels "the red block" names. The
embedded analogue: the FiLM CNN + instruction encoder learns, from ~60,000 cheap labelled scenes (see
`sim/grounding.py`), to score every grid cell of each view as the instruction's target and goal. Every
preset (baseline, full, ...) then starts from the same encoder, so the comparison stays fair. Without this
step, 490 demonstrations hold 490 scenes, too few to learn which of four look-alike objects the words name.

    ENC/grounding/          the grounding set (made first; resumable shard by shard)
    ENC/encoder.safetensors the encoder's weights;  ENC/encoder.json {format, backbone, step, metrics, files}
    ENC/state/              what a killed run resumes from (weights, AdamW moments, step)

Loss: cross-entropy between each (view, target|goal) softmax over the G*G cells + "not in view" and the
label's pixel share per cell, the same on the fine F*F map (F = image_size / 2; its soft arg-max, the
`keypoints`, then lands on the object's centroid), plus the squared error of the geometry head (offsets of target and goal from the
fingertips in dm, grasp yaw as sin/cos 4θ); goal terms are skipped for tasks without a goal. By default the
geometry heads also read the raw proprio state (`--no-hand-state` turns it off), so a policy that uses this
encoder must pass `Observation.proprio` (the trainer, the feature cache and `Policy` do).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from worldpilot.config import BackboneConfig
from worldpilot.errors import UserError
from worldpilot.fileio import matches_sha256, read_format_json, write_json
from worldpilot.model.backbone import GroundedEncoder, soft_argmax
from worldpilot.model.checkpoint import CheckpointError, save_tensors
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.train.schedule import warmup_cosine_lr
from worldpilot.train.state import load_state, read_state, save_state

FORMAT = "worldpilot-encoder/3"  # /2: the fine map and its keypoints; /3: the geometry heads read the hand state
WARMUP_STEPS = 100  # the learning rate rises linearly over these, then falls along a half cosine to 0
ENCODER_KEYS = ("image_size", "patch", "channels", "text_width", "text_vocab", "text_len", "num_views", "hand_state_dim")


def ground_loss(logits: torch.Tensor, heat: torch.Tensor, has_goal: torch.Tensor) -> torch.Tensor:
    """logits (B, V, 2, N + 1), heat (B, V, 2, N) pixel counts, has_goal (B,) bool -> scalar."""
    total = heat.sum(-1, keepdim=True)
    target = torch.cat([heat / total.clamp_min(1.0), (total == 0).to(heat.dtype)], dim=-1)  # (B, V, 2, N + 1)
    ce = -(target * F.log_softmax(logits.float(), dim=-1)).sum(-1)  # (B, V, 2)
    w = torch.ones_like(ce)
    w[:, :, 1] = has_goal[:, None].to(ce.dtype)
    return (ce * w).sum() / w.sum()


def geometry_loss(pred: torch.Tensor, label: torch.Tensor, has_goal: torch.Tensor) -> torch.Tensor:
    """pred, label (B, 14) = [target offset (3), goal offset (3), sin 4θ, cos 4θ, target (3), goal (3)]; the goal
    dims are masked without a goal."""
    w = torch.ones_like(label)
    w[:, 3:6] = w[:, 11:14] = has_goal[:, None].to(w.dtype)
    return ((pred.float() - label) ** 2 * w).sum() / w.sum()


def ground_hits(logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    """(B, V, 2) bool: the arg-max cell shows the label (or "not in view" is right)."""
    best = logits.argmax(-1)  # (B, V, 2)
    padded = torch.cat([heat, torch.zeros_like(heat[..., :1])], dim=-1)
    on_label = torch.gather(padded, -1, best[..., None])[..., 0] > 0
    absent = heat.sum(-1) == 0
    return torch.where(best < heat.shape[-1], on_label, absent)


def encoder_config(cfg: BackboneConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg).items() if k in ENCODER_KEYS}


def save_encoder(directory: Path, enc: GroundedEncoder, step: int, metrics: dict, settings: dict | None = None) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    digest = save_tensors(directory / "encoder.safetensors", enc.state_dict())
    write_json(directory / "encoder.json", {"format": FORMAT, "backbone": encoder_config(enc.cfg), "step": step,
                                            "metrics": metrics, "settings": settings,
                                            "files": {"encoder.safetensors": digest}})


def export_encoder(src: str | Path, dst: str | Path) -> Path:
    """A trained encoder directory -> a copy for shipping (`make pretrained-encoder`), its floating-point tensors
    stored as float16 (3.7 MB instead of 7.4: checkpoints above 5 MB stay out of git). Loading casts them back
    to float32; measured on 350 fresh grounding scenes, the held-out figures are identical and the geometry moves
    by at most 0.01 cm. `metrics` stay those of the float32 weights."""
    sd, meta = load_encoder(src)
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    digest = save_tensors(dst / "encoder.safetensors",
                          {k: v.half() if v.is_floating_point() else v for k, v in sd.items()})
    write_json(dst / "encoder.json", {**meta, "stored_dtype": "float16", "files": {"encoder.safetensors": digest}})
    return dst


def _settings(args, cfg: BackboneConfig) -> dict:
    return {**({"suite": args.suite} if args.suite != "tabletop" else {}),
            **({"randomize": args.randomize} if args.randomize else {}),
            "scenes": args.scenes, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
            "geometry_weight": args.geometry_weight, "hand_state": args.hand_state,
            **({"init": _init_hash(args.init)} if getattr(args, "init", None) else {}),
            "backbone": encoder_config(cfg),
            # recorded so that an encoder made under the old multiplicative warm-up x cosine is neither taken
            # as finished nor resumed under this one
            "schedule": f"warmup_cosine_lr(warmup={WARMUP_STEPS}, min_ratio=0.0)"}


def _init_hash(directory: Path) -> str:
    """What --init records in the settings: the starting encoder's weight hash (a resume must start alike)."""
    try:
        return json.loads((Path(directory) / "encoder.json").read_text())["files"]["encoder.safetensors"]
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"pretrain-encoder --init {directory}: expected an encoder directory with encoder.json "
                         f"(from `worldpilot pretrain-encoder`), found none readable ({e})") from e


def load_encoder(directory: str | Path, cfg: BackboneConfig | None = None) -> tuple[dict, dict]:
    """(state_dict, encoder.json); checks the format, the hash and, given `cfg`, that the shapes agree."""
    directory = Path(directory)
    meta_path = directory / "encoder.json"
    meta = read_format_json(meta_path, FORMAT, CheckpointError,
                            f"make it with `worldpilot pretrain-encoder --out {directory}`")
    path = directory / "encoder.safetensors"
    if not matches_sha256(path, meta["files"]["encoder.safetensors"]):
        raise CheckpointError(f"{path}: missing or its sha256 differs from encoder.json; re-run pretrain-encoder")
    if cfg is not None:
        check_encoder_config(meta, cfg, meta_path)
    return load_file(path), meta


def load_grounded_encoder(directory: str | Path) -> GroundedEncoder:
    """The pretrained encoder of `directory`, built with the settings it was trained with, in eval mode."""
    sd, meta = load_encoder(directory)
    cfg = BackboneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["backbone"].items()})
    enc = GroundedEncoder(cfg)
    enc.load_state_dict(sd)
    return enc.eval()


def check_encoder_config(meta: dict, cfg: BackboneConfig, where: str | Path = "encoder.json") -> None:
    """The policy's backbone settings must be the ones the encoder (its `encoder.json`, `meta`) was trained with."""
    want = encoder_config(cfg)
    diff = {k: (meta["backbone"].get(k), v) for k, v in want.items() if meta["backbone"].get(k) != v}
    if diff:
        raise CheckpointError(f"{where}: the encoder was trained with other settings than the policy asks "
                              f"for: {diff} (encoder, policy)")


def held_out_split(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) scene indices: the last scenes of the set are held out (min(1000, n / 10)), half of them
    placed-hand scenes and half expert-episode frames (each shard holds the placed ones first)."""
    n = len(data["task"])
    n_val = min(1000, n // 10)
    traj = data["trajectory"]
    placed, frames = np.flatnonzero(~traj), np.flatnonzero(traj)
    k = min(n_val // 2, len(placed))
    val = np.sort(np.concatenate([placed[len(placed) - k:], frames[len(frames) - (n_val - k):]]))
    return np.setdiff1d(np.arange(n), val), val


@dataclass(frozen=True)
class EncoderRun:
    """One `worldpilot pretrain-encoder` run; its flags are derived from these fields (worldpilot/settings.py)."""

    out: Path = setting(None, "encoder directory (created, or resumed)", kind=Path, required=True)
    suite: str = setting("tabletop", "whose scenes: the tabletop's 7 tasks, Metaworld's MT10 (docs/metaworld.md) or "
                                     "LIBERO-Object's 10 (docs/libero.md)", choices=("tabletop", "metaworld", "libero"))
    scenes: int = setting(60000, "labelled scenes in the grounding set")
    randomize: str | None = setting(None, "tabletop only: render every grounding scene under collect's visual "
                                          "randomization (appearance: light and background; visual: those and the "
                                          "camera), for an encoder that reads randomized frames (the study's breadth "
                                          "controls, docs/study.md)", kind=str, choices=("appearance", "visual"))
    steps: int = setting(2500, "training steps (0: only make the grounding set)")
    init: Path | None = setting(None, "start from this encoder's weights (e.g. the shipped one, fine-tuned under "
                                      "--randomize) instead of a seeded random encoder; its hand-state statistics are "
                                      "kept", kind=Path, metavar="ENC")
    batch_size: int = setting(64)
    lr: float = setting(2e-3)
    seed: int = setting(0)
    geometry_weight: float = setting(1.0, "weight of the geometry loss (squared dm) against the grounding "
                                          "cross-entropies")
    image_size: int = setting(64)
    hand_state: bool = setting(True, "geometry from images and words only (by default the geometry heads also read "
                                     "the raw proprio state, which puts positions seen in the wrist view in the world "
                                     "frame)", flag="--no-hand-state", dest_off=True)
    workers: int = setting(2, "processes that render the grounding set")
    threads: int = setting(0, "torch CPU threads for training (0: torch's default)")
    save_every: int = setting(500, "steps between resumable saves")
    no_progress: bool = setting(False, "no progress bars")

    def __post_init__(self):
        if self.out is None:
            raise UserError("EncoderRun: out is required (--out DIR)")
        object.__setattr__(self, "out", Path(self.out))  # a str from Python works too
        if self.init is not None:
            object.__setattr__(self, "init", Path(self.init))


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, EncoderRun)


def _evaluate(enc: GroundedEncoder, val: dict, tasks: np.ndarray) -> dict:
    enc.eval()
    hits, geo, kps = [], [], []
    with torch.no_grad():
        for j in range(0, len(val["images"]), 250):
            out = enc(torch.from_numpy(val["images"][j:j + 250]), list(val["instruction"][j:j + 250]),
                      torch.from_numpy(val["state"][j:j + 250]) if enc.hand_dim else None)
            hits.append(ground_hits(out.ground, torch.from_numpy(val["heat"][j:j + 250].astype(np.float32))))
            geo.append(out.geometry)
            kps.append(out.keypoints)
    enc.train()
    # the fine map's soft arg-max against the label's centroid, in pixels of the full image, where the target shows
    fine = torch.from_numpy(val["fine"].astype(np.float32))  # (n, V, 2, F*F)
    centroid = soft_argmax(fine, enc.fine_xy)  # (n, V, 2, 3): [x, y in [-1, 1], pixels]
    kp_px = ((torch.cat(kps)[..., :2] - centroid[..., :2]).norm(dim=-1) * (enc.cfg.image_size - 2) / 2)[..., 0]
    shows = centroid[..., 0, 2] >= 4  # (n, V) the target shows with at least 4 pixels
    h = torch.cat(hits).float()
    goal = torch.from_numpy(val["has_goal"])
    err = (torch.cat(geo) - torch.from_numpy(val["geometry"])) * 10  # cm for the offsets
    target_cm = err[:, :3].norm(dim=1)
    position_cm = err[:, 8:11].norm(dim=1)  # where the target is (world frame), from the images alone
    near = torch.from_numpy(val["geometry"][:, :3]).norm(dim=1) < 1.0  # the hand within 10 cm of the target
    goal_cm = err[goal][:, 3:6].norm(dim=1)
    per_task = {t: round(h[torch.from_numpy(tasks == t)][:, 0, 0].mean().item(), 3) for t in sorted(set(tasks))}
    return {"agentview_target": round(h[:, 0, 0].mean().item(), 3),
            "agentview_goal": round(h[goal][:, 0, 1].mean().item(), 3) if goal.any() else None,
            "wrist_target": round(h[:, 1, 0].mean().item(), 3), "agentview_target_per_task": per_task,
            "target_offset_cm_median": round(target_cm.median().item(), 2),
            "target_offset_cm_p90": round(target_cm.quantile(0.9).item(), 2),
            "target_position_cm_median": round(position_cm.median().item(), 2),
            "target_position_cm_p90": round(position_cm.quantile(0.9).item(), 2),
            "target_offset_cm_median_within_10cm": round(target_cm[near].median().item(), 2) if near.any() else None,
            "target_keypoint_px_median": [round(kp_px[shows[:, i], i].median().item(), 2) if shows[:, i].any()
                                          else None for i in range(kp_px.shape[1])],
            "goal_offset_cm_median": round(goal_cm.median().item(), 2) if goal.any() else None,
            "held_out_scenes": len(tasks)}


def make_grounding(args, grid: int) -> None:
    """The grounding set in OUT/grounding, made (or finished) by `worldpilot grounding-set` in its own process: the
    scenes are the simulator's, and training reads them as data (it imports nothing from the simulator)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "worldpilot.cli", "grounding-set", "--out", str(args.out / "grounding"),
           "--suite", args.suite, "--scenes", str(args.scenes), "--seed", str(args.seed), "--image-size",
           str(args.image_size), "--label-grid", str(grid), "--workers", str(args.workers),
           *(["--randomize", args.randomize] if args.randomize else []),
           *(["--no-progress"] if args.no_progress else [])]
    code = subprocess.run(cmd).returncode
    if code:
        raise UserError(f"pretrain-encoder: making the grounding set failed (`worldpilot {' '.join(cmd[3:])}` exited "
                        f"{code}); fix what it printed and re-run: finished shards are kept")


def run(args) -> int:
    from worldpilot.data.grounding import grounding_state_width, load_grounding_set

    args = from_args(args, EncoderRun) if isinstance(args, argparse.Namespace) else args  # or an EncoderRun

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.scenes < 200 or args.steps < 0:
        raise UserError(f"pretrain-encoder: --scenes must be >= 200 (found {args.scenes}) and --steps >= 0 "
                        f"(found {args.steps})")
    if args.randomize and args.suite != "tabletop":
        raise UserError(f"pretrain-encoder --randomize: the tabletop's modes; expected no --randomize with --suite "
                        f"{args.suite}, found --randomize {args.randomize}")
    make_grounding(args, args.image_size // BackboneConfig().patch)
    # the grounding set stores the suite's proprio state: the geometry heads read that width
    hand = grounding_state_width(args.out / "grounding") if args.hand_state else 0
    cfg = BackboneConfig(image_size=args.image_size, hand_state_dim=hand)
    if args.steps == 0:
        print(f"pretrain-encoder: grounding set ready in {args.out / 'grounding'} (--steps 0: no training)")
        return 0
    if _trained_already(args, cfg):
        print(f"pretrain-encoder: {args.out} holds the encoder of these settings already (step {args.steps})")
        return 0
    data = load_grounding_set(args.out / "grounding")
    train_idx, val_idx = held_out_split(data)
    val = {k: v[val_idx] for k, v in data.items()}
    train_idx = torch.from_numpy(train_idx)
    enc = _new_encoder(cfg, data, train_idx, args.seed, args.out / "grounding")
    if args.init:  # fine-tune: the weights (and the hand-state standardization) of an encoder made before
        weights, meta = load_encoder(args.init)
        check_encoder_config(meta, cfg, Path(args.init) / "encoder.json")
        enc.load_state_dict({k: v.float() for k, v in weights.items()})
    opt = torch.optim.AdamW(enc.parameters(), lr=args.lr, weight_decay=1e-4)
    settings = _settings(args, cfg)
    state_dir = args.out / "state"
    step = _resume(enc, opt, state_dir, settings)
    t0 = time.time()
    step = _train_steps(enc, opt, data, train_idx, step, args, state_dir, settings)
    metrics = _evaluate(enc, val, val["task"])
    metrics["train_seconds_this_run"] = round(time.time() - t0, 1)
    save_encoder(args.out, enc, step, metrics, settings)
    _report(args.out, step, metrics)
    return 0


def _trained_already(args, cfg: BackboneConfig) -> bool:
    """Whether `--out` holds the finished encoder of these settings and this many steps."""
    done = args.out / "encoder.json"
    if not done.exists():
        return False
    meta = json.loads(done.read_text())
    return meta.get("step") == args.steps and meta.get("settings") == _settings(args, cfg)


def _train_steps(enc: GroundedEncoder, opt: torch.optim.Optimizer, data: dict, train_idx: torch.Tensor, step: int,
                 args, state_dir: Path, settings: dict) -> int:
    """The step loop, from `step` to `args.steps`, on batches drawn from `train_idx` (seeded by the step), with a
    resumable save to `state_dir` every `save_every` steps before the last; -> the final step."""
    from tqdm import tqdm

    # the whole set stays as loaded (no ~1 GB copy of the training images); batches draw from `train_idx`
    images, heat = torch.from_numpy(data["images"]), torch.from_numpy(data["heat"].astype(np.float32))
    fine, geom = torch.from_numpy(data["fine"]), torch.from_numpy(data["geometry"])
    has_goal, instr = torch.from_numpy(data["has_goal"]), list(data["instruction"])
    proprio = torch.from_numpy(data["state"])
    bar = tqdm(total=args.steps, initial=step, desc="pretrain-encoder", unit="step", disable=args.no_progress)
    while step < args.steps:
        for g in opt.param_groups:
            g["lr"] = warmup_cosine_lr(step, args.steps, args.lr, WARMUP_STEPS, 0.0)
        rng = np.random.default_rng([args.seed, step])
        idx = train_idx[torch.from_numpy(rng.integers(0, len(train_idx), args.batch_size))]
        out = enc(images[idx], [instr[i] for i in idx], proprio[idx] if enc.hand_dim else None)
        loss = (ground_loss(out.ground, heat[idx], has_goal[idx]) + ground_loss(out.fine, fine[idx].float(), has_goal[idx])
                + args.geometry_weight * geometry_loss(out.geometry, geom[idx], has_goal[idx]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        if step % args.save_every == 0 and step < args.steps:
            _save_state(enc, opt, state_dir, step, settings)
    bar.close()
    return step


def _new_encoder(cfg: BackboneConfig, data: dict, train_idx: torch.Tensor, seed: int, where: Path) -> GroundedEncoder:
    """The seeded initial encoder; with the hand state, its standardization from the training scenes' states."""
    torch.manual_seed(seed)
    enc = GroundedEncoder(cfg)
    if enc.hand_dim:  # the statistics are buffers, saved with the weights
        if data["state"].shape[1] != enc.hand_dim:
            raise UserError(f"pretrain-encoder: {where}: state has width {data['state'].shape[1]}, expected "
                             f"{enc.hand_dim}; remake the grounding set")
        st = torch.from_numpy(data["state"][train_idx.numpy()])
        enc.hand_mean.copy_(st.mean(0))
        enc.hand_std.copy_(st.std(0).clamp_min(1e-3))
    return enc


def _resume(enc: GroundedEncoder, opt: torch.optim.Optimizer, state_dir: Path, settings: dict) -> int:
    """Load a killed run's weights and AdamW moments from `state_dir` if there are any; -> the step to go on from."""
    meta = read_state(state_dir)
    if meta is None:
        return 0
    if meta["settings"] != settings:
        raise UserError(f"pretrain-encoder: {state_dir} was made with {meta['settings']}, asked {settings}; "
                         "use another --out")
    enc.load_state_dict(load_state(state_dir, meta, ("encoder",), opt)["encoder"])
    return int(meta["step"])


def _save_state(enc: GroundedEncoder, opt: torch.optim.Optimizer, state_dir: Path, step: int, settings: dict) -> None:
    save_state(state_dir, {"encoder": enc.state_dict()}, opt, step, settings)


def _report(out: Path, step: int, metrics: dict) -> None:
    print(f"pretrain-encoder: {out}/encoder.safetensors after {step} steps; held-out grounding accuracy "
          f"(arg-max cell on the label): agentview target {metrics['agentview_target']:.3f}, goal "
          f"{metrics['agentview_goal']}, wrist target {metrics['wrist_target']:.3f}; target offset error "
          f"{metrics['target_offset_cm_median']} cm median ({metrics['target_offset_cm_p90']} cm p90; "
          f"{metrics['target_offset_cm_median_within_10cm']} cm with the hand within 10 cm); target position "
          f"{metrics['target_position_cm_median']} cm median ({metrics['target_position_cm_p90']} cm p90); fine keypoint "
          f"{metrics['target_keypoint_px_median']} px median (agentview, wrist)")

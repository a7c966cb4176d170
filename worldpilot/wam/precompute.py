"""`worldpilot precompute`: run the frozen WAM over every frame of a dataset into the prior cache.

Resumable (finished shards are skipped, never rewritten) and splittable across torchrun ranks: with
RANK / WORLD_SIZE set, rank r does the shards i with i % WORLD_SIZE == r, and whichever rank finishes
last marks the cache complete. The priors are `OnlineWam.priors` exactly, so a policy trained on the
cache sees what the online WAM would give for the same frame.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.wam.cache import CacheWriter
from worldpilot.wam.common import wam_location
from worldpilot.wam.source import OnlineWam
from worldpilot.wam.tiny_wam import TinyWAM, load_wam


def cache_header(wam: TinyWAM, dataset, steps: int, latent_step: int, seed: int, decode_images: bool,
                 shard_size: int, wam_dir: str | None = None, uncertainty_draws: int = 0) -> dict:
    """The manifest of a tiny-WAM cache (less shards/complete)."""
    cfg = wam.cfg
    if wam.hash is None:
        raise ValueError("precompute: the WAM has no hash — load it with load_wam(dir) (or save it with save_wam)")
    fields = {"latent": {"shape": [cfg.num_tokens, cfg.token_dim]}}
    if not cfg.action_free:
        fields["trajectory"] = {"shape": [cfg.traj_len, cfg.action_dim]}
    if decode_images:
        fields["image"] = {"shape": [cfg.num_views, cfg.image_size, cfg.image_size, 3]}
    if uncertainty_draws:
        fields["uncertainty"] = {"shape": [2]}
    extra = {"uncertainty_draws": int(uncertainty_draws)} if uncertainty_draws else {}  # older caches: absent
    if getattr(wam, "kind", "vae") != "vae":  # older caches (VAE WAMs) have no wam_kind
        extra["wam_kind"] = wam.kind
    return {**extra,
        "source": "tiny-wam",
        "wam_hash": wam.hash,
        "wam_dir": None if wam_dir is None else wam_location(wam_dir),  # informational
        "steps": int(steps),
        "latent_step": int(latent_step),
        "seed": int(seed),
        "action_free": bool(cfg.action_free),
        "decode_images": bool(decode_images),
        "dataset_fingerprint": dataset.fingerprint,
        "num_frames": len(dataset),
        "shard_size": int(shard_size),
        "fields": fields,
        "trajectory_units": "raw",
        "latent_space": ("predicted encoder world tokens (4x4-pooled features per view + geometry), standardized"
                         if getattr(wam, "kind", "vae") == "feature"
                         else "tiny-wam VAE mean, shifted and scaled to unit variance, 2x2 patches as tokens"),
        "noise": "per frame: torch.Generator seeded with (seed * 1000003 + index) % (2^63 - 1)",
    }


def dist_rank() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def precompute(wam: TinyWAM, dataset, out: str | Path, steps: int = 5, latent_step: int = 5, seed: int = 0,
               decode_images: bool = False, batch_size: int = 64, shard_size: int = 1024, rank: int | None = None,
               world_size: int | None = None, max_shards: int | None = None, progress: bool = True,
               wam_dir: str | Path | None = None, uncertainty_draws: int = 0) -> dict:
    """Fill `out` with priors for every frame of `dataset`; returns {"written", "skipped", "complete"}."""
    env_rank, env_world = dist_rank()
    rank = env_rank if rank is None else rank
    world = env_world if world_size is None else world_size
    if not 0 <= rank < world:
        raise ValueError(f"precompute: rank {rank} is not in 0..{world - 1}")
    writer = CacheWriter(out, cache_header(wam, dataset, steps, latent_step, seed, decode_images, shard_size,
                                                  wam_dir, uncertainty_draws))
    source = OnlineWam(wam, steps, latent_step, seed, decode_images, uncertainty_draws)
    mine = [s for s in range(writer.num_shards) if s % world == rank]
    pending = [s for s in mine if not writer.is_done(s)]
    todo = pending if max_shards is None else pending[:max_shards]
    bar = tqdm(total=sum(len(writer.rows(s)) for s in todo), desc=f"precompute rank {rank}/{world}", unit="frame",
               disable=not progress)
    for shard in todo:
        rows = writer.rows(shard)
        parts: dict[str, list[np.ndarray]] = {}
        for start in range(rows.start, rows.stop, batch_size):
            samples = [dataset[i] for i in range(start, min(start + batch_size, rows.stop))]
            prior = source.priors(samples)
            arrays = {"index": [s["index"] for s in samples], "episode_index": [s["episode_index"] for s in samples],
                      "frame_index": [s["frame_index"] for s in samples], "latent": prior.latent,
                      "trajectory": prior.trajectory, "image": prior.image, "uncertainty": prior.uncertainty}
            for name in writer.header["fields"]:
                v = arrays[name]
                parts.setdefault(name, []).append(v.cpu().numpy() if torch.is_tensor(v) else np.asarray(v))
            bar.update(len(samples))
        writer.write_shard(shard, {k: np.concatenate(v) for k, v in parts.items()})
    bar.close()
    return {"written": len(todo), "skipped": len(mine) - len(pending), "complete": writer.finalize()}


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--wam", required=True,
                        help="WAM directory (from `worldpilot train-wam`), or ws://HOST:PORT of `worldpilot serve-wam`")
    parser.add_argument("--data", required=True, help="dataset (LeRobot) whose frames get priors")
    parser.add_argument("--key-map", default=None,
                        help=KEY_MAP_HELP)
    parser.add_argument("--out", required=True, help="prior cache directory (created; an existing one is resumed)")
    parser.add_argument("--steps", type=int, default=5, help="WAM denoising steps")
    parser.add_argument("--latent-step", type=int, default=5, help="take the latent after this step (1, 3 or 5)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (per frame: seed and frame index)")
    parser.add_argument("--decode-images", action="store_true", help="also store decoded future images")
    parser.add_argument("--uncertainty-draws", type=int, default=0,
                        help="also store the WAM's uncertainty: the spread over this many more noise draws per frame "
                             "(for an uncertainty-gated policy, `train --uncertainty-gate`; costs draws x the WAM)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--shard-size", type=int, default=1024, help="frames per shard")
    parser.add_argument("--max-shards", type=int, default=None, help="stop after this many shards (resume later)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from worldpilot.data.reader import LeRobotDataset

    if args.threads:
        torch.set_num_threads(args.threads)
    wam = load_wam(args.wam, device=args.device)
    dataset = LeRobotDataset(args.data, key_map=args.key_map)
    res = precompute(wam, dataset, args.out, args.steps, args.latent_step, args.seed, args.decode_images,
                     args.batch_size, args.shard_size, max_shards=args.max_shards, progress=not args.no_progress,
                     wam_dir=args.wam, uncertainty_draws=args.uncertainty_draws)
    state = "complete" if res["complete"] else "not complete yet (other ranks or a re-run will finish it)"
    print(f"prior cache {args.out}: {res['written']} shards written, {res['skipped']} already done; {state}")
    return 0

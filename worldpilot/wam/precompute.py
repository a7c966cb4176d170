"""`worldpilot precompute`: run the frozen WAM over every frame of a dataset into the prior cache.

Resumable (finished shards are skipped, never rewritten) and splittable across torchrun ranks: with
RANK / WORLD_SIZE set, rank r does the shards i with i % WORLD_SIZE == r, and whichever rank finishes
last marks the cache complete. The priors are `OnlineWam.priors` exactly, so a policy trained on the
cache sees what the online WAM would give for the same frame.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.errors import UserError
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.wam.cache import CacheWriter
from worldpilot.wam.common import WAM_HELP, wam_location, wam_ref
from worldpilot.wam.source import OnlineWam
from worldpilot.wam.tiny_wam import TinyWAM, load_wam


@dataclass(frozen=True)
class PrecomputeRun:
    """One `worldpilot precompute` run; its flags are derived from these fields (worldpilot/settings.py), and
    `precompute`'s keyword defaults are theirs."""

    wam: str = setting(None, f"the WAM: {WAM_HELP}", kind=wam_ref, required=True)
    data: str = setting(None, "dataset (LeRobot) whose frames get priors", kind=str, required=True)
    key_map: str | None = setting(None, KEY_MAP_HELP, kind=str)
    out: str = setting(None, "prior cache directory (created; an existing one is resumed)", kind=str, required=True)
    wam_steps: int = setting(5, "the WAM's denoising steps per prediction", was="--steps")
    latent_step: int = setting(5, "take the latent after this step (1, 3 or 5)")
    seed: int = setting(0, "noise seed (per frame: seed and frame index)")
    decode_images: bool = setting(False, "also store decoded future images")
    uncertainty_draws: int = setting(0, "also store the WAM's uncertainty: the spread over this many more noise draws "
                                        "per frame (for an uncertainty-gated policy, `train --uncertainty-gate`; "
                                        "costs draws x the WAM)")
    cross_fit: bool = setting(True, "with a cross-fitted WAM (`train-wam --cross-fit`) and the dataset it was fitted on, "
                                    "each episode's priors come from the fold WAM that never saw it (the cache "
                                    "records the folds); --no-cross-fit: every frame from the WAM itself",
                              flag="--no-cross-fit", dest_off=True)
    folds_of: str | None = setting(None, "with a cross-fitted WAM: the dataset its folds were fitted on, when --data "
                                         "holds the same episodes rendered again (`collect` with the same --seed and "
                                         "another --randomize): each episode keeps the fold that left it out. "
                                         "Checked: the same episodes, lengths and actions", kind=str)
    batch_size: int = setting(64)
    shard_size: int = setting(1024, "frames per shard")
    max_shards: int | None = setting(None, "stop after this many shards (resume later)", kind=int)
    device: str = setting("cpu")
    threads: int = setting(0, "torch threads (0: torch's default)")
    no_progress: bool = setting(False)


_D = PrecomputeRun(wam="", data="", out="")  # the defaults `precompute` and `cache_header` take


def cache_header(wam: TinyWAM, dataset, steps: int, latent_step: int, seed: int, decode_images: bool,
                 shard_size: int, wam_ref: str | None = None, uncertainty_draws: int = _D.uncertainty_draws) -> dict:
    """The manifest of a tiny-WAM cache (less shards/complete); `wam_ref`: the reference `wam` was loaded from (a
    directory or a server's address), recorded as the cache's `wam`."""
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
        "wam": None if wam_ref is None else wam_location(wam_ref),  # informational (before issue 46: "wam_dir")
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


CROSS_FIT = "cross_fit.json"  # in a WAM directory: its fold WAMs and which episodes each left out


def fold_dir(wam_dir: str | Path, k: int) -> Path:
    """Where fold k of a cross-fitted WAM directory lives (`train-wam --cross-fit`)."""
    return Path(wam_dir) / "cross_fit" / f"fold_{k}"


class CrossFit:
    """The fold WAMs of a cross-fitted WAM directory (`train-wam --cross-fit`, its cross_fit.json) and which
    episodes each left out: `fold_of[episode_index]` is the fold whose WAM never saw that episode."""

    def __init__(self, record: dict, folds: list):
        self.folds = folds
        self.fold_of = {int(e): k for k, eps in enumerate(record["fold_episodes"]) for e in eps}

    @staticmethod
    def load(wam_dir: Path, dataset) -> CrossFit | None:
        """The cross-fit of `wam_dir` when it has one fitted on `dataset` (same fingerprint), else None (a note
        printed when the WAM has folds for another dataset); raises ValueError naming the field of a bad record."""
        import json

        path = Path(wam_dir) / CROSS_FIT
        if not path.is_file():
            return None
        record = json.loads(path.read_text())
        for key, kind in (("folds", int), ("fold_episodes", list), ("fold_hashes", list),
                          ("dataset_fingerprint", str)):
            if not isinstance(record.get(key), kind):
                raise ValueError(f"{path}: field {key!r} expected {kind.__name__}, found {record.get(key)!r}")
        if record["dataset_fingerprint"] != dataset.fingerprint:
            print(f"precompute: {path} was fitted on dataset {record['dataset_fingerprint']}, this one is "
                  f"{dataset.fingerprint}: every frame gets the WAM's own priors (it never saw these episodes)")
            return None
        folds = []
        for k in range(record["folds"]):
            fold = load_wam(fold_dir(wam_dir, k))
            if fold.hash != record["fold_hashes"][k]:
                raise ValueError(f"{path}: field 'fold_hashes'[{k}] expected the hash of cross_fit/fold_{k}, "
                                 f"{fold.hash[:12]}…, found {str(record['fold_hashes'][k])[:12]}…")
            folds.append(fold)
        cross_fit = CrossFit(record, folds)
        missing = [int(e["episode_index"]) for e in dataset.episodes if int(e["episode_index"]) not in cross_fit.fold_of]
        if missing:
            raise ValueError(f"{path}: field 'fold_episodes' lacks episode {missing[0]} of the dataset "
                             f"({len(missing)} missing)")
        return cross_fit

    def header(self) -> dict:
        return {"folds": len(self.folds), "fold_hashes": [f.hash for f in self.folds],
                "meaning": "each episode's priors by the fold WAM that left it out; wam_hash is the WAM run online"}


def _grouped_priors(sources: list, fold_ids: list[int], samples: list[dict]):
    """Priors of `samples`, each by `sources[fold_ids[i]]` (consecutive samples of one fold in one call), joined
    back in order; one source (no cross-fit): a single call."""
    import dataclasses
    from itertools import groupby

    parts, at = [], 0
    for k, run in groupby(fold_ids):
        n = len(list(run))
        parts.append(sources[k].priors(samples[at:at + n]))
        at += n
    if len(parts) == 1:
        return parts[0]
    joined = {}
    for f in dataclasses.fields(parts[0]):
        vals = [getattr(p, f.name) for p in parts]
        joined[f.name] = None if vals[0] is None else (torch.cat(vals) if torch.is_tensor(vals[0])
                                                       else np.concatenate(vals))
    return type(parts[0])(**joined)


def dist_rank() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def precompute(wam: TinyWAM, dataset, out: str | Path, steps: int = _D.wam_steps, latent_step: int = _D.latent_step,
               seed: int = _D.seed, decode_images: bool = _D.decode_images, batch_size: int = _D.batch_size,
               shard_size: int = _D.shard_size, rank: int | None = None, world_size: int | None = None,
               max_shards: int | None = _D.max_shards, progress: bool = True, wam_ref: str | Path | None = None,
               uncertainty_draws: int = _D.uncertainty_draws, folds: CrossFit | None = None) -> dict:
    """Fill `out` with priors for every frame of `dataset` by `wam` (loaded from `wam_ref`, which the manifest
    records), or with `folds` (a cross-fitted WAM's) by its fold WAMs, each episode by the one that left it out; returns
    {"written", "skipped", "complete"}."""
    env_rank, env_world = dist_rank()
    rank = env_rank if rank is None else rank
    world = env_world if world_size is None else world_size
    if not 0 <= rank < world:
        raise ValueError(f"precompute: rank {rank} is not in 0..{world - 1}")
    header = cache_header(wam, dataset, steps, latent_step, seed, decode_images, shard_size, wam_ref,
                          uncertainty_draws)
    if folds is not None:
        header["cross_fit"] = folds.header()
    writer = CacheWriter(out, header)
    sources = [OnlineWam(w, steps, latent_step, seed, decode_images, uncertainty_draws)
               for w in ([wam] if folds is None else folds.folds)]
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
            which = [0 if folds is None else folds.fold_of[int(x["episode_index"])] for x in samples]
            prior = _grouped_priors(sources, which, samples)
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_fields(parser, PrecomputeRun)


def run(args) -> int:
    return run_job(from_args(args, PrecomputeRun))


def same_episodes(reference, dataset):
    """`reference` when `dataset` holds its episodes again (the same indices, lengths and actions: another rendering
    of the same demonstrations), else a UserError naming what differs."""
    import numpy as np

    where = f"precompute --folds-of {reference.root}"
    ref_eps = [(int(e["episode_index"]), int(e["length"])) for e in reference.meta.episode_rows]
    eps = [(int(e["episode_index"]), int(e["length"])) for e in dataset.meta.episode_rows]
    if ref_eps != eps:
        diff = next((i for i, (a, b) in enumerate(zip(ref_eps, eps)) if a != b), min(len(ref_eps), len(eps)))
        raise UserError(f"{where}: field 'episodes' (index, length) expected --data {dataset.root}'s "
                        f"({len(eps)} episodes), found {len(ref_eps)} episodes, the first difference at entry {diff}: "
                        f"{ref_eps[diff] if diff < len(ref_eps) else None} against "
                        f"{eps[diff] if diff < len(eps) else None}: not the same demonstrations")
    a, b = reference._actions, dataset._actions
    if not np.array_equal(a, b):
        bad = int(np.argmax(np.any(a != b, axis=1))) if a.shape == b.shape else 0
        raise UserError(f"{where}: field 'action' expected --data {dataset.root}'s actions, found other values "
                        f"(first at frame {bad}): not the same demonstrations")
    return reference


def run_job(job: PrecomputeRun) -> int:
    """`worldpilot precompute` from Python: `run_job(PrecomputeRun(wam=..., data=..., out=...))`."""
    from worldpilot.data.reader import LeRobotDataset

    if job.threads:
        torch.set_num_threads(job.threads)
    wam = load_wam(job.wam, device=job.device)
    dataset = LeRobotDataset(job.data, key_map=job.key_map)
    folds, fold_wam = None, job.cross_fit and Path(str(job.wam)).is_dir()  # a WAM directory may hold folds
    if job.folds_of and not fold_wam:
        raise UserError(f"precompute --folds-of {job.folds_of}: needs a cross-fitted WAM directory as --wam "
                        f"(found {job.wam!r}{', and --no-cross-fit' if not job.cross_fit else ''})")
    if fold_wam:
        fitted_on = dataset if not job.folds_of else same_episodes(LeRobotDataset(job.folds_of, key_map=job.key_map,
                                                                                  streaming=True), dataset)
        try:
            folds = CrossFit.load(Path(str(job.wam)), fitted_on)
        except ValueError as e:
            raise UserError(f"precompute --wam {job.wam}: {e} (or pass --no-cross-fit)") from e
        if job.folds_of and folds is None:
            raise UserError(f"precompute --folds-of {job.folds_of}: {job.wam} has no cross-fit fitted on that dataset "
                            f"(fingerprint {fitted_on.fingerprint}); give the dataset `train-wam --cross-fit` read")
    res = precompute(wam, dataset, job.out, job.wam_steps, job.latent_step, job.seed, job.decode_images,
                     job.batch_size, job.shard_size, max_shards=job.max_shards, progress=not job.no_progress,
                     wam_ref=job.wam, uncertainty_draws=job.uncertainty_draws, folds=folds)
    state = "complete" if res["complete"] else "not complete yet (other ranks or a re-run will finish it)"
    how = "" if folds is None else f" (cross-fitted: {len(folds.folds)} fold WAMs, each episode by the one that left it out)"
    print(f"prior cache {job.out}: {res['written']} shards written, {res['skipped']} already done; {state}{how}")
    return 0

"""`worldpilot import-priors`: bring priors computed elsewhere (e.g. Cosmos Policy on GPUs) into the prior cache.

Input format (docs/wam.md, "External priors"): one .npz file, or a directory of .npz files read in name
order plus an optional meta.json. Each .npz holds, for N frames,

    index            (N,) int      the dataset's global frame index   } one of the two
    episode_index, frame_index (N,) int                                }
    latent           (N, Nz, Cz) float   or (N, ..., Cz): the middle dims are flattened into tokens (C order)
    trajectory       (N, Tw, Aw) float   any horizon and width (Cosmos Policy LIBERO: 16 x 7)
    trajectory_mask  (N, Tw) bool        optional
    image            (N, V, H, W, 3) uint8   optional decoded future image(s)
    meta             optional 0-d string array with the meta.json content (single-file form)

with at least one of latent / trajectory. meta.json keys (all optional): source, wam_hash, steps,
latent_step, action_free, trajectory_units ("raw" | "normalized"), trajectory_fps (the trajectory's steps per
second) or trajectory_rate (its steps per dataset frame), description. Every frame of the dataset must be
covered exactly once; the result is an ordinary cache that `PriorCache` opens.

The trajectory's rate: with trajectory_fps (or --trajectory-fps) the cache records trajectory_rate =
trajectory_fps / the dataset's fps, and the policy's Align_K samples the trajectory at that rate (a 16-step
20 Hz Cosmos trajectory on a 10 Hz dataset: every second step, the first 8 covering the chunk's 10 steps, the
rest marked invalid). Without either, the trajectory is stretched over the chunk (the paper's resampling).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from worldpilot.fileio import sha256_file
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.wam.cache import DTYPES, PRIOR_FIELDS, CacheWriter, PriorCacheError


def dataset_frames(dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(global index, episode_index, frame_index) of every frame, in dataset order, from ds.episodes alone."""
    idx, ep, fr = [], [], []
    for e in dataset.episodes:
        a, b = int(e["dataset_from_index"]), int(e["dataset_to_index"])
        idx.append(np.arange(a, b))
        ep.append(np.full(b - a, int(e["episode_index"])))
        fr.append(np.arange(b - a))
    return (np.concatenate(idx).astype(np.int64), np.concatenate(ep).astype(np.int64),
            np.concatenate(fr).astype(np.int64))


def _source_files(src: Path) -> tuple[list[Path], dict]:
    if src.is_file():
        files = [src]
        with np.load(src, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    elif src.is_dir():
        files = sorted(src.glob("*.npz"))
        meta = json.loads((src / "meta.json").read_text()) if (src / "meta.json").is_file() else {}
    else:
        raise PriorCacheError(f"{src}: no such file or directory")
    if not files:
        raise PriorCacheError(f"{src}: no .npz files")
    return files, meta


def _frame_shape(name: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    if name == "latent" and len(shape) > 2:
        return (int(np.prod(shape[:-1])), shape[-1])  # (..., Cz) -> (Nz, Cz)
    return shape


def _locate_frames(files: list[Path], g_index: np.ndarray, start_of: dict[int, int]):
    """Pass 1 of an import: which file and row hold each dataset frame (-1: none), and the fields with their
    per-frame shapes (the same in every file) -> (where_file, where_row, fields)."""
    where_file = np.full(len(g_index), -1, np.int64)
    where_row = np.zeros(len(g_index), np.int64)
    pos_of = {int(g): p for p, g in enumerate(g_index)}
    fields: dict[str, tuple[int, ...]] = {}
    for f_id, path in enumerate(files):
        with np.load(path, allow_pickle=False) as z:
            present = {k: _frame_shape(k, z[k].shape[1:]) for k in z.files if k in PRIOR_FIELDS}
            if not ({"latent", "trajectory"} & set(present)):
                raise PriorCacheError(f"{path}: holds neither 'latent' nor 'trajectory' (found {sorted(z.files)})")
            if fields and present != fields:
                raise PriorCacheError(f"{path}: fields/shapes {present} differ from the first file's {fields}")
            fields = present
            if "index" in z.files:
                idx = z["index"].astype(np.int64)
            elif {"episode_index", "frame_index"} <= set(z.files):
                ep, fr = z["episode_index"].astype(np.int64), z["frame_index"].astype(np.int64)
                unknown = sorted(set(ep.tolist()) - set(start_of))
                if unknown:
                    raise PriorCacheError(f"{path}: episode_index {unknown[:5]} not in the dataset")
                idx = np.asarray([start_of[int(e)] for e in ep], np.int64) + fr
            else:
                raise PriorCacheError(f"{path}: needs 'index' or 'episode_index' + 'frame_index' arrays")
        for row, g in enumerate(idx.tolist()):
            p = pos_of.get(g)
            if p is None:
                raise PriorCacheError(f"{path}: frame index {g} (row {row}) is not in the dataset")
            if where_file[p] >= 0:
                raise PriorCacheError(f"{path}: frame index {g} appears twice (also in {files[where_file[p]].name})")
            where_file[p], where_row[p] = f_id, row
    return where_file, where_row, fields


def _cache_header(meta: dict, files: list[Path], fields: dict[str, tuple[int, ...]], fingerprint: str,
                  num_frames: int, shard_size: int) -> dict:
    """The prior cache's manifest header for an import: meta.json's entries (or their defaults), the fields
    found in `files`, and the files' names and combined sha256."""
    digest = hashlib.sha256("".join(sha256_file(p) for p in files).encode()).hexdigest()
    return {
        "source": meta.get("source", "external"),
        "wam_hash": meta.get("wam_hash", f"external:{digest}"),
        "steps": meta.get("steps"),
        "latent_step": meta.get("latent_step"),
        "seed": meta.get("seed"),
        "action_free": bool(meta.get("action_free", "trajectory" not in fields)),
        "decode_images": "image" in fields,
        "dataset_fingerprint": fingerprint,
        "num_frames": num_frames,
        "shard_size": int(shard_size),
        "fields": {k: {"shape": list(v)} for k, v in fields.items()},
        "trajectory_units": meta.get("trajectory_units", "raw"),
        "latent_space": meta.get("latent_space", "external"),
        "description": meta.get("description", ""),
        "imported_from": {"files": [p.name for p in files], "sha256": digest},
    }


def trajectory_rate(meta: dict, dataset_fps: float) -> float | None:
    """WAM trajectory steps per dataset frame from meta's trajectory_fps or trajectory_rate; None: stretch."""
    fps, rate = meta.get("trajectory_fps"), meta.get("trajectory_rate")
    if fps is not None and rate is not None:
        raise PriorCacheError(f"meta: give trajectory_fps ({fps}) or trajectory_rate ({rate}), not both")
    if fps is not None:
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or fps <= 0:
            raise PriorCacheError(f"meta 'trajectory_fps': expected a positive number of steps per second, found {fps!r}")
        return float(fps) / float(dataset_fps)
    if rate is not None and (not isinstance(rate, (int, float)) or isinstance(rate, bool) or rate <= 0):
        raise PriorCacheError(f"meta 'trajectory_rate': expected a positive number of trajectory steps per dataset "
                              f"frame, found {rate!r}")
    return None if rate is None else float(rate)


def import_priors(src: str | Path, dataset, out: str | Path, shard_size: int = 1024, meta_overrides: dict | None = None,
                  progress: bool = True) -> dict:
    """Write the priors in `src` as a prior cache at `out`; returns the manifest header."""
    src = Path(src)
    files, meta = _source_files(src)
    meta = {**meta, **(meta_overrides or {})}
    if "trajectory_fps" in (meta_overrides or {}) and "trajectory_rate" not in (meta_overrides or {}):
        meta.pop("trajectory_rate", None)  # --trajectory-fps wins over a file's rate
    rate = trajectory_rate(meta, dataset.fps)
    g_index, g_episode, g_frame = dataset_frames(dataset)
    start_of = {int(e["episode_index"]): int(e["dataset_from_index"]) for e in dataset.episodes}

    # pass 1: which file and row hold each frame, and the fields with their per-frame shapes
    where_file, where_row, fields = _locate_frames(files, g_index, start_of)
    missing = np.flatnonzero(where_file < 0)
    if len(missing):
        raise PriorCacheError(f"{src}: {len(missing)} of {len(g_index)} dataset frames have no prior "
                              f"(first: index {int(g_index[missing[0]])}); every frame must be covered")

    header = _cache_header(meta, files, fields, dataset.fingerprint, len(g_index), shard_size)
    if rate is not None and "trajectory" in fields:  # Align_K's time grid (SteeringConfig.trajectory_rate)
        header.update(trajectory_rate=rate, trajectory_fps=meta.get("trajectory_fps"), dataset_fps=dataset.fps)
    writer = CacheWriter(out, header)

    # pass 2: shard by shard, each gathered from the few files that hold its frames (two kept open)
    loaded: dict[int, dict[str, np.ndarray]] = {}

    def arrays_of(f_id: int) -> dict[str, np.ndarray]:
        if f_id not in loaded:
            if len(loaded) >= 2:
                loaded.pop(next(iter(loaded)))
            with np.load(files[f_id], allow_pickle=False) as z:
                loaded[f_id] = {k: z[k] for k in fields}
        return loaded[f_id]

    for shard in tqdm(range(writer.num_shards), desc="import-priors", disable=not progress):
        if writer.is_done(shard):
            continue
        rows = np.arange(writer.rows(shard).start, writer.rows(shard).stop)
        arrays = {"index": g_index[rows], "episode_index": g_episode[rows], "frame_index": g_frame[rows]}
        for name, shape in fields.items():
            out_arr = np.empty((len(rows), *shape), DTYPES[name])
            for f_id in np.unique(where_file[rows]):
                sel = where_file[rows] == f_id
                src_arr = arrays_of(int(f_id))[name]
                out_arr[sel] = src_arr[where_row[rows][sel]].reshape(int(sel.sum()), *shape)
            arrays[name] = out_arr
        writer.write_shard(shard, arrays)
    writer.finalize()
    return writer.header


@dataclass(frozen=True)
class ImportRun:
    """One `worldpilot import-priors` run; its flags are derived from these fields (worldpilot/settings.py)."""

    src: str = setting(None, "a .npz file or a directory of .npz files (+ meta.json)", kind=str, required=True)
    data: str = setting(None, "the dataset (LeRobot) the priors belong to", kind=str, required=True)
    out: str = setting(None, "prior cache directory", kind=str, required=True)
    shard_size: int = setting(1024)
    source_name: str | None = setting(None, "override meta.json 'source'", kind=str)
    wam_hash: str | None = setting(None, "override meta.json 'wam_hash' (default: hash of the files)", kind=str)
    trajectory_fps: float | None = setting(None, "the trajectory's steps per second (Cosmos Policy LIBERO: 20); the "
                                                 "policy then samples it at HZ / the dataset's fps steps per frame; "
                                                 "default: meta.json's, else stretch the trajectory over the chunk "
                                                 "(the paper)", kind=float, metavar="HZ")
    no_progress: bool = setting(False)


def add_arguments(parser: argparse.ArgumentParser):
    add_fields(parser, ImportRun)


def run(args) -> int:
    from worldpilot.data.reader import LeRobotDataset

    job = from_args(args, ImportRun)  # a parsed command line, or an ImportRun
    overrides = {k: v for k, v in (("source", job.source_name), ("wam_hash", job.wam_hash),
                                   ("trajectory_fps", job.trajectory_fps)) if v is not None}
    header = import_priors(job.src, LeRobotDataset(job.data), job.out, job.shard_size, overrides,
                           progress=not job.no_progress)
    shapes = ", ".join(f"{k} {tuple(v['shape'])}" for k, v in header["fields"].items() if k in PRIOR_FIELDS)
    rate = header.get("trajectory_rate")
    timing = ("" if "trajectory" not in header["fields"] else
              f"; trajectory sampled at {rate:g} steps per dataset frame" if rate is not None else
              "; trajectory stretched over the policy's chunk (no trajectory_fps given)")
    print(f"prior cache {job.out}: {header['num_frames']} frames from {header['source']} ({shapes}){timing}")
    return 0

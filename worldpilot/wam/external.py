"""`worldpilot import-priors`: bring priors computed elsewhere (e.g. Cosmos Policy on GPUs) into the prior cache.

Two input formats (`--format`):

`worldpilot` (the default; docs/wam.md, "External priors"): one .npz file, or a directory of .npz files read in
name order plus an optional meta.json. Each .npz holds, for N frames,

    index            (N,) int      the dataset's global frame index   } one of the two
    episode_index, frame_index (N,) int                                }
    latent           (N, Nz, Cz) float   or (N, ..., Cz): the middle dims are flattened into tokens (C order)
    trajectory       (N, Tw, Aw) float   any horizon and width (Cosmos Policy LIBERO: 16 x 7)
    trajectory_mask  (N, Tw) bool        optional
    image            (N, V, H, W, 3) uint8   optional decoded future image(s)
    meta             optional 0-d string array with the meta.json content (single-file form)

with at least one of latent / trajectory; `--array-map latent=NAME,trajectory=NAME,...` reads them under other
names. meta.json keys (all optional): source, wam_hash, steps, latent_step, action_free, trajectory_units ("raw" |
"normalized"), trajectory_normalization (the statistics a normalized one was made with), trajectory_fps (the
trajectory's steps per second) or trajectory_rate (its steps per dataset frame), description. Every frame of the
dataset must be covered exactly once; the result is an ordinary cache that `PriorCache` opens.

`worldpilot-release` (docs/libero.md, "The authors' prior cache"): the World Pilot authors' precomputed Cosmos
Policy cache, `CACHE/<dataset folder>/episode_XXXXXX.npz`, one file per episode and one row per frame:
`future_image_latents` (T, 2, 16, 28, 28) [wrist, primary] -> latent (T, 2, 12544), one token per camera (its
C x H x W latent flattened, C order); `action_chunk` (T, 16, 7) in Cosmos Policy's min/max-normalized [-1, 1]
units -> trajectory, recorded as trajectory_units "normalized" with the statistics `--trajectory-stats` gives;
`value` (T,) is checked and not kept. Its chunk starts at the row's frame and steps one dataset frame at a time,
so the cache records trajectory_rate 1.

The trajectory's rate: with trajectory_fps (or --trajectory-fps) the cache records trajectory_rate =
trajectory_fps / the dataset's fps, and the policy's Align_K samples the trajectory at that rate (a 16-step
20 Hz trajectory on a 10 Hz dataset: every second step, the first 8 covering the chunk's 10 steps, the
rest marked invalid). Without either, the trajectory is stretched over the chunk (the paper's resampling).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from worldpilot.data.keymap import KEY_MAP_HELP
from worldpilot.data.normalize import NormalizationError, source_normalization, trajectory_units
from worldpilot.fileio import sha256_file
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.wam.cache import DTYPES, INDEX_FIELDS, PRIOR_FIELDS, CacheWriter, PriorCacheError

FORMATS = ("worldpilot", "worldpilot-release")
# the release's arrays, their per-frame shapes and the cache field each becomes (value: checked, not kept)
RELEASE_ARRAYS = {"future_image_latents": ((2, 16, 28, 28), "latent"), "action_chunk": ((16, 7), "trajectory"),
                  "value": ((), None)}
RELEASE_EPISODE = "episode_{:06d}.npz"
ARRAY_MAP_FIELDS = INDEX_FIELDS + PRIOR_FIELDS + ("meta",)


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


def parse_array_map(text: str | dict | None) -> dict[str, str]:
    """'latent=NAME,trajectory=NAME,...' (or a parsed dict) -> {cache field: the .npz array holding it}."""
    if not text:
        return {}
    pairs = text.items() if isinstance(text, dict) else (p.partition("=")[::2] for p in text.split(",") if p.strip())
    out: dict[str, str] = {}
    for field, name in pairs:
        field, name = field.strip(), name.strip()
        if field not in ARRAY_MAP_FIELDS or not name:
            raise PriorCacheError(f"--array-map: expected FIELD=ARRAY pairs with FIELD one of {list(ARRAY_MAP_FIELDS)}, "
                                  f"found {field!r}={name!r} in {text!r}")
        out[field] = name
    return out


def _source_files(src: Path, names: dict[str, str]) -> tuple[list[Path], dict]:
    meta_key = names.get("meta", "meta")
    if src.is_file():
        files = [src]
        with np.load(src, allow_pickle=False) as z:
            meta = json.loads(str(z[meta_key])) if meta_key in z.files else {}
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


def _file_index(path: Path, z, names: dict[str, str], start_of: dict[int, int]) -> np.ndarray:
    """The dataset's global frame index of each row of one .npz of the `worldpilot` format."""
    key = {f: names.get(f, f) for f in INDEX_FIELDS}
    if key["index"] in z.files:
        return z[key["index"]].astype(np.int64)
    if {key["episode_index"], key["frame_index"]} <= set(z.files):
        ep, fr = z[key["episode_index"]].astype(np.int64), z[key["frame_index"]].astype(np.int64)
        unknown = sorted(set(ep.tolist()) - set(start_of))
        if unknown:
            raise PriorCacheError(f"{path}: episode_index {unknown[:5]} not in the dataset")
        return np.asarray([start_of[int(e)] for e in ep], np.int64) + fr
    raise PriorCacheError(f"{path}: needs '{key['index']}' or '{key['episode_index']}' + '{key['frame_index']}' "
                          f"arrays (found {sorted(z.files)})")


def _locate_frames(files: list[Path], g_index: np.ndarray, start_of: dict[int, int], names: dict[str, str]):
    """Pass 1 of an import: which file and row hold each dataset frame (-1: none), and the fields with their
    per-frame shapes (the same in every file) -> (where_file, where_row, fields)."""
    where_file = np.full(len(g_index), -1, np.int64)
    where_row = np.zeros(len(g_index), np.int64)
    pos_of = {int(g): p for p, g in enumerate(g_index)}
    fields: dict[str, tuple[int, ...]] = {}
    for f_id, path in enumerate(files):
        with np.load(path, allow_pickle=False) as z:
            absent = [f"{f}={a}" for f, a in names.items() if f in PRIOR_FIELDS and a not in z.files]
            if absent:
                raise PriorCacheError(f"{path}: --array-map names {absent}, found arrays {sorted(z.files)}")
            present = {k: _frame_shape(k, z[names.get(k, k)].shape[1:]) for k in PRIOR_FIELDS
                       if names.get(k, k) in z.files}
            if not ({"latent", "trajectory"} & set(present)):
                raise PriorCacheError(f"{path}: holds neither 'latent' nor 'trajectory' (found {sorted(z.files)})")
            if fields and present != fields:
                raise PriorCacheError(f"{path}: fields/shapes {present} differ from the first file's {fields}")
            fields = present
            idx = _file_index(path, z, names, start_of)
        for row, g in enumerate(idx.tolist()):
            p = pos_of.get(g)
            if p is None:
                raise PriorCacheError(f"{path}: frame index {g} (row {row}) is not in the dataset")
            if where_file[p] >= 0:
                raise PriorCacheError(f"{path}: frame index {g} appears twice (also in {files[where_file[p]].name})")
            where_file[p], where_row[p] = f_id, row
    return where_file, where_row, fields


def _cache_header(meta: dict, files: list[Path], fields: dict[str, tuple[int, ...]], fingerprint: str,
                  num_frames: int, shard_size: int, root: Path | None = None) -> dict:
    """The prior cache's manifest header for an import: meta.json's entries (or their defaults), the fields
    found in `files`, and the files' names (relative to `root`, else bare) and combined sha256."""
    digest = hashlib.sha256("".join(sha256_file(p) for p in files).encode()).hexdigest()
    header = {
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
        "imported_from": {"files": [p.relative_to(root).as_posix() if root else p.name for p in files],
                          "sha256": digest},
    }
    if meta.get("trajectory_normalization") is not None:
        header["trajectory_normalization"] = meta["trajectory_normalization"]
    for key in ("latent_layout", "release"):
        if key in meta:
            header[key] = meta[key]
    try:  # the units every reader will apply (data/normalize.py), checked before anything is written
        trajectory_units(header)
    except NormalizationError as e:
        raise PriorCacheError(f"{files[0].parent}: {e}") from e
    return header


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


def read_trajectory_stats(path: str | Path) -> dict:
    """A JSON file of the statistics a WAM normalized its trajectory with (Cosmos Policy's dataset statistics:
    actions_min / actions_max) -> `source_normalization`'s dict, with the file's name and sha256."""
    path = Path(path)
    if not path.is_file():
        raise PriorCacheError(f"--trajectory-stats {path}: no such file")
    try:
        stats = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise PriorCacheError(f"--trajectory-stats {path}: not JSON ({e})") from e
    try:
        spec = source_normalization(stats, f"--trajectory-stats {path}")
    except NormalizationError as e:
        raise PriorCacheError(str(e)) from e
    return {**spec, "file": path.name, "sha256": sha256_file(path)}


# ---- the authors' release: CACHE/<dataset folder>/episode_XXXXXX.npz ---------------------------------------------
def release_folder(src: Path, dataset_root: Path | None, name: str | None) -> Path:
    """The folder of the release that holds the dataset's episodes: CACHE/NAME (`--release-dataset`), CACHE itself
    when it holds episode files, the subfolder named as the dataset's own folder, or the only subfolder."""
    if not src.is_dir():
        raise PriorCacheError(f"{src}: no such directory (--format worldpilot-release reads CACHE/<dataset>/"
                              f"episode_XXXXXX.npz)")
    if name is not None:
        if not (src / name).is_dir():
            raise PriorCacheError(f"{src}: no dataset folder {name!r} (--release-dataset); it has "
                                  f"{sorted(p.name for p in src.iterdir() if p.is_dir())}")
        return src / name
    if any(src.glob("episode_*.npz")):
        return src
    subs = sorted(p for p in src.iterdir() if p.is_dir() and any(p.glob("episode_*.npz")))
    own = [p for p in subs if dataset_root is not None and p.name == dataset_root.name]
    if own or len(subs) == 1:
        return (own or subs)[0]
    raise PriorCacheError(f"{src}: {len(subs)} dataset folders with episode files ({[p.name for p in subs]}), none "
                          f"named as the dataset's folder {getattr(dataset_root, 'name', None)!r}; pick one with "
                          "--release-dataset NAME")


def _npz_arrays(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{array name: (shape, dtype)} of an .npz, from each member's .npy header only (no array is read)."""
    out = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for member in zf.namelist():
                if not member.endswith(".npy"):
                    continue
                with zf.open(member) as f:
                    version = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                        np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(f)
                out[member[:-4]] = (tuple(shape), np.dtype(dtype))
    except (OSError, zipfile.BadZipFile, ValueError) as e:
        raise PriorCacheError(f"{path}: cannot be read as .npz ({e})") from e
    return out


def _check_release_file(path: Path, length: int) -> None:
    """Every array of the release present, float, with the documented per-frame shape and one row per frame."""
    arrays = _npz_arrays(path)
    for name, (shape, _) in RELEASE_ARRAYS.items():
        if name not in arrays:
            raise PriorCacheError(f"{path}: field {name!r} missing (found {sorted(arrays)})")
        found, dtype = arrays[name]
        if found[1:] != shape or len(found) != len(shape) + 1:
            expected = "(T" + "".join(f", {d}" for d in shape) + ")"
            raise PriorCacheError(f"{path}: field {name!r} has shape {found}, expected {expected}")
        if found[0] != length:
            raise PriorCacheError(f"{path}: field {name!r} has {found[0]} rows, expected {length} (one per frame of "
                                  "the dataset's episode)")
        if dtype.kind != "f":
            raise PriorCacheError(f"{path}: field {name!r} has dtype {dtype}, expected a float array")


def _load_release_file(path: Path, fields: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """One episode's arrays as cache fields (latent as camera tokens), refusing NaN or Inf anywhere."""
    out = {}
    with np.load(path, allow_pickle=False) as z:
        for name, (_, field) in RELEASE_ARRAYS.items():
            arr = z[name]
            bad = ~np.isfinite(arr)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise PriorCacheError(f"{path}: field {name!r} holds NaN or Inf ({int(bad.sum())} values, first in "
                                      f"row {row}); expected finite values")
            if field in fields:
                out[field] = arr.reshape(len(arr), *fields[field])
    return out


def _release_source(src: Path, dataset, release_dataset: str | None):
    """Pass 1 of a release import: its episode files in dataset order (each checked from its headers) and where
    every frame lies -> (files, where_file, where_row, fields, folder)."""
    folder = release_folder(src, getattr(dataset, "root", None), release_dataset)
    files = [folder / RELEASE_EPISODE.format(int(e["episode_index"])) for e in dataset.episodes]
    missing = [p for p in files if not p.is_file()]
    if missing:
        raise PriorCacheError(f"{folder}: {len(missing)} of {len(files)} episodes of the dataset have no file "
                              f"(first: {missing[0].name}, expected {missing[0]})")
    where_file, where_row = [], []
    for f_id, (path, e) in enumerate(zip(files, dataset.episodes)):
        length = int(e["dataset_to_index"]) - int(e["dataset_from_index"])
        _check_release_file(path, length)
        where_file.append(np.full(length, f_id))
        where_row.append(np.arange(length))
    (v, c, h, w), _ = RELEASE_ARRAYS["future_image_latents"]
    fields = {"latent": (v, c * h * w), "trajectory": RELEASE_ARRAYS["action_chunk"][0]}
    return files, np.concatenate(where_file), np.concatenate(where_row), fields, folder


def _release_meta(folder: Path, dataset, stats: dict) -> dict:
    """The meta.json a release import stands on: its units, rate and layout."""
    (v, c, h, w), _ = RELEASE_ARRAYS["future_image_latents"]
    return {"source": "cosmos-policy", "latent_space": "cosmos-vae", "trajectory_units": "normalized",
            "trajectory_normalization": stats, "trajectory_rate": 1.0,
            "latent_layout": f"{v} tokens, one per camera [wrist, primary], each its {c}x{h}x{w} latent flattened",
            "release": {"dataset": folder.name, "episodes": len(dataset.episodes)},
            "description": "World Pilot release: precomputed Cosmos Policy priors"}


# ---- both formats ------------------------------------------------------------------------------------------------
def _write_shards(writer: CacheWriter, frames, where_file, where_row, fields, load, progress: bool) -> None:
    """Pass 2: shard by shard, each gathered from the few files that hold its frames (two kept loaded);
    `load(f_id)` -> that file's fields, (rows, *per-frame shape)."""
    g_index, g_episode, g_frame = frames
    loaded: dict[int, dict[str, np.ndarray]] = {}

    def arrays_of(f_id: int) -> dict[str, np.ndarray]:
        if f_id not in loaded:
            if len(loaded) >= 2:
                loaded.pop(next(iter(loaded)))
            loaded[f_id] = load(f_id)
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
                out_arr[sel] = arrays_of(int(f_id))[name][where_row[rows][sel]]
            arrays[name] = out_arr
        writer.write_shard(shard, arrays)


def _with_overrides(meta: dict, overrides: dict) -> dict:
    meta = {**meta, **overrides}
    if "trajectory_fps" in overrides and "trajectory_rate" not in overrides:
        meta.pop("trajectory_rate", None)  # --trajectory-fps wins over a file's rate
    stats = overrides.get("trajectory_normalization")
    if stats is not None:
        if meta.get("trajectory_units", "normalized") != "normalized":
            raise PriorCacheError(f"--trajectory-stats {stats['file']}: says the trajectory is normalized, but "
                                  f"meta.json's trajectory_units is {meta['trajectory_units']!r}")
        meta["trajectory_units"] = "normalized"
    return meta


@dataclass(frozen=True)
class ImportRun:
    """One `worldpilot import-priors` run; its flags are derived from these fields (worldpilot/settings.py)."""

    src: str = setting(None, "a .npz file or a directory of .npz files (+ meta.json); with --format "
                             "worldpilot-release the release's cache directory (CACHE/<dataset>/episode_XXXXXX.npz)",
                       kind=str, required=True)
    data: str = setting(None, "the dataset (LeRobot) the priors belong to", kind=str, required=True)
    out: str = setting(None, "prior cache directory", kind=str, required=True)
    format: str = setting("worldpilot", "worldpilot: this project's arrays (docs/wam.md); worldpilot-release: the "
                                        "World Pilot authors' precomputed Cosmos Policy cache (docs/libero.md)",
                          choices=FORMATS)
    key_map: str | None = setting(None, KEY_MAP_HELP + "; the cache records the dataset as read through it",
                                  kind=str)
    array_map: str | None = setting(None, "FIELD=ARRAY,...: the .npz arrays holding latent, trajectory, "
                                          "trajectory_mask, image, index, episode_index, frame_index, meta under "
                                          "other names (--format worldpilot)", kind=str, metavar="FIELD=ARRAY,...")
    trajectory_stats: str | None = setting(None, "JSON of the statistics the trajectory was normalized with (Cosmos "
                                                 "Policy's dataset statistics: actions_min / actions_max); the "
                                                 "trajectory is then recorded as normalized with them; required by "
                                                 "--format worldpilot-release", kind=str, metavar="FILE")
    release_dataset: str | None = setting(None, "the release's dataset folder to read (default: the one named as "
                                                "--data's folder, or the only one)", kind=str, metavar="NAME")
    shard_size: int = setting(1024)
    source_name: str | None = setting(None, "override meta.json 'source'", kind=str)
    wam_hash: str | None = setting(None, "override meta.json 'wam_hash' (default: hash of the files)", kind=str)
    trajectory_fps: float | None = setting(None, "the trajectory's steps per second; the policy then samples it at "
                                                 "HZ / the dataset's fps steps per frame; default: meta.json's, else "
                                                 "stretch the trajectory over the chunk (the paper); not with "
                                                 "--format worldpilot-release (rate 1)", kind=float, metavar="HZ")
    no_progress: bool = setting(False)


_D = ImportRun()  # the defaults `import_priors` takes


def import_priors(src: str | Path, dataset, out: str | Path, shard_size: int = _D.shard_size,
                  meta_overrides: dict | None = None, progress: bool = True, fmt: str = _D.format,
                  array_map: str | dict | None = None, release_dataset: str | None = None) -> dict:
    """Write the priors in `src` (format `fmt`, module docstring) as a prior cache at `out`; returns the manifest
    header. meta_overrides: meta.json entries set from the command line (trajectory_normalization: the
    `read_trajectory_stats` dict)."""
    src, overrides = Path(src), dict(meta_overrides or {})
    if fmt not in FORMATS:
        raise PriorCacheError(f"--format: expected one of {list(FORMATS)}, found {fmt!r}")
    frames = dataset_frames(dataset)
    if fmt == "worldpilot-release":
        if array_map:
            raise PriorCacheError("--array-map: the release's arrays are fixed (future_image_latents, action_chunk); "
                                  "it applies to --format worldpilot")
        if "trajectory_fps" in overrides:
            raise PriorCacheError(f"--trajectory-fps {overrides['trajectory_fps']:g}: the release's action_chunk steps "
                                  "one dataset frame at a time (rate 1, recorded from the format itself); drop the flag")
        stats = overrides.pop("trajectory_normalization", None)
        if stats is None:
            raise PriorCacheError(f"{src}: the release's action_chunk is in Cosmos Policy's min/max-normalized [-1, 1] "
                                  "units, not this project's (the dataset's mean/std); give the statistics Cosmos "
                                  "normalized with: --trajectory-stats FILE (Cosmos Policy's dataset statistics JSON, "
                                  "actions_min / actions_max)")
        files, where_file, where_row, fields, folder = _release_source(src, dataset, release_dataset)
        meta = _with_overrides(_release_meta(folder, dataset, stats), overrides)
        root = src

        def load(f_id: int) -> dict[str, np.ndarray]:
            return _load_release_file(files[f_id], fields)
    else:
        names = parse_array_map(array_map)
        files, meta = _source_files(src, names)
        meta = _with_overrides(meta, overrides)
        start_of = {int(e["episode_index"]): int(e["dataset_from_index"]) for e in dataset.episodes}
        where_file, where_row, fields = _locate_frames(files, frames[0], start_of, names)  # pass 1
        missing = np.flatnonzero(where_file < 0)
        if len(missing):
            raise PriorCacheError(f"{src}: {len(missing)} of {len(frames[0])} dataset frames have no prior "
                                  f"(first: index {int(frames[0][missing[0]])}); every frame must be covered")
        root = None

        def load(f_id: int) -> dict[str, np.ndarray]:
            out = {}
            with np.load(files[f_id], allow_pickle=False) as z:
                for k, shape in fields.items():
                    arr = z[names.get(k, k)]
                    out[k] = arr.reshape(len(arr), *shape)  # a latent's middle dims flattened into tokens
            return out

    rate = trajectory_rate(meta, dataset.fps)
    header = _cache_header(meta, files, fields, dataset.fingerprint, len(frames[0]), shard_size, root)
    if rate is not None and "trajectory" in fields:  # Align_K's time grid (SteeringConfig.trajectory_rate)
        header.update(trajectory_rate=rate, trajectory_fps=meta.get("trajectory_fps"), dataset_fps=dataset.fps)
    writer = CacheWriter(out, header)
    _write_shards(writer, frames, where_file, where_row, fields, load, progress)
    writer.finalize()
    return writer.header


def add_arguments(parser: argparse.ArgumentParser):
    add_fields(parser, ImportRun)


def run(args) -> int:
    from worldpilot.data.reader import LeRobotDataset

    job = from_args(args, ImportRun)  # a parsed command line, or an ImportRun
    overrides = {k: v for k, v in (("source", job.source_name), ("wam_hash", job.wam_hash),
                                   ("trajectory_fps", job.trajectory_fps)) if v is not None}
    if job.trajectory_stats is not None:
        overrides["trajectory_normalization"] = read_trajectory_stats(job.trajectory_stats)
    # streaming: only the episodes and the fingerprint are read, no frame is decoded
    dataset = LeRobotDataset(job.data, key_map=job.key_map, streaming=True)
    header = import_priors(job.src, dataset, job.out, job.shard_size, overrides, progress=not job.no_progress,
                           fmt=job.format, array_map=job.array_map, release_dataset=job.release_dataset)
    shapes = ", ".join(f"{k} {tuple(v['shape'])}" for k, v in header["fields"].items() if k in PRIOR_FIELDS)
    rate = header.get("trajectory_rate")
    timing = ("" if "trajectory" not in header["fields"] else
              f"; trajectory sampled at {rate:g} steps per dataset frame" if rate is not None else
              "; trajectory stretched over the policy's chunk (no trajectory_fps given)")
    units = header.get("trajectory_units", "raw") if "trajectory" in header["fields"] else None
    how = {None: "", "raw": ", raw units"}.get(units, f", {units} units"
                                                      + (f" ({header['trajectory_normalization']['mode']} of "
                                                         f"{header['trajectory_normalization'].get('file')})"
                                                         if header.get("trajectory_normalization") else ""))
    print(f"prior cache {job.out}: {header['num_frames']} frames from {header['source']} ({shapes}){timing}{how}")
    return 0

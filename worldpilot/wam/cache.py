"""The prior cache: WAM priors for every frame of a dataset, sharded .npy files keyed by global frame index.

Layout (docs/wam.md):

    PRIORS/manifest.json                       what the cache holds and how it was made (below)
    PRIORS/shards/{field}-{shard:05d}.npy      one file per field and shard; rows = consecutive frames
    PRIORS/shards/{shard:05d}.done.json        written last: the shard's sha256 per file; "done" = present

Fields: index, episode_index, frame_index (int64, always) and any of latent (N, Nz, Cz) float32,
trajectory (N, Tw, Aw) float32, trajectory_mask (N, Tw) bool, image (N, V, H, W, 3) uint8.
Every file is written to a temporary name and moved into place (os.replace), so a killed writer
leaves either a finished shard or none; a finished shard is never rewritten. Shard i belongs to
rank i % WORLD_SIZE. When every shard is done the manifest gets "complete": true and the list of
shard checksums, and only then does `PriorCache` open it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from worldpilot.errors import UserError
from worldpilot.fileio import atomic_write, read_format_json, sha256_file, write_json
from worldpilot.types import WamPrior

FORMAT = "worldpilot-prior-cache"
VERSION = 1
INDEX_FIELDS = ("index", "episode_index", "frame_index")
PRIOR_FIELDS = ("latent", "trajectory", "trajectory_mask", "image", "uncertainty")
DTYPES = {"index": "int64", "episode_index": "int64", "frame_index": "int64", "latent": "float32",
          "trajectory": "float32", "trajectory_mask": "bool", "image": "uint8", "uncertainty": "float32"}
# manifest keys that do not take part in the resume check (everything else must match to resume)
VOLATILE = ("complete", "shards", "wam", "wam_dir")  # wam_dir: the WAM reference's key before issue 46


class PriorCacheError(UserError, RuntimeError):
    """The prior cache is missing, incomplete, damaged, or does not match what was asked for."""


def _write_npy(path: Path, arr: np.ndarray):
    atomic_write(path, lambda tmp: np.save(tmp, arr, allow_pickle=False))


def shard_path(root: Path, field: str, shard: int) -> Path:
    return root / "shards" / f"{field}-{shard:05d}.npy"


def done_path(root: Path, shard: int) -> Path:
    return root / "shards" / f"{shard:05d}.done.json"


def read_manifest(root: str | Path) -> dict:
    hint = f"is {root} a prior cache? `worldpilot precompute` or `worldpilot import-priors` writes one"
    return read_format_json(Path(root) / "manifest.json", FORMAT, PriorCacheError, hint, version=VERSION)


class CacheWriter:
    """Writes a cache shard by shard. `header` is the manifest less shards/complete; it must hold
    num_frames, shard_size and fields {name: {"shape": per-frame shape, "dtype"}}."""

    def __init__(self, root: str | Path, header: dict):
        self.root = Path(root)
        self.header = {"format": FORMAT, "version": VERSION, **header}
        for name, spec in self.header["fields"].items():
            if name not in INDEX_FIELDS + PRIOR_FIELDS:
                raise PriorCacheError(f"cache field {name!r}: expected one of {INDEX_FIELDS + PRIOR_FIELDS}")
            spec["shape"] = [int(s) for s in spec["shape"]]
            spec.setdefault("dtype", DTYPES[name])
        for name in INDEX_FIELDS:
            self.header["fields"].setdefault(name, {"shape": [], "dtype": "int64"})
        (self.root / "shards").mkdir(parents=True, exist_ok=True)
        path = self.root / "manifest.json"
        if path.is_file():  # resuming: the cache must be the same cache
            old = {k: v for k, v in read_manifest(self.root).items() if k not in VOLATILE}
            new = {k: v for k, v in json.loads(json.dumps(self.header)).items() if k not in VOLATILE}
            for key in sorted(set(old) | set(new)):
                if old.get(key) != new.get(key):
                    raise PriorCacheError(f"{path}: cannot resume into this cache — field {key!r} is "
                                          f"{old.get(key)!r} there but {new.get(key)!r} now; use a new --out")
        else:
            write_json(path, {**self.header, "complete": False, "shards": []})

    @property
    def num_shards(self) -> int:
        n, s = self.header["num_frames"], self.header["shard_size"]
        return (n + s - 1) // s

    def rows(self, shard: int) -> range:
        s = self.header["shard_size"]
        return range(shard * s, min((shard + 1) * s, self.header["num_frames"]))

    def is_done(self, shard: int) -> bool:
        return done_path(self.root, shard).is_file()

    def write_shard(self, shard: int, arrays: dict[str, np.ndarray]):
        if self.is_done(shard):
            raise PriorCacheError(f"shard {shard} of {self.root} is finished; it is never rewritten")
        n = len(self.rows(shard))
        fields = self.header["fields"]
        if set(arrays) != set(fields):
            raise PriorCacheError(f"shard {shard}: fields {sorted(arrays)}, expected {sorted(fields)}")
        checksums = {}
        for name, arr in arrays.items():
            want = (n, *fields[name]["shape"])
            arr = np.ascontiguousarray(arr, dtype=fields[name]["dtype"])
            if arr.shape != want:
                raise PriorCacheError(f"shard {shard} field {name!r}: expected shape {want}, found {arr.shape}")
            path = shard_path(self.root, name, shard)
            _write_npy(path, arr)
            checksums[path.name] = sha256_file(path)
        write_json(done_path(self.root, shard), {"shard": shard, "rows": n, "files": checksums})

    def finalize(self) -> bool:
        """Mark the cache complete if every shard is done (any rank may call it; the result is the same)."""
        if not all(self.is_done(s) for s in range(self.num_shards)):
            return False
        shards = [json.loads(done_path(self.root, s).read_text()) for s in range(self.num_shards)]
        write_json(self.root / "manifest.json", {**self.header, "complete": True, "shards": shards})
        for tmp in (self.root / "shards").glob("*.tmp*"):  # leftovers of killed writers; no shard is in flight now
            tmp.unlink(missing_ok=True)
        return True


class PriorCache:
    """Read side. `expect` maps manifest keys to required values (None = don't care), e.g.
    expect=dict(dataset_fingerprint=ds.fingerprint, wam_hash=wam.hash, steps=5, latent_step=5).
    Shards are memory-mapped; each file's checksum is verified once, on first use (verify="lazy"; the
    small index files are read, so verified, at open), all at open (verify="open"), or never ("none")."""

    def __init__(self, root: str | Path, expect: dict | None = None, verify: str = "lazy"):
        if verify not in ("lazy", "open", "none"):
            raise ValueError(f"PriorCache.verify: expected 'lazy', 'open' or 'none', found {verify!r}")
        self.root = Path(root)
        self.manifest = m = read_manifest(self.root)
        self.verify = verify
        if not m.get("complete"):
            done = {int(p.name.split(".")[0]) for p in (self.root / "shards").glob("*.done.json")}
            n = (m["num_frames"] + m["shard_size"] - 1) // m["shard_size"]
            missing = sorted(set(range(n)) - done)
            raise PriorCacheError(f"{self.root}: incomplete — shards {missing[:10]}{'…' if len(missing) > 10 else ''}"
                                  f" of {n} are not finished; re-run the same command to resume")
        for key, want in (expect or {}).items():
            if want is None:
                continue
            if key not in m:
                raise PriorCacheError(f"{self.root}/manifest.json: has no field {key!r} (asked for {want!r})")
            if m[key] != want:
                raise PriorCacheError(f"{self.root}/manifest.json: field {key!r} is {m[key]!r}, expected {want!r} — "
                                      "the cache was made for another dataset, WAM or setting; re-run precompute")
        self.fields = {k: v for k, v in m["fields"].items() if k in PRIOR_FIELDS}
        self.shard_size, self.num_frames = m["shard_size"], m["num_frames"]
        self._shards = m["shards"]
        self._arrays: dict[tuple[str, int], np.ndarray] = {}
        self._verified: set[tuple[int, str]] = set()  # (shard, file name) checked
        if verify == "open":
            for s in range(len(self._shards)):
                self._verify(s)
        self.index = np.concatenate([self._load("index", s) for s in range(len(self._shards))])
        self._order = np.argsort(self.index, kind="stable")
        self._sorted = self.index[self._order]

    def __len__(self) -> int:
        return self.num_frames

    def shape(self, field: str) -> tuple[int, ...] | None:
        return tuple(self.fields[field]["shape"]) if field in self.fields else None

    def _verify(self, shard: int, field: str | None = None):
        """Check one file of a shard (or all of them) against the sha256 its .done marker recorded."""
        if self.verify == "none":
            return
        names = [shard_path(self.root, f, shard).name for f in ([field] if field else self.manifest["fields"])]
        for name in names:
            if (shard, name) in self._verified:
                continue
            path = self.root / "shards" / name
            digest = self._shards[shard]["files"].get(name)
            if not path.is_file():
                raise PriorCacheError(f"{path}: missing (shard {shard}); delete {done_path(self.root, shard).name} "
                                      "and re-run to rebuild the shard")
            if digest is None or sha256_file(path) != digest:
                raise PriorCacheError(f"{path}: checksum mismatch (shard {shard} is damaged or was modified); delete "
                                      f"{done_path(self.root, shard).name} and re-run to rebuild the shard")
            self._verified.add((shard, name))

    def _load(self, field: str, shard: int) -> np.ndarray:
        key = (field, shard)
        if key not in self._arrays:
            self._verify(shard, field)
            path = shard_path(self.root, field, shard)
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise PriorCacheError(f"{path}: cannot be read ({e}) — shard {shard} is damaged") from e
            want = (self._shards[shard]["rows"], *self.manifest["fields"][field]["shape"])
            if arr.shape != want:
                raise PriorCacheError(f"{path}: shape {arr.shape}, expected {want} (shard {shard} is damaged)")
            self._arrays[key] = arr
        return self._arrays[key]

    def rows_of(self, indices) -> np.ndarray:
        """Cache rows of the given global frame indices; raises naming the first one that is not cached."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        pos = np.searchsorted(self._sorted, idx).clip(0, len(self._sorted) - 1)
        bad = self._sorted[pos] != idx
        if bad.any():
            raise PriorCacheError(f"{self.root}: frame index {int(idx[bad][0])} is not in the cache "
                                  f"({int(bad.sum())} of {len(idx)} missing; cache holds {self.num_frames} frames)")
        return self._order[pos]

    def get_numpy(self, indices, fields=None) -> dict[str, np.ndarray]:
        rows = self.rows_of(indices)
        names = [f for f in (fields or self.fields) if f in self.fields]
        shard, offset = rows // self.shard_size, rows % self.shard_size
        out = {f: np.empty((len(rows), *self.fields[f]["shape"]), dtype=self.fields[f]["dtype"]) for f in names}
        for s in np.unique(shard):
            sel = shard == s
            for f in names:
                out[f][sel] = self._load(f, int(s))[offset[sel]]
        return out

    def get(self, indices, fields=None) -> WamPrior:
        """The priors of the given global frame indices, batched as a WamPrior of torch tensors."""
        arrays = self.get_numpy(indices, fields)
        return WamPrior(**{f: torch.from_numpy(a) for f, a in arrays.items()})

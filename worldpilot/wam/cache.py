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

The manifest is read as a `PriorRecord` (`read_prior_record`), checked field by field: an error names the file, the
field, what it expects and what it found. Its `header` is the manifest as written (what made the cache: source,
dataset_fingerprint, wam_hash, ...); the keys that say what its priors mean (the WAM and its schedule, the
trajectory's rate, whether the WAM saw actions) are typed properties, with the defaults of a cache written before
the key.
"""

from __future__ import annotations

import json
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from worldpilot.errors import UserError
from worldpilot.fileio import atomic_write, read_format_json, sha256_file, write_json
from worldpilot.types import WamPrior
from worldpilot.wam.common import recorded_wam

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


def _integer(v, least: int = 0) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= least


@dataclass(frozen=True)
class CacheField:
    """One field of a cache: the shape of a frame's row and its dtype."""

    shape: tuple[int, ...]
    dtype: str


@dataclass(frozen=True)
class ShardRecord:
    """A finished shard, as its .done marker says (the manifest of a complete cache lists them all)."""

    shard: int
    rows: int
    files: dict[str, str]  # file name -> sha256


@dataclass(frozen=True)
class PriorRecord:
    """A prior cache's manifest.json, checked: `num_frames` rows in shards of `shard_size`, `fields`
    {name: CacheField}, `complete` and its `shards`; `header` the manifest as written (every other key: what made
    the cache). `where` names the file in the errors."""

    num_frames: int
    shard_size: int
    fields: dict[str, CacheField]
    complete: bool
    shards: tuple[ShardRecord, ...]
    header: dict
    where: str = field(default="manifest.json", compare=False)

    @classmethod
    def from_dict(cls, m: dict, where: str = "manifest.json") -> PriorRecord:
        """The record of a manifest as read (format and version checked)."""
        def bad(name: str, expected: str, found):
            found = found if isinstance(found, (int, float, str, bool, type(None))) else type(found).__name__
            raise PriorCacheError(f"{where}: field {name!r}: expected {expected}, found {found!r}")

        for name, least in (("num_frames", 0), ("shard_size", 1)):
            if not _integer(m.get(name), least):
                bad(name, f"an integer >= {least}", m.get(name))
        specs = m.get("fields")
        if not isinstance(specs, dict) or "index" not in specs:
            bad("fields", "a mapping of field names to {shape, dtype}, with 'index'", specs)
        fields = {}
        for name, spec in specs.items():
            if name not in INDEX_FIELDS + PRIOR_FIELDS:
                bad(f"fields.{name}", f"a field named one of {list(INDEX_FIELDS + PRIOR_FIELDS)}", name)
            shape = spec.get("shape") if isinstance(spec, dict) else None
            if not isinstance(shape, list) or not all(_integer(d) for d in shape):
                bad(f"fields.{name}.shape", "a list of sizes (integers >= 0)", shape)
            try:
                dtype = np.dtype(spec.get("dtype", DTYPES[name])).name
            except TypeError:
                bad(f"fields.{name}.dtype", "a numpy dtype name", spec.get("dtype"))
            fields[name] = CacheField(tuple(int(d) for d in shape), dtype)
        complete = m.get("complete", False)
        if not isinstance(complete, bool):
            bad("complete", "true or false", complete)
        listed = m.get("shards", [])
        if not isinstance(listed, list):
            bad("shards", "a list of finished shards", listed)
        shards = []
        for i, sh in enumerate(listed):
            if not isinstance(sh, dict) or sh.get("shard") != i or not _integer(sh.get("rows")) \
                    or not isinstance(sh.get("files"), dict):
                bad(f"shards[{i}]", f"{{shard: {i}, rows, files}}", sh)
            shards.append(ShardRecord(i, int(sh["rows"]), dict(sh["files"])))
        n = (m["num_frames"] + m["shard_size"] - 1) // m["shard_size"]
        if complete and (len(shards) != n or sum(sh.rows for sh in shards) != m["num_frames"]):
            bad("shards", f"{n} shards of {m['num_frames']} rows in all (the cache is complete)",
                f"{len(shards)} of {sum(sh.rows for sh in shards)}")
        rec = cls(int(m["num_frames"]), int(m["shard_size"]), fields, complete, tuple(shards), m, where)
        for key in ("steps", "latent_step"):
            if m.get(key) is not None and not _integer(m[key], 1):
                bad(key, "an integer >= 1 (the WAM's denoising steps)", m[key])
        if m.get("uncertainty_draws") is not None and not _integer(m["uncertainty_draws"]):
            bad("uncertainty_draws", "an integer >= 0", m["uncertainty_draws"])
        rate = m.get("trajectory_rate")
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, numbers.Real) or not rate > 0):
            bad("trajectory_rate", "a positive number of trajectory steps per dataset step, or null", rate)
        if not isinstance(m.get("action_free", False), bool):
            bad("action_free", "true or false", m.get("action_free"))
        if rec.wam is not None and not isinstance(rec.wam, str):
            bad("wam", "a WAM directory or address (a string) or null", rec.wam)
        return rec

    @property
    def num_shards(self) -> int:
        return (self.num_frames + self.shard_size - 1) // self.shard_size

    @property
    def prior_fields(self) -> dict[str, CacheField]:
        """The fields that hold priors (not the frame indices)."""
        return {k: v for k, v in self.fields.items() if k in PRIOR_FIELDS}

    @property
    def source(self) -> str | None:
        """What made the priors: "tiny-wam" (`precompute`), "external" (`import-priors`), a control's name, ..."""
        return self.header.get("source")

    @property
    def wam(self):
        """The WAM reference the cache was made by (`wam`, or `wam_dir` before issue 46), informational; or None."""
        return recorded_wam(self.header)

    @property
    def wam_hash(self) -> str | None:
        return self.header.get("wam_hash")

    @property
    def steps(self) -> int | None:
        """The WAM's denoising steps: 5 for a cache written before the key; None where an import did not say."""
        return self.header.get("steps", 5)

    @property
    def latent_step(self) -> int | None:
        """The denoising step whose latent the cache holds: 5 for a cache written before the key; None where an
        import did not say."""
        return self.header.get("latent_step", 5)

    @property
    def uncertainty_draws(self) -> int:
        return int(self.header.get("uncertainty_draws") or 0)

    @property
    def action_free(self) -> bool:
        """Whether the WAM predicted no trajectory (a cache that does not say: when it holds none)."""
        return bool(self.header.get("action_free", "trajectory" not in self.fields))

    @property
    def trajectory_rate(self) -> float | None:
        """Trajectory steps per dataset step: 1 for the tiny WAM's (it predicts at the control rate), else the
        manifest's (None: an external trajectory that is stretched)."""
        return 1.0 if self.source == "tiny-wam" else self.header.get("trajectory_rate")


def read_prior_record(root: str | Path) -> PriorRecord:
    """The checked record of the prior cache `root`'s manifest.json (a PriorCacheError names what is wrong)."""
    hint = f"is {root} a prior cache? `worldpilot precompute` or `worldpilot import-priors` writes one"
    path = Path(root) / "manifest.json"
    return PriorRecord.from_dict(read_format_json(path, FORMAT, PriorCacheError, hint, version=VERSION), str(path))


def read_manifest(root: str | Path) -> dict:
    """The prior cache `root`'s manifest.json as written, checked (`read_prior_record(root).header`)."""
    return read_prior_record(root).header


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
        self.record = rec = read_prior_record(self.root)
        self.manifest = m = rec.header  # as written: what made the cache (`expect`'s keys among them)
        self.verify = verify
        if not rec.complete:
            done = {int(p.name.split(".")[0]) for p in (self.root / "shards").glob("*.done.json")}
            n = rec.num_shards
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
        self.fields = rec.prior_fields  # {name: CacheField}
        self.shard_size, self.num_frames = rec.shard_size, rec.num_frames
        self._shards = rec.shards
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
        return self.fields[field].shape if field in self.fields else None

    def _verify(self, shard: int, field: str | None = None):
        """Check one file of a shard (or all of them) against the sha256 its .done marker recorded."""
        if self.verify == "none":
            return
        names = [shard_path(self.root, f, shard).name for f in ([field] if field else self.record.fields)]
        for name in names:
            if (shard, name) in self._verified:
                continue
            path = self.root / "shards" / name
            digest = self._shards[shard].files.get(name)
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
            want = (self._shards[shard].rows, *self.record.fields[field].shape)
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
        out = {f: np.empty((len(rows), *self.fields[f].shape), dtype=self.fields[f].dtype) for f in names}
        for s in np.unique(shard):
            sel = shard == s
            for f in names:
                out[f][sel] = self._load(f, int(s))[offset[sel]]
        return out

    def get(self, indices, fields=None) -> WamPrior:
        """The priors of the given global frame indices, batched as a WamPrior of torch tensors."""
        arrays = self.get_numpy(indices, fields)
        return WamPrior(**{f: torch.from_numpy(a) for f, a in arrays.items()})

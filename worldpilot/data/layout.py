"""The LeRobot v3.0 layout (docs/data.md), as the reader and the writer share it: the file paths and size limits,
the metadata of a dataset (`Meta`, read by `read_meta`, v3.0 and v2.x), the safe readers of its JSON and parquet
files, and `DatasetError`, which names the file that is missing, truncated or inconsistent."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from worldpilot.data.stats import aggregate_stats, stats_from_json, stats_to_json
from worldpilot.errors import UserError

CODEBASE_VERSION = "v3.0"
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
JSON_INDENT = 4  # meta/*.json indented as LeRobot writes them
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's default; info.json's "chunks_size" overrides it)
CAMERA_DTYPES = ("video", "image")


class DatasetError(UserError):
    """A dataset file is missing, truncated or inconsistent; the message names the file."""


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: not valid JSON (truncated or corrupted?): {err}") from None


def read_jsonl(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: not valid JSON lines (truncated or corrupted?): {err}") from None


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.exists():
        raise DatasetError(f"{path}: missing")
    try:
        with pq.ParquetFile(path) as f:  # not pq.read_table: that imports pyarrow.dataset (~1 s)
            missing = [c for c in columns or [] if c not in f.schema_arrow.names]
            if missing:
                raise DatasetError(f"{path}: missing columns {missing}")
            return f.read(columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{path}: unreadable parquet (truncated or corrupted?): {err}") from None


def to_numpy(column: pa.ChunkedArray, path: Path, name: str) -> np.ndarray:
    """Scalar column -> (N,); fixed or equal-length list column -> (N, n)."""
    col = column.combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        n = len(col)
        if n and flat.size % n:
            raise DatasetError(f"{path}: column {name!r} has rows of different lengths")
        return flat.reshape(n, -1 if n else 0)
    return col.to_numpy(zero_copy_only=False)


@dataclass
class Meta:
    """The metadata of one dataset, the same shape whichever version wrote it."""

    root: Path
    info: dict
    tasks: dict[str, int]  # instruction -> task_index
    episode_rows: list[dict]  # finished episodes, by episode_index; v3 rows are meta/episodes rows verbatim
    version: str = field(init=False)

    def __post_init__(self):
        self.version = str(self.info.get("codebase_version", ""))

    @property
    def v3(self) -> bool:
        return self.version.startswith("v3")

    def data_file(self, row: dict) -> Path:
        if self.v3:
            return self.root / self.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                             file_index=row["data/file_index"])
        ep = row["episode_index"]
        return self.root / self.info["data_path"].format(episode_chunk=ep // self.info.get("chunks_size", CHUNKS_SIZE),
                                                         episode_index=ep)

    def video_file(self, row: dict, key: str) -> tuple[Path, float]:
        """The mp4 holding `key` for episode `row`, and the episode's start time in it."""
        if self.v3:
            path = self.info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                  file_index=row[f"videos/{key}/file_index"])
            return self.root / path, float(row[f"videos/{key}/from_timestamp"])
        ep = row["episode_index"]
        path = self.info["video_path"].format(episode_chunk=ep // self.info.get("chunks_size", CHUNKS_SIZE),
                                              video_key=key, episode_index=ep)
        return self.root / path, 0.0

    def read_episodes(self, rows: list[dict], columns: list[str]) -> list[pa.Table]:
        """One table per row, in frame order, each file read once; row counts checked against `length`."""
        by_file: dict[Path, list[int]] = {}
        for j, row in enumerate(rows):
            by_file.setdefault(self.data_file(row), []).append(j)
        out: list[pa.Table | None] = [None] * len(rows)
        need = list(dict.fromkeys([*columns, "episode_index", "frame_index"]))
        for path, js in by_file.items():
            table = read_parquet(path, need)
            eps = table.column("episode_index").to_numpy()
            for j in js:
                ep = rows[j]["episode_index"]
                take = np.flatnonzero(eps == ep)
                part = table.take(take)
                part = part.take(np.argsort(part.column("frame_index").to_numpy(), kind="stable"))
                if part.num_rows != rows[j]["length"]:
                    raise DatasetError(f"{path}: episode {ep} has {part.num_rows} rows, its metadata says "
                                       f"{rows[j]['length']} (truncated or mixed-up file?)")
                out[j] = part.select(columns)
        return out

    def load_numeric(self) -> list[dict[str, np.ndarray]]:
        """Per finished episode, every non-camera feature as numpy (what the writer needs to resume)."""
        feats = self.info["features"]
        keys = [k for k, f in feats.items() if f["dtype"] not in CAMERA_DTYPES]
        tables = self.read_episodes(self.episode_rows, keys)
        return [{k: to_numpy(t.column(k), self.data_file(r), k) for k in keys}
                for t, r in zip(tables, self.episode_rows)]

    def stats(self) -> dict | None:
        path = self.root / "meta" / "stats.json"
        if path.exists():
            return stats_from_json(read_json(path))
        per_ep: dict[str, list[dict]] = {}
        if self.v3:
            for j, row in enumerate(self.episode_rows):
                for col, v in row.items():
                    if col.startswith("stats/"):
                        feat, stat = col[len("stats/"):].rsplit("/", 1)
                        per_ep.setdefault(feat, [{} for _ in self.episode_rows])[j][stat] = np.asarray(v)
        elif (self.root / "meta" / "episodes_stats.jsonl").exists():
            lines = read_jsonl(self.root / "meta" / "episodes_stats.jsonl")
            for line in lines:
                for feat, st in line["stats"].items():
                    per_ep.setdefault(feat, []).append({k: np.asarray(v) for k, v in st.items()})
        if not per_ep:
            return None
        return stats_from_json(stats_to_json({f: aggregate_stats(s) for f, s in per_ep.items()}))


def read_meta(root) -> Meta:
    """info.json, tasks and the finished episodes of a dataset (v3.0; v2.x via meta/*.jsonl)."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    info = read_json(info_path)
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DatasetError(f"{info_path}: no {key!r} entry")
    version = str(info.get("codebase_version", ""))
    total = int(info.get("total_episodes", 0))
    if version.startswith("v3"):
        rows = []
        if total:
            files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise DatasetError(f"{root / 'meta/episodes'}: no episode metadata, info.json says {total} episodes")
            for path in files:
                rows += read_parquet(path).to_pylist()
            rows.sort(key=lambda r: r["episode_index"])
            rows = rows[:total]  # info.json is the commit point: later rows are an interrupted flush
            if len(rows) < total:
                raise DatasetError(f"{root / 'meta/episodes'}: {len(rows)} episodes, info.json says {total}")
        tasks_path = root / "meta" / "tasks.parquet"
        tasks = {}
        if total:
            df = read_parquet(tasks_path).to_pandas()
            names = df["task"] if "task" in df.columns else df.index
            tasks = {str(t): int(i) for t, i in zip(names, df["task_index"])}
    elif version.startswith("v2"):
        rows = read_jsonl(root / "meta" / "episodes.jsonl")[:total] if total else []
        start = 0
        for r in rows:
            r["dataset_from_index"], r["dataset_to_index"] = start, start + r["length"]
            start += r["length"]
        tasks = {str(t["task"]): int(t["task_index"]) for t in read_jsonl(root / "meta" / "tasks.jsonl")}
    else:
        raise DatasetError(f"{info_path}: unsupported codebase_version {version!r} (expected v3.0 or v2.x)")
    return Meta(root, info, tasks, rows)


def split_file_number(flat: int) -> tuple[int, int]:
    """Flat file number -> (chunk_index, file_index), at most CHUNKS_SIZE files per chunk."""
    return flat // CHUNKS_SIZE, flat % CHUNKS_SIZE


def arrow_column(x: np.ndarray, shape: list[int]) -> pa.Array:
    """(N,) or (N, n) numpy -> scalar column for shape [1], fixed_size_list<dtype>[n] otherwise."""
    if list(shape) == [1]:
        return pa.array(x.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), int(shape[0]))

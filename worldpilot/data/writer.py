"""Writing LeRobot v3.0 datasets (layout: docs/data.md), crash-safe and resumable.

`LeRobotWriter` buffers finished episodes and flushes every `flush_every` of them into a NEW data
parquet and NEW mp4 per camera (file-000, file-001, ...), then rewrites the metadata, each file
through tmp + os.replace with `meta/info.json` last. info.json is the commit point: its
`total_episodes` says which episodes are finished, readers ignore anything beyond it, and
`LeRobotWriter.open` deletes the leftovers of an interrupted flush. `finalize` merges the files
losslessly back into file-000 within LeRobot's size limits (`data/consolidate.py`). The writer and the reader
(`data/reader.py`) share the layout (`data/layout.py`) and the codecs (`data/video.py`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Self

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from worldpilot.data import layout
from worldpilot.data.consolidate import consolidate
from worldpilot.data.layout import DatasetError, arrow_column, read_meta, split_file_number
from worldpilot.data.stats import STAT_KEYS, aggregate_stats, compute_stats, sample_indices, stats_to_json
from worldpilot.data.video import CODECS, encode_png, encode_video
from worldpilot.fileio import atomic_write, write_json

__all__ = ["CODECS", "LeRobotWriter", "encode_video"]


class LeRobotWriter:
    """Episode-by-episode writer: `create` or `open`, then `add_frame`... `save_episode(task)`, `finalize()`."""

    def __init__(self, root: Path, info: dict, tasks: dict[str, int], episodes: list[dict],
                 numeric: list[dict[str, np.ndarray]], codec: str, flush_every: int):
        self.root, self.info, self.tasks, self.episodes = root, info, tasks, episodes
        self.codec, self.flush_every = codec, max(1, int(flush_every))
        self._numeric = numeric  # per committed episode: non-camera feature -> (T, ...) array
        self._pending: list[dict] = []  # finished, not yet flushed
        self._frames: list[dict] = []  # the episode being recorded
        self._closed = False
        self._committed = len(episodes)  # episodes info.json on disk counts
        feats = info["features"]
        self.camera_keys = [k for k, f in feats.items() if f["dtype"] in layout.CAMERA_DTYPES]
        self.video_keys = [k for k in self.camera_keys if feats[k]["dtype"] == "video"]
        self.user_keys = [k for k in feats if k not in layout.DEFAULT_FEATURES]

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, root, fps: int, features: dict, robot_type: str = "worldpilot_tabletop", use_videos: bool = True,
               codec: str = "libsvtav1", flush_every: int = 10, resume: bool = False) -> LeRobotWriter:
        """New dataset at `root` (must be absent or empty); with `resume=True` an existing one is continued.

        features: {name: {"dtype", "shape", "names"}}; camera features have dtype "video" or "image" and
        shape (H, W, 3) and are stored as mp4 when `use_videos`, as PNG structs in the parquet otherwise.
        """
        root = Path(root)
        if (root / "meta" / "info.json").exists():
            if not resume:
                raise FileExistsError(f"{root} already holds a dataset; use LeRobotWriter.open(root) to continue it")
            writer = cls.open(root, flush_every=flush_every)
            writer._check_same(fps, features, use_videos)
            return writer
        if root.exists() and any(root.iterdir()):
            raise FileExistsError(f"{root} exists and is not an empty directory")
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
        feats = {}
        for name, ft in features.items():
            if name in layout.DEFAULT_FEATURES:
                raise ValueError(f"feature {name!r} is written by the writer itself")
            ft = {"dtype": ft["dtype"], "shape": [int(s) for s in ft["shape"]], "names": ft.get("names")}
            if ft["dtype"] in layout.CAMERA_DTYPES:
                h, w, c = ft["shape"]
                if c != 3:
                    raise ValueError(f"camera feature {name!r} must have shape (H, W, 3), got {ft['shape']}")
                ft["dtype"] = "video" if use_videos else "image"
                ft["names"] = ft["names"] or ["height", "width", "channels"]
                if use_videos:
                    ft["info"] = {"video.height": h, "video.width": w, "video.codec": CODECS[codec],
                                  "video.pix_fmt": "yuv420p", "video.fps": fps, "video.channels": 3,
                                  "has_audio": False}
            elif len(ft["shape"]) != 1:
                raise ValueError(f"feature {name!r}: only 1-D vectors and cameras are supported, got {ft['shape']}")
            feats[name] = ft
        info = {
            "codebase_version": layout.CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": 0, "total_frames": 0,
            "total_tasks": 0, "chunks_size": layout.CHUNKS_SIZE, "data_files_size_in_mb": layout.DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": layout.VIDEO_FILES_SIZE_IN_MB, "fps": int(fps), "splits": {},
            "data_path": layout.DATA_PATH, "video_path": layout.VIDEO_PATH if use_videos and any(
                f["dtype"] == "video" for f in feats.values()) else None,
            "features": {**feats, **layout.DEFAULT_FEATURES},
        }
        root.mkdir(parents=True, exist_ok=True)
        write_json(root / "meta" / "info.json", info, indent=layout.JSON_INDENT)
        return cls(root, info, {}, [], [], codec, flush_every)

    @classmethod
    def open(cls, root, flush_every: int = 10) -> LeRobotWriter:
        """Continue a v3.0 dataset after its last finished episode, removing leftovers of an interrupted flush."""
        root = Path(root)
        meta = read_meta(root)
        info = meta.info
        if info.get("codebase_version") != layout.CODEBASE_VERSION:
            raise DatasetError(f"{root / 'meta/info.json'}: can only append to {layout.CODEBASE_VERSION}, "
                               f"found {info.get('codebase_version')!r}")
        video_codec = next((f["info"].get("video.codec") for f in info["features"].values()
                            if f["dtype"] == "video" and "info" in f), "av1")
        codec = {v: k for k, v in CODECS.items()}.get(video_codec, "libsvtav1")
        numeric = meta.load_numeric()
        writer = cls(root, info, dict(meta.tasks), meta.episode_rows, numeric, codec, flush_every)
        writer._remove_unreferenced()
        writer._commit()
        return writer

    def _check_same(self, fps: int, features: dict, use_videos: bool) -> None:
        mine = {k: (f["shape"], f["dtype"] in layout.CAMERA_DTYPES) for k, f in self.info["features"].items()
                if k not in layout.DEFAULT_FEATURES}
        theirs = {k: ([int(s) for s in f["shape"]], f["dtype"] in layout.CAMERA_DTYPES) for k, f in features.items()}
        if mine != theirs or int(fps) != self.info["fps"] or bool(self.video_keys) != (
                use_videos and any(c for _, c in theirs.values())):
            raise DatasetError(f"{self.root / 'meta/info.json'}: existing dataset has fps={self.info['fps']} and "
                               f"features {mine}; asked to continue with fps={fps} and {theirs}")

    # ------------------------------------------------------------------ recording
    @property
    def num_episodes(self) -> int:
        return len(self.episodes) + len(self._pending)

    @property
    def num_frames(self) -> int:
        return sum(e["length"] for e in self.episodes) + sum(p["length"] for p in self._pending)

    def add_frame(self, frame: dict) -> None:
        """One time step: every user feature, vectors (n,) and camera images (H, W, 3) uint8."""
        if self._closed:
            raise RuntimeError("writer is finalized")
        feats = self.info["features"]
        if set(frame) != set(self.user_keys):
            raise ValueError(f"frame keys {sorted(frame)} != dataset features {sorted(self.user_keys)}")
        out = {}
        for k in self.user_keys:
            ft, v = feats[k], np.asarray(frame[k])
            if ft["dtype"] in layout.CAMERA_DTYPES:
                if v.dtype != np.uint8 or list(v.shape) != ft["shape"]:
                    raise ValueError(f"{k}: expected uint8 {tuple(ft['shape'])}, got {v.dtype} {v.shape}")
            else:
                v = v.astype(ft["dtype"]).reshape(-1)
                if list(v.shape) != ft["shape"]:
                    raise ValueError(f"{k}: expected shape {tuple(ft['shape'])}, got {v.shape}")
            out[k] = v
        self._frames.append(out)

    def clear_episode(self) -> None:
        """Drop the frames of the episode being recorded (a failed rollout)."""
        self._frames = []

    def save_episode(self, task: str) -> int:
        """Close the episode being recorded under instruction `task`; returns its episode_index."""
        if not self._frames:
            raise ValueError("save_episode() with no frames; call add_frame() first")
        n, ep, start = len(self._frames), self.num_episodes, self.num_frames
        task_index = self.tasks.setdefault(task, len(self.tasks))
        data = {k: np.stack([f[k] for f in self._frames]) for k in self.user_keys}
        data["timestamp"] = (np.arange(n) / self.info["fps"]).astype(np.float32)
        data["frame_index"] = np.arange(n, dtype=np.int64)
        data["episode_index"] = np.full(n, ep, dtype=np.int64)
        data["index"] = np.arange(start, start + n, dtype=np.int64)
        data["task_index"] = np.full(n, task_index, dtype=np.int64)
        stats = {}
        for k, v in data.items():
            if k in self.camera_keys:
                stats[k] = compute_stats(v[sample_indices(n)], image=True)
            else:
                stats[k] = compute_stats(v)
        self._pending.append({"episode_index": ep, "task": task, "length": n, "data": data, "stats": stats,
                              "from": start})
        self._frames = []
        if len(self._pending) >= self.flush_every:
            self.flush()
        return ep

    # ------------------------------------------------------------------ flushing
    def _last_file(self, kind: str) -> int:
        """Highest flat file number referenced for `kind` ("data" or a video key); -1 when none."""
        prefix = "data" if kind == "data" else f"videos/{kind}"
        nums = [e[f"{prefix}/chunk_index"] * layout.CHUNKS_SIZE + e[f"{prefix}/file_index"] for e in self.episodes]
        return max(nums, default=-1)

    def _path(self, kind: str, flat: int) -> Path:
        ci, fi = split_file_number(flat)
        if kind == "data":
            return self.root / layout.DATA_PATH.format(chunk_index=ci, file_index=fi)
        return self.root / layout.VIDEO_PATH.format(video_key=kind, chunk_index=ci, file_index=fi)

    def flush(self) -> None:
        """Write the finished, buffered episodes into new files and commit them."""
        if not self._pending:
            if self._committed < len(self.episodes):  # an earlier commit was interrupted
                self._commit()
            return
        feats, video_cols = self.info["features"], [{} for _ in self._pending]
        for key in self.video_keys:  # videos first: nothing references them until the commit
            flat = self._last_file(key) + 1
            frames = np.concatenate([p["data"][key] for p in self._pending])  # (sum T, H, W, 3)
            encode_video(self._path(key, flat), frames, self.info["fps"], self.codec)
            ci, fi = split_file_number(flat)
            before = 0  # frames of this file before the episode; times from counts, not running float sums
            for row, p in zip(video_cols, self._pending):
                row.update({f"videos/{key}/chunk_index": ci, f"videos/{key}/file_index": fi,
                            f"videos/{key}/from_timestamp": before / self.info["fps"],
                            f"videos/{key}/to_timestamp": (before + p["length"]) / self.info["fps"]})
                before += p["length"]
        flat = self._last_file("data") + 1
        columns = {}
        for k in [k for k in feats if k not in self.video_keys]:
            x = np.concatenate([p["data"][k] for p in self._pending])
            if feats[k]["dtype"] == "image":
                columns[k] = pa.StructArray.from_arrays(
                    [pa.array([encode_png(im) for im in x], pa.binary()), pa.array([None] * len(x), pa.string())],
                    names=["bytes", "path"])
            else:
                columns[k] = arrow_column(x, feats[k]["shape"])
        table = pa.table(columns)
        atomic_write(self._path("data", flat), lambda p: pq.write_table(table, p, compression="snappy"))
        ci, fi = split_file_number(flat)
        new_rows = []
        for video, p in zip(video_cols, self._pending):  # columns in LeRobot's order
            head = {"episode_index": p["episode_index"], "tasks": [p["task"]], "length": p["length"],
                    "data/chunk_index": ci, "data/file_index": fi, "dataset_from_index": p["from"],
                    "dataset_to_index": p["from"] + p["length"]}
            stats = {f"stats/{k}/{s}": np.asarray(v).tolist() for k, st in p["stats"].items() for s, v in st.items()}
            new_rows.append({**head, **video, **stats, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        numeric = [{k: v for k, v in p["data"].items() if k not in self.camera_keys} for p in self._pending]
        # one statement, so an interrupt leaves the episodes either pending or moved (then awaiting _commit)
        self.episodes, self._numeric, self._pending = self.episodes + new_rows, self._numeric + numeric, []
        self._commit()

    def _dataset_stats(self) -> dict:
        out = {}
        for k in self.info["features"]:
            if k in self.camera_keys:
                per_ep = [{s: np.asarray(e[f"stats/{k}/{s}"]) for s in STAT_KEYS} for e in self.episodes]
                out[k] = aggregate_stats(per_ep)
            else:
                out[k] = compute_stats(np.concatenate([n[k] for n in self._numeric]))
        return stats_to_json(out)

    def _commit(self) -> None:
        """Rewrite the metadata for the flushed episodes; info.json last, as the commit point."""
        import pandas as pd

        meta = self.root / "meta"
        if self.episodes:
            names = sorted(self.tasks, key=self.tasks.get)
            df = pd.DataFrame({"task_index": np.arange(len(names), dtype=np.int64)},
                              index=pd.Index(names, name="task", dtype=object))
            atomic_write(meta / "tasks.parquet", lambda p: df.to_parquet(p))
            table = pa.Table.from_pylist(self.episodes)
            atomic_write(self.root / layout.EPISODES_PATH.format(chunk_index=0, file_index=0),
                         lambda p: pq.write_table(table, p, compression="snappy"))
            write_json(meta / "stats.json", self._dataset_stats(), indent=layout.JSON_INDENT)
        n = len(self.episodes)
        self.info.update(total_episodes=n, total_frames=sum(e["length"] for e in self.episodes),
                         total_tasks=len(self.tasks), splits={"train": f"0:{n}"} if n else {})
        write_json(meta / "info.json", self.info, indent=layout.JSON_INDENT)
        self._committed = n

    def _remove_unreferenced(self) -> None:
        """Delete data/video files no committed episode points at (an interrupted flush) and stray tmp files."""
        keep = set()
        for e in self.episodes:
            keep.add(self._path("data", e["data/chunk_index"] * layout.CHUNKS_SIZE + e["data/file_index"]))
            for key in self.video_keys:
                keep.add(self._path(key, e[f"videos/{key}/chunk_index"] * layout.CHUNKS_SIZE + e[f"videos/{key}/file_index"]))
        for pattern in ("data/chunk-*/file-*.parquet", "videos/*/chunk-*/file-*.mp4", "**/*.tmp*"):
            for p in self.root.glob(pattern):
                if p not in keep:
                    p.unlink()

    # ------------------------------------------------------------------ finalize
    def finalize(self) -> None:
        """Flush, then merge the per-flush files into as few as the size limits allow (file-000, ...)."""
        if self._closed:
            return
        self.flush()
        consolidate(self)
        self._closed = True

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()
        else:  # keep the finished episodes; the one being recorded is dropped
            self._frames = []
            self.flush()

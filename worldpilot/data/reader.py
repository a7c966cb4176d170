"""Reading LeRobot datasets from local disk (v3.0, and v2.0/v2.1 where the layout allows).

`LeRobotDataset` loads the vectors from the data parquet files once. The camera frames are decoded from each mp4
(or PNG column) exactly once and kept as uint8 arrays (the default: fastest on small datasets), or with
`streaming=True` read on demand, frame by frame, through a small cache (data/frames.py: memory that does not grow
with the dataset, for openpi's LIBERO and larger).
`ds[i]` is the training sample of docs/INTERFACES.md: the frame's images and state, and the action
chunk of `action_horizon` steps starting at frame i, padded past the episode's end by repeating its
last action (`action_mask` False there). Every unreadable or inconsistent file raises `DatasetError`
naming the file.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from worldpilot.data.keymap import parse_key_map, resolve
from worldpilot.data.layout import CAMERA_DTYPES, DatasetError, read_meta, read_parquet, to_numpy
from worldpilot.data.stats import compute_stats, stats_from_json, stats_to_json
from worldpilot.data.video import decode_video

__all__ = ["DatasetError", "EpisodeBounds", "LeRobotDataset", "compute_stats", "decode_video", "read_meta"]


class EpisodeBounds:
    """Episode lookups over `_ep_start` / `_ep_end` (per frame position: its episode's first and last frame), for
    a dataset and for several laid end to end (data/concat.py)."""

    _ep_start: np.ndarray
    _ep_end: np.ndarray

    def episode_start(self, i):
        """Position of the first frame of frame position i's episode (int, or array for arrays)."""
        out = self._ep_start[i]
        return int(out) if np.ndim(out) == 0 else out

    def future_frame_index(self, i, offset):
        """Position `offset` frames after i within i's episode, clamped to its last frame (int, or array for arrays)."""
        out = np.minimum(np.asarray(i) + np.asarray(offset), self._ep_end[i])
        return int(out) if out.ndim == 0 else out


class LeRobotDataset(EpisodeBounds):
    """Frames of a LeRobot dataset as training samples (see the module docstring).

    `ds[i]`, `ds.frame_images(i)` and `ds.future_frame_index(i, k)` take positions 0..len-1 over the
    selected episodes; with all episodes loaded a position equals the frame's global `index`.
    """

    def __init__(self, root, action_horizon: int = 10, camera_keys: list[str] | None = None,
                 episodes: list[int] | None = None, state_key: str | None = None, action_key: str | None = None,
                 key_map: str | dict | None = None, streaming: bool = False):
        """`key_map` ('libero', 'KEY=ROLE,...', `worldpilot.data.keymap`) picks the cameras (and names them), the
        state and the action of a foreign dataset; it overrides camera_keys, state_key and action_key.
        `streaming`: decode each frame when it is read instead of all of them here."""
        self.streaming = bool(streaming)
        self.root = Path(root)
        self.meta = read_meta(self.root)
        self.info, self.fps = self.meta.info, int(self.meta.info["fps"])
        self.features, self.action_horizon = self.info["features"], int(action_horizon)
        if not self.meta.episode_rows:
            raise DatasetError(f"{self.root / 'meta/info.json'}: the dataset has no finished episodes")
        all_cams = [k for k, f in self.features.items() if f["dtype"] in CAMERA_DTYPES]
        self.key_map = parse_key_map(key_map)
        names = None
        if self.key_map is not None:
            camera_keys, names, state_key, action_key = resolve(self.key_map, self.features, CAMERA_DTYPES)
        self.camera_keys = all_cams if camera_keys is None else [self._camera_key(k, all_cams) for k in camera_keys]
        # the policy's name for each camera: the key map's, else the key without LeRobot's prefix
        self.camera_names = names or [k.removeprefix("observation.images.") for k in self.camera_keys]
        self.state_key = state_key or next((k for k in ("observation.state", "state") if k in self.features), None)
        self.action_key = action_key or next((k for k in ("action", "actions") if k in self.features), None)
        if self.action_key is None:
            raise DatasetError(f"{self.root / 'meta/info.json'}: no 'action' feature among {list(self.features)}")

        rows = self._rows = self._select_episodes(episodes)

        vec_keys = [k for k in (self.state_key, self.action_key) if k] + ["task_index", "index", "timestamp"]
        img_cols = [k for k in self.camera_keys if self.features[k]["dtype"] == "image"] if not streaming else []
        tables = self.meta.read_episodes(rows, [*vec_keys, *img_cols])
        cols = {k: np.concatenate([to_numpy(t.column(k), self.meta.data_file(r), k) for t, r in zip(tables, rows)])
                for k in vec_keys}
        self._actions = cols[self.action_key].astype(np.float32).reshape(len(cols["index"]), -1)  # (N, A)
        n = len(self._actions)
        self._state = (cols[self.state_key].astype(np.float32).reshape(n, -1) if self.state_key
                       else np.zeros((n, 0), np.float32))  # (N, S)
        self._task_index, self._index = cols["task_index"].astype(np.int64), cols["index"].astype(np.int64)
        self._timestamp = cols["timestamp"].astype(np.float64)
        self.num_frames, self.state_dim, self.action_dim = n, self._state.shape[1], self._actions.shape[1]
        self._task_names = {i: t for t, i in self.meta.tasks.items()}

        self._index_episodes(rows)

        self._cameras(tables)
        stats = self.meta.stats()
        if stats is None:  # a foreign dataset without stats: compute the vectors' from the data
            stats = {k: compute_stats(cols[k]) for k in (self.state_key, self.action_key) if k}
            stats = stats_from_json(stats_to_json(stats))
        for canon, key in (("action", self.action_key), ("observation.state", self.state_key)):
            if key and key != canon and key in stats:  # the normalizer's names for a foreign dataset's vectors
                stats = {**stats, canon: stats[key]}
        self.stats: dict[str, dict[str, np.ndarray]] = stats
        self.fingerprint = self._fingerprint()

    # ------------------------------------------------------------------ loading
    def _select_episodes(self, episodes: list[int] | None) -> list[dict]:
        """The metadata rows of `episodes` (all finished episodes if None), in episode order."""
        rows = self.meta.episode_rows
        if episodes is None:
            return rows
        known = {r["episode_index"] for r in rows}
        unknown = sorted(set(episodes) - known)
        if unknown:
            raise ValueError(f"episodes {unknown} are not in {self.root} (it has {len(rows)} episodes)")
        wanted = set(episodes)
        return [r for r in rows if r["episode_index"] in wanted]

    def _index_episodes(self, rows: list[dict]) -> None:
        """`self.episodes` (one dict per selected episode: positions, tasks, global index range) and, per frame
        position, its episode, its frame index within it and the position of that episode's last frame."""
        n = self.num_frames
        self.episodes, self._episode_index, self._frame_index = [], np.empty(n, np.int64), np.empty(n, np.int64)
        self._ep_end = np.empty(n, np.int64)  # position of the last frame of each frame's episode
        self._ep_start = np.empty(n, np.int64)  # ... and of its first frame
        start = 0
        for r in rows:
            length = int(r["length"])
            tasks = r.get("tasks") or [self._task_names.get(int(self._task_index[start]), "")]
            self.episodes.append({"episode_index": int(r["episode_index"]), "from": start, "to": start + length,
                                  "task": str(tasks[0]), "tasks": [str(t) for t in tasks], "length": length,
                                  "dataset_from_index": int(r["dataset_from_index"]),
                                  "dataset_to_index": int(r["dataset_to_index"])})
            self._episode_index[start:start + length] = r["episode_index"]
            self._frame_index[start:start + length] = np.arange(length)
            self._ep_end[start:start + length] = start + length - 1
            self._ep_start[start:start + length] = start
            start += length

    @staticmethod
    def _camera_key(key: str, all_cams: list[str]) -> str:
        for cand in (key, f"observation.images.{key}"):
            if cand in all_cams:
                return cand
        raise ValueError(f"camera {key!r} not in dataset cameras {all_cams}")

    def _load_camera(self, key: str, tables: list[pa.Table]) -> np.ndarray:
        h, w, c = self.features[key]["shape"]
        out = np.empty((self.num_frames, h, w, c), np.uint8)
        if self.features[key]["dtype"] == "image":
            from PIL import Image

            for ep, row, t in zip(self.episodes, self._rows, tables):
                path = self.meta.data_file(row)
                for j, cell in enumerate(t.column(key).to_pylist()):
                    try:
                        img = np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
                    except (OSError, ValueError, TypeError, SyntaxError) as err:  # what PIL raises for bad bytes
                        raise DatasetError(f"{path}: {key} of episode {ep['episode_index']} frame {j} is not a "
                                           f"decodable image: {err}") from None
                    if img.shape != (h, w, c):
                        raise DatasetError(f"{path}: {key} image is {img.shape}, info.json says {(h, w, c)}")
                    out[ep["from"] + j] = img
            return out
        by_file: dict[Path, list[tuple[dict, float]]] = {}
        for ep, row in zip(self.episodes, self._rows):
            path, t0 = self.meta.video_file(row, key)
            by_file.setdefault(path, []).append((ep, t0))
        tol = 0.4 / self.fps
        for path, eps in by_file.items():
            frames, times = decode_video(path)  # each file decoded once
            if frames.shape[1:] != (h, w, c):
                raise DatasetError(f"{path}: frames are {frames.shape[1:]}, info.json says {(h, w, c)}")
            for ep, t0 in eps:
                want = t0 + self._timestamp[ep["from"]:ep["to"]]  # (T,) seconds into the file
                k = np.clip(np.searchsorted(times, want - tol), 0, len(times) - 1)
                bad = np.abs(times[k] - want) > tol
                if bad.any():
                    raise DatasetError(f"{path}: no frame at t={want[bad][0]:.3f}s for episode {ep['episode_index']}"
                                       f" (the file has {len(times)} frames up to {times[-1]:.3f}s; truncated?)")
                out[ep["from"]:ep["to"]] = frames[k]
        return out

    def _cameras(self, tables: list[pa.Table]) -> None:
        """The camera frames: decoded here (`_images`, key -> (N, H, W, 3) uint8), or located for reads on demand
        (`_frames`, streaming); `image_shape`, the cameras' one shape."""
        if self.streaming:
            self._images, self._frames = {}, self._stream_cameras()
            shapes = {k: tuple(self.features[k]["shape"]) for k in self.camera_keys}
        else:
            self._images = {k: self._load_camera(k, tables) for k in self.camera_keys}
            shapes = {k: v.shape[1:] for k, v in self._images.items()}
        if len(set(shapes.values())) > 1:
            raise ValueError(f"cameras differ in shape {shapes}; pass camera_keys= to pick same-shaped ones")
        self.image_shape = next(iter(shapes.values()), (0, 0, 3))

    def _stream_cameras(self):
        """Where each camera frame lives (video: file and time; PNG column: file and row), for reads on demand."""
        from worldpilot.data.frames import StreamingFrames

        frames = StreamingFrames({k: tuple(self.features[k]["shape"]) for k in self.camera_keys}, self.fps)
        frames.set_positions(self._episode_index, self._frame_index)
        for key in self.camera_keys:
            files: list[Path] = []
            fid, where = np.empty(self.num_frames, np.int64), np.empty(self.num_frames, np.float64)
            if self.features[key]["dtype"] == "image":
                per_file: dict[Path, np.ndarray] = {}
                for ep, row in zip(self.episodes, self._rows):
                    path = self.meta.data_file(row)
                    if path not in per_file:
                        per_file[path] = to_numpy(read_parquet(path, ["episode_index"]).column("episode_index"),
                                                  path, "episode_index")
                        files.append(path)
                    take = np.flatnonzero(per_file[path] == ep["episode_index"])
                    fid[ep["from"]:ep["to"]], where[ep["from"]:ep["to"]] = files.index(path), take[:ep["length"]]
                frames.add_image_column(key, files, fid, where.astype(np.int64))
                continue
            for ep, row in zip(self.episodes, self._rows):
                path, t0 = self.meta.video_file(row, key)
                if path not in files:
                    files.append(path)
                fid[ep["from"]:ep["to"]] = files.index(path)
                where[ep["from"]:ep["to"]] = t0 + self._timestamp[ep["from"]:ep["to"]]
            missing = [p for p in files if not p.is_file()]
            if missing:
                raise DatasetError(f"{missing[0]}: missing ({key}); {len(missing)} of {len(files)} video files absent")
            frames.add_video(key, files, fid, where)
        return frames

    def _fingerprint(self) -> str:
        parts = [self.info, self.meta.episode_rows, sorted(self.meta.tasks.items(), key=lambda t: t[1])]
        if self.key_map is not None:  # another reading of the same files is another dataset to a prior cache
            parts.append(self.key_map)
        blob = json.dumps(parts, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return self.num_frames

    def frame_images(self, i: int) -> np.ndarray:
        """(V, H, W, 3) uint8, cameras in `camera_keys` order."""
        if not self.camera_keys:
            return np.zeros((0, *self.image_shape), np.uint8)
        if self.streaming:
            return np.stack([self._frames.read(k, int(i)) for k in self.camera_keys])
        return np.stack([self._images[k][i] for k in self.camera_keys])

    def __getitem__(self, i: int) -> dict:
        if not -self.num_frames <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range for {self.num_frames} frames")
        i = int(i) % self.num_frames
        steps = np.arange(i, i + self.action_horizon)  # (K,)
        end = self._ep_end[i]
        task_index = int(self._task_index[i])
        return {
            "images": self.frame_images(i),  # (V, H, W, 3) uint8
            "state": self._state[i],  # (S,)
            "actions": self._actions[np.minimum(steps, end)],  # (K, A), last action repeated past the end
            "action_mask": steps <= end,  # (K,)
            "instruction": self._task_names.get(task_index, self.episodes[self._episode_of(i)]["task"]),
            "episode_index": int(self._episode_index[i]),
            "frame_index": int(self._frame_index[i]),
            "index": int(self._index[i]),
        }

    def _episode_of(self, i: int) -> int:
        return int(np.searchsorted([e["to"] for e in self.episodes], i, side="right"))

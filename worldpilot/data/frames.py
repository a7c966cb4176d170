"""Camera frames read on demand (`LeRobotDataset(..., streaming=True)`): memory that does not grow with the dataset.

A video camera's frame is found by seeking its mp4 to the keyframe at or before the frame's time and decoding up
to it (LeRobot writes a keyframe every 2 frames, so one or two frames are decoded per read); the frames decoded on
the way are kept in a small LRU cache, so neighbours and the other camera's frame cost little. An image camera
(PNG bytes in the data parquet) reads its file's column once into a small LRU of files and decodes one PNG per
read. Open files and caches are per process and are not pickled: a DataLoader worker (spawned, train/loader.py:
FFmpeg's threads do not survive a fork) opens its own. A frame that cannot be decoded raises `DatasetError` naming
the file, the episode and the frame.
"""

from __future__ import annotations

import io
from collections import OrderedDict
from pathlib import Path

import numpy as np

from worldpilot.data.layout import DatasetError, read_parquet


class _Lru(OrderedDict):
    def __init__(self, capacity: int, on_evict=None):
        super().__init__()
        self.capacity, self.on_evict = capacity, on_evict

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        while len(self) > self.capacity:
            _, old = self.popitem(last=False)
            if self.on_evict:
                self.on_evict(old)
        return value


def _open_video(path: Path):
    """An mp4 for frame-by-frame reads, on one decoding thread: a read decodes one or two frames, where frame
    threads would only add latency, and each DataLoader worker is a process of its own."""
    import av

    container = av.open(str(path))
    ctx = container.streams.video[0].codec_context
    ctx.thread_count, ctx.thread_type = 1, "NONE"
    return container


class StreamingFrames:
    """Per camera key, each frame position's location; `read(key, i)` -> (H, W, 3) uint8."""

    def __init__(self, shapes: dict[str, tuple[int, int, int]], fps: int, open_files: int = 4, cached_frames: int = 256):
        self.shapes, self.tol = shapes, 0.4 / fps
        self.open_files, self.cached_frames = open_files, cached_frames
        self._video: dict[str, tuple[list[Path], np.ndarray, np.ndarray]] = {}  # key -> (files, file id, seconds)
        self._image: dict[str, tuple[list[Path], np.ndarray, np.ndarray]] = {}  # key -> (files, file id, row)
        self._where: tuple[np.ndarray, np.ndarray] | None = None  # (episode index, frame index) per position
        self._init_caches()

    def _init_caches(self) -> None:
        self._containers = _Lru(self.open_files, on_evict=lambda c: c.close())
        self._frames = _Lru(self.cached_frames)
        self._columns = _Lru(2)

    def __getstate__(self):  # a worker process opens its own files
        return {k: v for k, v in self.__dict__.items() if k not in ("_containers", "_frames", "_columns")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._init_caches()

    def set_positions(self, episode_index: np.ndarray, frame_index: np.ndarray) -> None:
        self._where = (episode_index, frame_index)

    def add_video(self, key: str, files: list[Path], file_id: np.ndarray, seconds: np.ndarray) -> None:
        self._video[key] = (files, file_id.astype(np.int32), seconds.astype(np.float64))

    def add_image_column(self, key: str, files: list[Path], file_id: np.ndarray, row: np.ndarray) -> None:
        self._image[key] = (files, file_id.astype(np.int32), row.astype(np.int64))

    def _what(self, i: int) -> str:
        if self._where is None:
            return f"frame position {i}"
        return f"episode {int(self._where[0][i])} frame {int(self._where[1][i])}"

    def read(self, key: str, i: int) -> np.ndarray:
        if key in self._video:
            files, fid, sec = self._video[key]
            return self._video_frame(files[fid[i]], float(sec[i]), key, i)
        files, fid, row = self._image[key]
        return self._png(files[fid[i]], int(row[i]), key, i)

    # ---- video ------------------------------------------------------------------------------------------------
    def _video_frame(self, path: Path, t: float, key: str, i: int) -> np.ndarray:
        import av

        ms = round(t * 1000)
        if (path, ms) in self._frames:
            return self._frames.get_or((path, ms), None)
        try:
            container = self._containers.get_or(path, lambda: _open_video(path))
            stream = container.streams.video[0]
            container.seek(max(0, int((t - self.tol) / stream.time_base)), stream=stream, backward=True,
                           any_frame=False)
            for frame in container.decode(stream):
                ft = float(frame.pts * stream.time_base)
                arr = frame.to_ndarray(format="rgb24")
                self._frames.get_or((path, round(ft * 1000)), lambda a=arr: a)
                if abs(ft - t) <= self.tol:
                    return self._check(arr, path, key, i)
                if ft > t + self.tol:
                    break
        except FileNotFoundError:
            raise DatasetError(f"{path}: missing ({key}, {self._what(i)})") from None
        except (av.FFmpegError, IndexError, ValueError) as err:
            self._containers.pop(path, None)
            raise DatasetError(f"{path}: {key} {self._what(i)} at t={t:.3f}s is not decodable (truncated or "
                               f"corrupted?): {err}") from None
        raise DatasetError(f"{path}: no frame at t={t:.3f}s for {key} {self._what(i)} (truncated?)")

    # ---- PNG column ---------------------------------------------------------------------------------------------
    def _png(self, path: Path, row: int, key: str, i: int) -> np.ndarray:
        from PIL import Image

        column = self._columns.get_or((path, key), lambda: read_parquet(path, [key]).column(key))
        try:
            cell = column[row].as_py()
            img = np.asarray(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))
        except (OSError, ValueError, TypeError, SyntaxError, KeyError) as err:  # what PIL raises for bad bytes
            raise DatasetError(f"{path}: {key} of {self._what(i)} is not a decodable image: {err}") from None
        return self._check(img, path, key, i)

    def _check(self, img: np.ndarray, path: Path, key: str, i: int) -> np.ndarray:
        if img.shape != self.shapes[key]:
            raise DatasetError(f"{path}: {key} {self._what(i)} is {img.shape}, info.json says {self.shapes[key]}")
        return img

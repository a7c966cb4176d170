"""Episode videos: written by the rollout as each recorded episode ends (EVAL/videos/*.mp4)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from worldpilot.fileio import atomic_write


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: int = 10, scale: int = 3) -> Path:
    """H.264 mp4 (PyAV) of (H, W, 3) uint8 frames, upscaled `scale`x (nearest) so 64-pixel views are watchable."""
    import av

    frames = [np.repeat(np.repeat(f, scale, axis=0), scale, axis=1) for f in frames]
    h, w = frames[0].shape[:2]

    def write(tmp: Path) -> None:
        with av.open(str(tmp), mode="w") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height = w - w % 2, h - h % 2
            stream.pix_fmt = "yuv420p"
            for f in frames:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f[: h - h % 2, : w - w % 2]), format="rgb24")
                for packet in stream.encode(frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)

    return atomic_write(path, write)

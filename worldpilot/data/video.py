"""The camera streams of a LeRobot v3.0 dataset: mp4 files encoded (AV1 as LeRobot writes them, x264 as the
fallback), remuxed losslessly when the writer merges files, and decoded whole."""

from __future__ import annotations

import io
import os
from pathlib import Path

import av
import numpy as np

from worldpilot.data.layout import DatasetError
from worldpilot.fileio import atomic_write

# encoder -> (info.json "video.codec", options). AV1 as LeRobot writes it; x264 as the fallback.
CODECS = {"libsvtav1": "av1", "libx264": "h264"}
CODEC_OPTIONS = {"libsvtav1": {"g": "2", "crf": "30"}, "libx264": {"g": "2", "crf": "23", "preset": "veryfast"}}
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner per encoder otherwise


def encode_video(path: Path, frames: np.ndarray, fps: int, codec: str) -> None:
    """(N, H, W, 3) uint8 -> mp4 at `path` (yuv420p, frame k at pts k/fps), written atomically."""

    def write(tmp: Path) -> None:
        with av.open(str(tmp), "w", format="mp4") as out:
            stream = out.add_stream(codec, rate=fps, options=CODEC_OPTIONS[codec])
            stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
            for img in frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)

    atomic_write(path, write)


def remux_videos(inputs: list[Path], starts: list[float], out_path: Path) -> None:
    """Concatenate single-stream mp4s without re-encoding; input j starts at `starts[j]` seconds."""
    with av.open(str(out_path), "w", format="mp4") as out:
        ostream = None
        for path, start in zip(inputs, starts):
            with av.open(str(path)) as inp:
                istream = inp.streams.video[0]
                if ostream is None:
                    ostream = out.add_stream_from_template(istream, opaque=True)  # no decoder-named encoder
                shift = round(start / istream.time_base)  # in the input's time base; mux() rescales
                for packet in inp.demux(istream):
                    if packet.dts is None:  # the demuxer's end-of-stream marker
                        continue
                    packet.pts += shift
                    packet.dts += shift
                    packet.stream = ostream
                    out.mux(packet)


def decode_video(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """All frames of the first video stream: ((F, H, W, 3) uint8 RGB, (F,) presentation times in seconds)."""
    if not path.exists():
        raise DatasetError(f"{path}: missing")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            frames, times = [], []
            for frame in container.decode(stream):
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(float(frame.pts * stream.time_base))
    except (av.FFmpegError, IndexError) as err:
        raise DatasetError(f"{path}: undecodable video (truncated or corrupted?): {err}") from None
    if not frames:
        raise DatasetError(f"{path}: video holds no frames")
    return np.stack(frames), np.asarray(times)


def encode_png(img: np.ndarray) -> bytes:
    """One (H, W, 3) uint8 frame as PNG bytes (a dataset stored as images: `collect --storage image`)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()

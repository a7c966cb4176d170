"""Streaming data: frames read on demand (LeRobotDataset(streaming=True)) equal the in-RAM ones, memory does not
grow with the dataset, training through DataLoader workers makes the same policy, and the faults name their cause."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures.synthetic_lerobot import write_synthetic

from worldpilot.data.layout import DatasetError
from worldpilot.data.reader import LeRobotDataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def video_ds(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("stream") / "video", episodes=6, length=30)


def test_streamed_frames_equal_the_decoded_ones_for_video_and_png(video_ds, tmp_path):
    png = write_synthetic(tmp_path / "png", episodes=3, length=12, storage="image")
    for root in (video_ds, png):
        a, b = LeRobotDataset(root), LeRobotDataset(root, streaming=True)
        assert a.fingerprint == b.fingerprint and len(a) == len(b) and a.image_shape == b.image_shape
        for i in np.random.default_rng(0).permutation(len(a)):  # random order: seeks back and forth
            x, y = a[int(i)], b[int(i)]
            np.testing.assert_array_equal(x["images"], y["images"], err_msg=f"{root.name} frame {i}")
            np.testing.assert_array_equal(x["actions"], y["actions"])


def _rss_mb(root: Path, streaming: bool) -> tuple[float, float]:
    """(RSS once `root` is open, peak RSS while reading every frame once) of a fresh process, in MB (sampled from
    /proc every 50 frames: the kernel's high-water mark of a child starts at its parent's, here pytest's)."""
    code = ("import os\nfrom worldpilot.data.reader import LeRobotDataset\n"
            "rss = lambda: int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20\n"
            f"ds = LeRobotDataset({str(root)!r}, streaming={streaming})\nopened = peak = rss()\n"
            "for i in range(len(ds)):\n    ds.frame_images(i)\n    peak = max(peak, rss()) if i % 50 == 0 else peak\n"
            "print(opened, max(peak, rss()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    opened, peak = out.stdout.strip().splitlines()[-1].split()
    return float(opened), float(peak)


STREAMING_GROWTH_MB = 25  # what reading 10x the frames may add to the streaming reader's peak RSS


def test_streaming_memory_does_not_grow_with_the_dataset(tmp_path):
    """2,700 frames against 270 (two 64 px cameras: 66 MB of decoded frames against 7). The in-RAM reader's peak
    grows by about the difference; what the streaming reader's reads add to its RSS once the files are open grows
    by less than STREAMING_GROWTH_MB. (Opening grows too, with the episodes' metadata and the tabular columns, about
    13 MB per 4,000 frames here: that is not frames, and CI's noise once pushed a bound on the total over.)"""
    small = write_synthetic(tmp_path / "small", episodes=6, length=45)
    big = write_synthetic(tmp_path / "big", episodes=60, length=45)
    rss = {(n, s): _rss_mb(root, s) for n, root in (("small", small), ("big", big)) for s in (True, False)}
    reads = {n: rss[n, True][1] - rss[n, True][0] for n in ("small", "big")}
    stream, in_ram = reads["big"] - reads["small"], rss["big", False][1] - rss["small", False][1]
    assert stream < STREAMING_GROWTH_MB, f"streaming reads' RSS grew {stream:.1f} MB for 10x the frames ({rss})"
    assert in_ram > 2 * STREAMING_GROWTH_MB, f"control: the in-RAM reader grew only {in_ram:.1f} MB ({rss})"


def test_a_truncated_video_names_the_file_and_the_frame(video_ds, tmp_path):
    import shutil

    root = tmp_path / "cut"
    shutil.copytree(video_ds, root)
    ds = LeRobotDataset(root, streaming=True)
    path = next((root / "videos").rglob("*.mp4"))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])  # the last two thirds gone
    ds = LeRobotDataset(root, streaming=True)
    with pytest.raises(DatasetError, match=r"\.mp4: .*episode \d+ frame \d+"):
        for i in range(len(ds)):
            ds.frame_images(i)


def test_training_through_loader_workers_makes_the_same_policy(video_ds, tmp_path):
    """--streaming --loader-workers 2 against the in-RAM, in-process loader: the same batches, so the same weights."""
    from safetensors.torch import load_file

    from worldpilot.cli import main

    common = ["train", "--data", str(video_ds), "--preset", "baseline", "--steps", "6", "--batch-size", "4",
              "--save-every", "6", "--threads", "1", "--no-progress", "--seed", "3"]
    assert main([*common, "--out", str(tmp_path / "ram")]) == 0
    assert main([*common, "--out", str(tmp_path / "stream"), "--streaming", "--loader-workers", "2"]) == 0
    a, b = (load_file(tmp_path / d / "checkpoint" / "model.safetensors") for d in ("ram", "stream"))
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), k
    la, lb = ([json.loads(x)["loss"] for x in (tmp_path / d / "log.jsonl").read_text().splitlines()]
              for d in ("ram", "stream"))
    assert la == lb


class _Dies:
    """A BatchLoader stand-in whose worker process dies on one batch."""

    def __call__(self, step, micro=0):
        if step == 2:
            os._exit(3)
        return {"step": step}


def test_a_loader_worker_that_dies_ends_training_with_its_error_not_a_hang():
    from worldpilot.train.loader import PrefetchedBatches

    batches = PrefetchedBatches(_Dies(), start=0, steps=6, grad_accum=1, workers=1, timeout_s=60)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="DataLoader worker"):
        for step in range(6):
            assert batches(step)["step"] == step
    assert time.monotonic() - t0 < 60

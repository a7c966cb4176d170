"""Streaming against in-RAM reading of a LeRobot dataset: open time, random-read frames per second and peak RSS.

    python benchmarks/streaming_data.py --frames 50000 --out runs/streaming-bench   # writes the dataset once, then
                                                                                   # measures each mode in its own process

The dataset is synthetic (tests/fixtures/synthetic_lerobot.py: two 64 px cameras as LeRobot's writer stores them,
x264 mp4s with a keyframe every 2 frames). Each mode runs in a fresh process: it opens the dataset, then reads
`--reads` samples at random positions (`ds[i]`: both cameras, the state and the action chunk). Peak RSS is sampled
from /proc every 100 reads (with the open counted). Prints a Markdown table and writes OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import json, os, time, numpy as np
from worldpilot.data.reader import LeRobotDataset
rss = lambda: int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20
base = rss()
t0 = time.perf_counter()
ds = LeRobotDataset({root!r}, streaming={streaming})
t_open = time.perf_counter() - t0
peak = rss()
idx = np.random.default_rng(0).integers(0, len(ds), {reads})
t0 = time.perf_counter()
for j, i in enumerate(idx):
    ds[int(i)]
    if j % 100 == 0:
        peak = max(peak, rss())
t_read = time.perf_counter() - t0
print(json.dumps({{"frames": len(ds), "open_s": t_open, "samples_per_s": {reads} / t_read,
                  "peak_rss_mb": max(peak, rss()), "rss_after_import_mb": base}}))
"""


def measure(root: Path, streaming: bool, reads: int) -> dict:
    code = CHILD.format(root=str(root), streaming=streaming, reads=reads)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=50000, help="frames in the generated dataset (50 per episode)")
    p.add_argument("--reads", type=int, default=3000, help="random samples read per mode")
    p.add_argument("--out", type=Path, default=Path("runs/streaming-bench"))
    args = p.parse_args()
    sys.path.insert(0, str(REPO / "tests"))
    from fixtures.synthetic_lerobot import write_synthetic

    root = args.out / f"data-{args.frames}"
    if not (root / "meta" / "info.json").is_file():
        t0 = time.time()
        write_synthetic(root, episodes=max(1, args.frames // 50), length=50)
        print(f"wrote {root} in {time.time() - t0:.0f} s", flush=True)
    rows = {mode: measure(root, mode == "streaming", args.reads) for mode in ("in RAM", "streaming")}
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    res = {"frames": rows["in RAM"]["frames"], "reads": args.reads, "cpu": cpu, "nproc": os.cpu_count(),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "modes": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=2))
    print(f"{res['frames']} frames, {args.reads} random samples, {cpu} ({os.cpu_count()} cores), {res['date']}\n")
    print("| mode | open (s) | samples/s | peak RSS (MB) |\n| --- | ---: | ---: | ---: |")
    for mode, r in rows.items():
        print(f"| {mode} | {r['open_s']:.1f} | {r['samples_per_s']:.0f} | {r['peak_rss_mb']:.0f} |")


if __name__ == "__main__":
    main()

"""The summary of benchmarks/gpu_check_cli.sh: one markdown row per training run, from its RUN/log.jsonl.

    python benchmarks/gpu_check_summary.py RUN [RUN ...]

Columns: steps reached, first and last logged loss, whether every logged loss and gradient norm is finite, the
median samples/s over the logged rows after the first (the first includes start-up), the peak GPU memory that
the trainer logs on CUDA. Exit status 1 when a run has no log, a non-finite loss, or fewer steps than its config.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path


def summarize(run: Path) -> tuple[str, bool]:
    log = run / "log.jsonl"
    if not log.is_file():
        return f"| {run.name} | no log.jsonl | | | | | |", False
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    settings = json.loads((run / "state" / "state.json").read_text())["settings"]  # the last (resumed) run's
    want = settings["train"]["steps"]
    finite = all(math.isfinite(r["loss"]) and math.isfinite(r["grad_norm"]) for r in rows)
    sps = statistics.median(r["samples_per_s"] for r in rows[1:]) if len(rows) > 1 else float("nan")
    mem = max((r.get("peak_mem_gb", float("nan")) for r in rows), default=float("nan"))
    strategy = settings.get("strategy", "ddp")
    ok = finite and rows[-1]["step"] == want
    return (f"| {run.name} | {strategy} | {rows[-1]['step']}/{want} | {rows[0]['loss']:.4f} -> {rows[-1]['loss']:.4f} "
            f"| {'yes' if finite else 'NO'} | {sps:.0f} | {mem:.2f} |"), ok


def main(runs: list[str]) -> int:
    print("| run | strategy | steps | loss (first -> last) | finite | samples/s | peak GPU memory (GB) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    results = [summarize(Path(r)) for r in runs]
    for line, _ in results:
        print(line)
    bad = [r for r, (_, ok) in zip(runs, results) if not ok]
    if bad:
        print(f"gpu_check: FAILED runs: {bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

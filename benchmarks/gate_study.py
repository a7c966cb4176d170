"""The uncertainty-gated policy beside ungated `full` and `baseline`: per axis, and where the WAM's priors are most
likely wrong (camera and sensor noise at levels 4-5, layouts with the most distractors).

    python benchmarks/gate_study.py --study runs/study --out runs/gate [--seeds 0,1] [--draws 4] [--hard-episodes 15]

Uses a finished `worldpilot study --grid paper` directory: its demonstrations, its main WAM, and its `baseline` and
`full` cells (trained and evaluated). It adds, resumably:
  1. a prior cache of the main WAM with the WAM's uncertainty (`precompute --uncertainty-draws D`);
  2. per seed, `full` trained exactly as the study's `full` cell (same command) on that cache, plus
     `--uncertainty-gate`;
  3. its evaluation with the study's plan (every axis, 5 levels), paired against the study's `full` and `baseline`
     evaluations of the same seed on the same scenes;
  4. a harder evaluation of all three: camera, noise and layout at levels 4 and 5 only, --hard-episodes per (axis,
     level).
Prints (and writes to OUT/gate.md) both tables, pooled over seeds, with paired 95 % bootstrap intervals.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from worldpilot.eval import report
from worldpilot.experiments.study import GRIDS, Cell, _cell_commands

HARD = ["--axes", "camera,noise,layout", "--levels", "4,5", "--no-id"]


def _cli(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "worldpilot.cli", *args]


def _swap(cmd: list[str], flag: str, value: str) -> list[str]:
    i = cmd.index(flag)
    return [*cmd[: i + 1], value, *cmd[i + 2:]]


def _parallel(cmds: list[list[str]], jobs: int, log: Path) -> None:
    """Run `cmds` (worldpilot CLI argument lists), `jobs` at a time; stop at the first failure."""
    log.parent.mkdir(parents=True, exist_ok=True)
    pending, running = list(cmds), []
    with log.open("a") as f:
        while pending or running:
            while pending and len(running) < jobs:
                c = pending.pop(0)
                print(f"[gate] {' '.join(c)}", flush=True)
                running.append(subprocess.Popen(_cli(c), stdout=f, stderr=subprocess.STDOUT))
            time.sleep(2)
            for p in [p for p in running if p.poll() is not None]:
                running.remove(p)
                if p.returncode:
                    raise SystemExit(f"[gate] a command failed (exit {p.returncode}); see {log}")


def _cache(args) -> Path:
    return args.out / f"priors-u{args.draws}"


def _complete(cache: Path) -> bool:
    try:
        return bool(json.loads((cache / "manifest.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def _commands(args) -> tuple[list[list[str]], list[list[str]]]:
    """(training commands, evaluation commands) still to run."""
    sizes = GRIDS["paper-v1"].sizes
    train, evals = [], []
    for seed in args.seeds:
        cell = args.out / f"gated_s{seed}"
        tr, ev = _cell_commands(args.study, Cell("full", "full"), seed, sizes, record=True, scenes_per_seed=False)
        tr = _swap(_swap(tr, "--priors", str(_cache(args))), "--out", str(cell / "run"))
        tr += ["--uncertainty-gate", *(["--resume"] if (cell / "run" / "state" / "state.json").exists() else [])]
        ckpt = cell / "run" / "checkpoint" / "config.json"
        if not (ckpt.exists() and json.loads(ckpt.read_text())["step"] >= sizes.policy_steps):
            train.append(tr)
        ev = _swap(_swap(ev, "--checkpoint", str(cell / "run")), "--out", str(cell / "eval"))
        evals.append(ev)
        for name, run in (("baseline", args.study / "cells" / f"baseline_s{seed}" / "run"),
                          ("full", args.study / "cells" / f"full_s{seed}" / "run"), ("gated", cell / "run")):
            hard = _swap(_swap(ev, "--checkpoint", str(run)), "--out", str(args.out / "hard" / f"{name}_s{seed}"))
            hard = _swap(hard, "--episodes", str(args.hard_episodes))
            if name == "baseline":
                hard = [x for i, x in enumerate(hard) if x != "--wam" and (i == 0 or hard[i - 1] != "--wam")]
            evals.append([*hard, *HARD])
    return train, evals


def _records(d: Path, seed: int) -> list[dict]:
    """An evaluation's episodes, keyed by seed too, so that two seeds' same scenes stay apart when pooled."""
    recs = [json.loads(x) for x in (d / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return [{**r, "key": f"s{seed}/{r['key']}"} for r in recs]


def _pooled(dirs: dict[str, list[tuple[Path, int]]]) -> dict[str, list[dict]]:
    return {name: [r for d, s in ds for r in _records(d, s)] for name, ds in dirs.items()}


def _rate(recs: list[dict], group: str, level: int | None = None) -> str:
    sel = [r for r in recs if (group == "total" and r["group"] != "id") or r["group"] == group]
    sel = [r for r in sel if level is None or r.get("level") == level]
    ok = sum(bool(r["success"]) for r in sel)
    return report.format_cell(report.cell(ok, len(sel)))


def table(recs: dict[str, list[dict]], columns: list[tuple[str, int | None]]) -> str:
    """Rows baseline / full / gated, then gated − full and gated − baseline (paired); columns (group, level)."""
    head = [g if lv is None else f"{g} {lv}" for g, lv in columns]
    lines = ["| policy | " + " | ".join(head) + " |", "| --- |" + " ---: |" * len(columns)]
    for name in ("baseline", "full", "gated"):
        lines.append(f"| {name} | " + " | ".join(_rate(recs[name], g, lv) for g, lv in columns) + " |")
    for other in ("full", "baseline"):
        cells = []
        for g, lv in columns:
            a = [r for r in recs["gated"] if lv is None or r.get("level") == lv]
            b = [r for r in recs[other] if lv is None or r.get("level") == lv]
            cells.append(report.format_diff(report.paired_difference(a, b).get(g)))
        lines.append(f"| gated − {other}, paired | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", type=Path, default=Path("runs/study"), help="a finished `study --grid paper` directory")
    p.add_argument("--out", type=Path, default=Path("runs/gate"))
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=[0, 1])
    p.add_argument("--draws", type=int, default=4, help="extra WAM noise draws per frame for the uncertainty")
    p.add_argument("--hard-episodes", type=int, default=15, help="episodes per (axis, level) of the hard evaluation")
    p.add_argument("--jobs", type=int, default=2, help="processes at a time (one core each)")
    args = p.parse_args(argv)
    for seed in args.seeds:
        for c in ("baseline", "full"):
            if not (args.study / "cells" / f"{c}_s{seed}" / "eval" / "results.json").is_file():
                p.error(f"--study: {args.study}/cells/{c}_s{seed} has no finished evaluation (run the study first)")
    t0 = time.time()
    log = args.out / "gate.log"
    if not _complete(_cache(args)):
        _parallel([["precompute", "--wam", str(args.study / "wam" / "main"), "--data", str(args.study / "data" / "demos"),
                    "--out", str(_cache(args)), "--uncertainty-draws", str(args.draws), "--threads", "1",
                    "--no-progress"]], 1, log)
    train, evals = _commands(args)
    _parallel(train, args.jobs, log)
    _parallel(evals, args.jobs, log)  # finished evaluations resume to nothing
    study = _pooled({"baseline": [(args.study / "cells" / f"baseline_s{s}" / "eval", s) for s in args.seeds],
                     "full": [(args.study / "cells" / f"full_s{s}" / "eval", s) for s in args.seeds],
                     "gated": [(args.out / f"gated_s{s}" / "eval", s) for s in args.seeds]})
    hard = _pooled({n: [(args.out / "hard" / f"{n}_s{s}", s) for s in args.seeds] for n in ("baseline", "full", "gated")})
    axes = [(g, None) for g in ("id", "camera", "robot", "language", "light", "background", "noise", "layout", "total")]
    text = (f"## Uncertainty gate, every axis (the study's plan, seeds {args.seeds} pooled)\n\n{table(study, axes)}\n"
            f"## Where priors are most likely wrong (levels 4-5, {args.hard_episodes} episodes per (axis, level) "
            f"and seed)\n\n{table(hard, [(g, lv) for g in ('camera', 'noise', 'layout') for lv in (4, 5)])}")
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(f"\n{text}\n({stamp}; {time.time() - t0:.0f} s)")
    (args.out / "gate.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

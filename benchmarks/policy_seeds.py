"""`full − baseline` over several policy seeds of the demo's recipe, on the same scenes (benchmarks/policy_seeds.sh):

    python benchmarks/policy_seeds.py --demo runs/demo --seeds-dir runs/policy-seeds/eval \
        [--wam-only DIR] [--matched DIR]

Seed 0 is the demo's own `eval/baseline` and `eval/full`; seed S's are SEEDS_DIR/sS/{baseline,full}. Printed: each
seed's success (ID, Total) and paired `full − baseline`; then the seeds pooled, per axis and Total, as one paired
difference whose 95 % bootstrap interval resamples scenes (a scene's pairs from every seed stay together, so the
interval counts both the scenes' and the seeds' variation, `paired_difference(cluster=...)`). With --wam-only (an
evaluation of the WAM's trajectory executed, e.g. the fair fight's) and --matched (`baseline@matched`), also `full`
pooled over the seeds against each, on the scenes they share, and Holm's adjusted p over the family of the pooled
comparisons. One WAM (the demo's): its seed is not among the variations.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from worldpilot.eval.compare import load_eval
from worldpilot.eval.report import TABLE_COLUMNS, as_run, format_diff, holm_table, paired_difference


def _records(d: Path, seed: int) -> list[dict]:
    """An evaluation's episodes as seed `seed`'s run (`report.as_run`), so that seeds pool without colliding."""
    return as_run(load_eval(d)[1], f"s{seed}")


def _rates(recs: list[dict]) -> tuple[float, float]:
    ident = [r["success"] for r in recs if r["group"] == "id"]
    pert = [r["success"] for r in recs if r["group"] != "id"]
    return 100 * float(np.mean(ident)), 100 * float(np.mean(pert))


def _fixed(recs: list[dict], seeds: list[int]) -> list[dict]:
    """One seed's evaluation of an arm that does not vary (the WAM executed), repeated under every seed's key, so
    that it pairs with each seed's `full` on the same scene."""
    return [x for s in seeds for x in as_run(recs, f"s{s}")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demo", type=Path, required=True, help="the demo's directory (seed 0: its eval/baseline, eval/full)")
    p.add_argument("--seeds-dir", type=Path, required=True, help="sS/baseline and sS/full evaluations, S = 1, 2, ...")
    p.add_argument("--wam-only", type=Path, default=None, help="an evaluation of `wam-only` (one, the WAM's)")
    p.add_argument("--matched", type=Path, default=None, help="an evaluation of `baseline@matched` (seed 0)")
    args = p.parse_args(argv)
    runs = {0: (args.demo / "eval" / "baseline", args.demo / "eval" / "full")}
    for d in sorted(args.seeds_dir.glob("s[0-9]*")):
        if (d / "baseline" / "episodes.jsonl").is_file() and (d / "full" / "episodes.jsonl").is_file():
            runs[int(d.name[1:])] = (d / "baseline", d / "full")
    missing = [str(x) for pair in runs.values() for x in pair if not (x / "episodes.jsonl").is_file()]
    if missing:
        sys.exit(f"policy_seeds: expected finished evaluations, missing {missing}")
    seeds = sorted(runs)
    base = {s: _records(runs[s][0], s) for s in seeds}
    full = {s: _records(runs[s][1], s) for s in seeds}
    lines = [f"# `full − baseline` over policy seeds {seeds} ({args.demo})", "",
             "| seed | baseline ID | baseline Total | full ID | full Total | full − baseline, Total (paired) |",
             "| ---: | ---: | ---: | ---: | ---: | ---: |"]
    for s in seeds:
        (bi, bt), (fi, ft) = _rates(base[s]), _rates(full[s])
        d = paired_difference(full[s], base[s])["total"]
        lines.append(f"| {s} | {bi:.0f} | {bt:.1f} | {fi:.0f} | {ft:.1f} | {format_diff(d)} |")
    all_base = [r for s in seeds for r in base[s]]
    all_full = [r for s in seeds for r in full[s]]
    (bi, bt), (fi, ft) = _rates(all_base), _rates(all_full)
    lines.append(f"| pooled | {bi:.1f} | {bt:.1f} | {fi:.1f} | {ft:.1f} | — |")
    comparisons = {"full − baseline": paired_difference(all_full, all_base, cluster="scene")}
    others = {"wam-only": args.wam_only, "baseline@matched": args.matched}
    for name, d in others.items():
        if d is not None:
            comparisons[f"full − {name}"] = paired_difference(all_full, _fixed(_records(d, 0), seeds), cluster="scene")
    cols = [c for c, _ in TABLE_COLUMNS if c != "total" and c in comparisons["full − baseline"]]
    lines += ["", f"Pooled over the {len(seeds)} seeds (points; 95 % bootstrap over scenes, each scene's seeds together; "
                  "p two-sided, Holm over the rows):", "", *holm_table(comparisons, cols)]
    print("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

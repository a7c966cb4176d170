"""`full` against its parents over WAM seeds × policy seeds, on the same scenes (benchmarks/wam_seeds.sh):

    python benchmarks/wam_seeds.py --baseline 0=DIR --baseline 1=DIR ... \
        --full 0,0=DIR --full 0,1=DIR ... --full 1,0=DIR ... --wam-only 0=DIR --wam-only 1=DIR [--matched DIR]

Each DIR is a finished `worldpilot eval --out` directory on the same plan (the demo's test scenes). `--full W,S`:
`full` trained with policy seed S on the priors of WAM seed W, evaluated with WAM W online; `--baseline S`:
`baseline` with policy seed S (it reads no WAM, so it pairs with every W's `full` of the same S); `--wam-only W`: WAM
W's own trajectory executed (one per WAM: its policy is the WAM itself); `--matched`: `baseline@matched` (seed 0,
paired with every (W, S)). Printed: each (W, S)'s `full` with its paired `full − baseline`, each WAM's `wam-only`,
then every pair pooled into one paired difference per comparison. The bootstrap resamples scenes, and a scene's
pairs from every (W, S) stay together, so the interval holds the scenes', the policy seeds' and the WAM seeds'
variation (`paired_difference(cluster=...)`); p two-sided, Holm over the family. Last, per axis, the pooled `full`
against the better pooled parent (the issue's rule: `full` ≥ max(`baseline`, `wam-only`) − 3).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from worldpilot.eval.compare import load_eval
from worldpilot.eval.report import TABLE_COLUMNS, as_run, format_diff, holm_table, paired_difference


def _parse(spec: str, flag: str, n_ids: int) -> tuple[tuple[int, ...], Path]:
    ids, sep, d = spec.partition("=")
    try:
        key = tuple(int(x) for x in ids.split(","))
    except ValueError:
        key = ()
    if not sep or len(key) != n_ids:
        want = "W,S=DIR" if n_ids == 2 else ("S=DIR" if flag == "--baseline" else "W=DIR")
        sys.exit(f"wam_seeds: {flag} expects {want}, got {spec!r}")
    path = Path(d)
    if not (path / "episodes.jsonl").is_file():
        sys.exit(f"wam_seeds: {flag} {spec}: expected a finished evaluation (episodes.jsonl) in {path}")
    return key, path


def _rate(recs: list[dict], group: str | None = None) -> float:
    if group == "total":
        sel = [r["success"] for r in recs if r["group"] != "id"]
    else:
        sel = [r["success"] for r in recs if group is None or r["group"] == group]
    return 100 * float(np.mean(sel)) if sel else float("nan")


def report(baseline: dict[int, Path], full: dict[tuple[int, int], Path], wam_only: dict[int, Path],
           matched: Path | None = None) -> str:
    """The markdown this script prints (a test rebuilds the committed one from the committed episodes)."""
    no_base = sorted({s for _, s in full} - set(baseline))
    no_wo = sorted({w for w, _ in full} - set(wam_only))
    if no_base or no_wo:
        raise ValueError("wam_seeds: every policy seed of --full needs a --baseline and every WAM seed a --wam-only; "
                         f"missing --baseline for {no_base}, --wam-only for {no_wo}")
    pairs = sorted(full)
    tag = {p: f"w{p[0]}s{p[1]}" for p in pairs}
    base_once = {s: as_run(load_eval(d)[1], f"s{s}") for s, d in baseline.items()}
    wo_once = {w: as_run(load_eval(d)[1], f"w{w}") for w, d in wam_only.items()}
    full_r = {p: as_run(load_eval(full[p])[1], tag[p]) for p in pairs}
    # the parents' episodes repeated under each (W, S)'s key, so that they pair with that run's `full`
    base_r = {p: as_run(base_once[p[1]], tag[p]) for p in pairs}
    wo_r = {p: as_run(wo_once[p[0]], tag[p]) for p in pairs}
    lines = [f"# `full` over WAM seeds {sorted({w for w, _ in pairs})} × policy seeds {sorted({s for _, s in pairs})}",
             "", "| WAM seed | policy seed | full ID | full Total | full − baseline Total | full − wam-only Total |",
             "| ---: | ---: | ---: | ---: | ---: | ---: |"]
    for p in pairs:
        db = paired_difference(full_r[p], base_r[p])["total"]
        dw = paired_difference(full_r[p], wo_r[p])["total"]
        lines.append(f"| {p[0]} | {p[1]} | {_rate(full_r[p], 'id'):.0f} | {_rate(full_r[p], 'total'):.1f} | "
                     f"{format_diff(db)} | {format_diff(dw)} |")
    lines += ["", "| arm | seed | ID | Total |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| baseline | policy {s} | {_rate(r, 'id'):.0f} | {_rate(r, 'total'):.1f} |"
              for s, r in sorted(base_once.items())]
    lines += [f"| wam-only | WAM {w} | {_rate(r, 'id'):.0f} | {_rate(r, 'total'):.1f} |"
              for w, r in sorted(wo_once.items())]
    all_full = [r for p in pairs for r in full_r[p]]
    comparisons = {"full − baseline": paired_difference(all_full, [r for p in pairs for r in base_r[p]], cluster="scene"),
                   "full − wam-only": paired_difference(all_full, [r for p in pairs for r in wo_r[p]], cluster="scene")}
    if matched is not None:
        m_once = load_eval(matched)[1]
        comparisons["full − baseline@matched"] = paired_difference(
            all_full, [x for p in pairs for x in as_run(m_once, tag[p])], cluster="scene")
    cols = [c for c, _ in TABLE_COLUMNS if c != "total" and c in comparisons["full − baseline"]]
    lines += ["", f"Pooled over the {len(pairs)} (WAM seed, policy seed) pairs (points; 95 % bootstrap over scenes, "
                  "each scene's pairs together; p two-sided, Holm over the rows):", "", *holm_table(comparisons, cols)]
    # the per-axis rule on pooled rates: each parent pooled over what it varies with
    all_base = [r for s in sorted({s for _, s in pairs}) for r in base_once[s]]
    all_wo = [r for w in sorted({w for w, _ in pairs}) for r in wo_once[w]]
    lines += ["", "Per axis, pooled `full` against the better pooled parent (target: full ≥ max(baseline, wam-only) − 3):",
              "", "| axis | full | baseline | wam-only | margin | holds |", "| --- | ---: | ---: | ---: | ---: | :---: |"]
    failed = []
    axes = [c for c in cols if c != "id"]
    for g in axes:
        f, b, w = _rate(all_full, g), _rate(all_base, g), _rate(all_wo, g)
        ok = f >= max(b, w) - 3 - 1e-9
        failed += [] if ok else [g]
        lines.append(f"| {g} | {f:.1f} | {b:.1f} | {w:.1f} | {f - max(b, w):+.1f} | {'yes' if ok else 'no'} |")
    lines += ["", f"The rule holds on {len(axes) - len(failed)} of {len(axes)} axes."]
    if failed:
        levels = sorted({r["level"] for r in all_full if r["group"] in failed})
        lines += ["", "Where it fails, by level (success %, each arm pooled as above):", "",
                  "| axis | arm | " + " | ".join(f"L{lv}" for lv in levels) + " |",
                  "| --- | --- |" + " ---: |" * len(levels)]
        for g in failed:
            for name, recs in (("baseline", all_base), ("full", all_full), ("wam-only", all_wo)):
                at = [_rate([r for r in recs if r["level"] == lv], g) for lv in levels]
                lines.append(f"| {g} | {name} | " + " | ".join(f"{x:.1f}" for x in at) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", action="append", default=[], metavar="S=DIR", help="baseline, policy seed S")
    p.add_argument("--full", action="append", default=[], metavar="W,S=DIR", help="full, WAM seed W, policy seed S")
    p.add_argument("--wam-only", action="append", default=[], metavar="W=DIR", help="wam-only, WAM seed W")
    p.add_argument("--matched", type=Path, default=None, help="baseline@matched (policy seed 0)")
    args = p.parse_args(argv)
    if not args.full:
        p.error("give at least one --full W,S=DIR")
    baseline = {k[0]: d for k, d in (_parse(s, "--baseline", 1) for s in args.baseline)}
    full = {k: d for k, d in (_parse(s, "--full", 2) for s in args.full)}
    wam_only = {k[0]: d for k, d in (_parse(s, "--wam-only", 1) for s in args.wam_only)}
    if args.matched is not None and not (args.matched / "episodes.jsonl").is_file():
        sys.exit(f"wam_seeds: --matched: expected a finished evaluation (episodes.jsonl) in {args.matched}")
    try:
        print(report(baseline, full, wam_only, args.matched), end="")
    except ValueError as e:
        sys.exit(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Paired differences between evaluations on the episodes they share (same key: group, level, episode, seed).

    python benchmarks/paired.py runs/demo/eval/baseline runs/demo/eval/full runs/controls/eval/full@null-wam ...

The first directory is the reference: every other one is compared with it (and with the second, when there are
three or more), on the episodes both evaluated, with the 95 % percentile bootstrap over episodes that the demo's
summary prints (`worldpilot.eval.report.paired_difference`). Each row also gives the unperturbed (ID) and Total
success of both on those shared episodes, so a control evaluated on a subset of the demo's plan (e.g. its first
10 episodes per (axis, level)) is compared on that subset only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from worldpilot.eval.compare import CompareError, load_eval
from worldpilot.eval.report import format_diff, paired_difference


def records(d: Path) -> list[dict]:
    try:
        return load_eval(d)[1]
    except CompareError as e:
        sys.exit(str(e).replace("compare:", "paired:", 1))


def rate(recs: list[dict], keys: set[str], perturbed: bool) -> float:
    sel = [r for r in recs if r["key"] in keys and (r["group"] != "id") == perturbed]
    return 100.0 * sum(r["success"] for r in sel) / max(1, len(sel))


def row(name_a: str, a: list[dict], name_b: str, b: list[dict]) -> str:
    keys = {r["key"] for r in a} & {r["key"] for r in b}
    d = paired_difference([r for r in a if r["key"] in keys], [r for r in b if r["key"] in keys])
    return (f"| {name_a} − {name_b} | {len(keys)} | {rate(a, keys, False):.1f} / {rate(b, keys, False):.1f} | "
            f"{rate(a, keys, True):.1f} / {rate(b, keys, True):.1f} | {format_diff(d.get('id'))} | {format_diff(d.get('total'))} |")


GROUPS = ("id", "camera", "robot", "language", "light", "background", "noise", "layout")


def group_table(recs: dict, name: dict) -> list[str]:
    """Success per group (%) of every evaluation on the episodes all of them share."""
    keys = set.intersection(*({r["key"] for r in rs} for rs in recs.values()))
    out = [f"Success per group on the {len(keys)} episodes all share, %:", "",
           "| eval | " + " | ".join(GROUPS) + " |", "| --- |" + " ---: |" * len(GROUPS)]
    for d, rs in recs.items():
        cells = []
        for g in GROUPS:
            sel = [r["success"] for r in rs if r["key"] in keys and r["group"] == g]
            cells.append(f"{100 * sum(sel) / len(sel):.0f}" if sel else "—")
        out.append(f"| {name[d]} | " + " | ".join(cells) + " |")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("evals", nargs="+", type=Path, help="eval directories; the first is the reference")
    args = p.parse_args()
    if len(args.evals) < 2:
        sys.exit("paired: expected at least two eval directories")
    recs = {d: records(d) for d in args.evals}
    name = {d: d.name for d in args.evals}
    print("| difference | shared episodes | ID (a / b) | Total (a / b) | ID diff [95 %] | Total diff [95 %] |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    ref, second = args.evals[0], args.evals[1]
    for d in args.evals[1:]:
        print(row(name[d], recs[d], name[ref], recs[ref]))
    if len(args.evals) > 2:
        for d in args.evals[2:]:
            print(row(name[second], recs[second], name[d], recs[d]))
    print("\n" + "\n".join(group_table(recs, name)))


if __name__ == "__main__":
    main()

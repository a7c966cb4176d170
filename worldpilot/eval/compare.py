"""`worldpilot compare EVAL_A EVAL_B`: two evaluations side by side, on the same scenes.

    worldpilot compare runs/demo/eval/full runs/demo/eval/baseline
    worldpilot compare EVAL_A EVAL_B --shared-only      # a subset of the other's plan: compare on the shared episodes
    worldpilot compare EVAL_A EVAL_B --json diff.json   # the table's numbers as JSON too

Prints success per group (ID, the seven axes) and Total for each, with 95 % Wilson intervals, then A − B per
group and Total: the episodes are paired by their key (group, level, episode, base seed) and the interval is the
percentile bootstrap over those pairs, with its two-sided p-value. Two evaluations are only compared on the same
scenes: the same suite, and every shared key naming the same task and scene seed. Different plans (other
episodes, seeds or levels) are refused unless --shared-only, which pairs the episodes both ran.

An `import-eval` directory of the release's LIBERO-Plus results pairs by instance (its records carry no scene seed:
the release's runner seeds its own simulator); one that holds category totals only (no per-instance outcomes) is
shown beside the other, unpaired: the two rows with their Wilson intervals and no difference row.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from worldpilot.errors import UserError
from worldpilot.eval.report import (
    PLUS_COLUMNS,
    TABLE_COLUMNS,
    cell,
    comparison_table,
    format_cell,
    format_diff,
    paired_difference,
)
from worldpilot.settings import add_fields, from_args, setting


class CompareError(UserError):
    """Two evaluations that cannot be compared: a missing file, another suite, other scenes."""


def load_eval(directory: Path) -> tuple[dict, list[dict]]:
    """(eval_config.json, the episode records) of an `eval --out` directory."""
    directory = Path(directory)
    path = directory / "episodes.jsonl"
    if not path.is_file():
        raise CompareError(f"compare: {path} not found; give an `eval --out` directory (it holds episodes.jsonl)")
    recs = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except ValueError as e:
            raise CompareError(f"compare: {path}, line {i}: not JSON ({e})") from None
        missing = [k for k in ("key", "group", "success") if k not in r]
        if missing:
            raise CompareError(f"compare: {path}, line {i}: fields {missing} missing; expected an episode record")
        recs.append(r)
    if not recs:
        raise CompareError(f"compare: {path} holds no episode; the evaluation has not run yet")
    cfg_path = directory / "eval_config.json"
    config = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    return config, recs


def check_same_scenes(name_a: str, a: tuple[dict, list[dict]], name_b: str, b: tuple[dict, list[dict]],
                      shared_only: bool) -> set[str]:
    """The keys to pair; refuses other suites, a key that names another task or scene seed in the two, and (unless
    `shared_only`) key sets that differ."""
    (ca, ra), (cb, rb) = a, b
    sa, sb = ca.get("suite", "tabletop"), cb.get("suite", "tabletop")
    if sa != sb:
        raise CompareError(f"compare: {name_a} is an evaluation on suite {sa!r}, {name_b} on {sb!r}; compare "
                           "evaluations of one suite")
    ka, kb = {r["key"]: r for r in ra}, {r["key"]: r for r in rb}
    shared = set(ka) & set(kb)
    if not shared:
        raise CompareError(f"compare: {name_a} and {name_b} share no episode (other plans or seeds: eval_config.json "
                           f"'plan' is {ca.get('plan')} and {cb.get('plan')})")
    for k in sorted(shared):
        for field in ("task", "seed"):
            if field in ka[k] and field in kb[k] and ka[k][field] != kb[k][field]:
                raise CompareError(f"compare: episode {k} has {field} {ka[k][field]!r} in {name_a} and "
                                   f"{kb[k][field]!r} in {name_b}: not the same scenes (other task lists or "
                                   "versions of the plan); re-evaluate one of them")
    if not shared_only and (len(shared) != len(ka) or len(shared) != len(kb)):
        raise CompareError(f"compare: the plans differ: {name_a} has {len(ka)} episodes, {name_b} {len(kb)}, "
                           f"{len(shared)} shared; pass --shared-only to compare on the shared ones")
    return shared


@dataclass(frozen=True)
class CompareRun:
    """One `worldpilot compare` run; its arguments are derived from these fields (worldpilot/settings.py)."""

    eval_a: Path = setting(None, "an `eval --out` directory (the row A of A − B)", kind=Path, metavar="EVAL_A",
                           positional=True)
    eval_b: Path = setting(None, "another, on the same scenes (B)", kind=Path, metavar="EVAL_B", positional=True)
    shared_only: bool = setting(False, "pair only the episodes both evaluated (else two plans that differ are refused)")
    json: Path | None = setting(None, "also write the numbers to FILE", kind=Path, metavar="FILE")
    names: str | None = setting(None, "the two rows' names (default: the directories' names)", kind=str,
                                metavar="A,B")


_D = CompareRun()  # the defaults `compare` takes


def compare(dir_a: Path, dir_b: Path, shared_only: bool = _D.shared_only, n_boot: int = 5000) -> dict:
    """{"a", "b": {group: Wilson cell, ..., "total"}, "diff": paired_difference, "episodes": pairs}."""
    a, b = load_eval(dir_a), load_eval(dir_b)
    keys = check_same_scenes(str(dir_a), a, str(dir_b), b, shared_only)
    ra = [r for r in a[1] if r["key"] in keys]
    rb = [r for r in b[1] if r["key"] in keys]

    def rates(recs: list[dict]) -> dict:
        out = {}
        for g, _ in TABLE_COLUMNS:
            sel = [r for r in recs if (r["group"] != "id" if g == "total" else r["group"] == g)]
            if sel:
                out[g] = cell(sum(bool(r["success"]) for r in sel), len(sel))
        return out

    return {"a": rates(ra), "b": rates(rb), "diff": paired_difference(ra, rb, n_boot=n_boot), "episodes": len(keys),
            "dirs": [str(dir_a), str(dir_b)]}


def totals_only(directory: Path) -> dict | None:
    """The results.json of an `import-eval` directory that holds category totals only (nothing to pair), else None."""
    directory = Path(directory)
    path = directory / "results.json"
    if (directory / "episodes.jsonl").is_file() or not path.is_file():
        return None
    res = json.loads(path.read_text())
    source = res.get("source") if isinstance(res.get("source"), dict) else {}
    return res if source.get("format") and not source.get("paired") else None


def unpaired(dir_a: Path, dir_b: Path) -> dict | None:
    """{"a", "b": results.json, "reason"} when one of the two holds totals only (the two cannot be paired); None
    when both hold episodes. Another suite is refused either way."""
    totals = [totals_only(d) for d in (dir_a, dir_b)]
    if not any(totals):
        return None
    res = []
    for d, t in zip((dir_a, dir_b), totals):
        path = Path(d) / "results.json"
        if t is None and not path.is_file():
            raise CompareError(f"compare: {path} not found; give an `eval --out` or `import-eval --out` directory")
        res.append(t or json.loads(path.read_text()))
    if res[0].get("suite") != res[1].get("suite"):
        raise CompareError(f"compare: {dir_a} is an evaluation on suite {res[0].get('suite')!r}, {dir_b} on "
                           f"{res[1].get('suite')!r}; compare evaluations of one suite")
    d, t = next((d, t) for d, t in zip((dir_a, dir_b), totals) if t)
    return {"a": res[0], "b": res[1], "paired": False,
            "reason": f"{d} holds category totals only ({t['source'].get('reason') or 'no per-instance outcomes'})"}


def unpaired_markdown(res: dict, name_a: str, name_b: str) -> str:
    columns = PLUS_COLUMNS if res["a"].get("suite") == "libero-plus" else TABLE_COLUMNS
    table = comparison_table([res["a"], res["b"]], labels=[name_a, name_b], columns=columns)
    return (f"The two cannot be paired: {res['reason']}. Side by side, unpaired (success in % ± half the 95 % Wilson "
            f"interval; no paired difference):\n\n{table}")


def markdown(res: dict, name_a: str, name_b: str) -> str:
    cols = [(k, t) for k, t in TABLE_COLUMNS if k in res["a"] or k in res["b"]]
    lines = ["| | " + " | ".join(t for _, t in cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for name, side in ((name_a, "a"), (name_b, "b")):
        lines.append(f"| {name} | " + " | ".join(format_cell(res[side].get(k)) for k, _ in cols) + " |")
    d = res["diff"]
    lines.append(f"| {name_a} − {name_b} | " + " | ".join(format_diff(d.get(k)) for k, _ in cols) + " |")
    p = d.get("total", d["all"])["p"]
    return (f"Success in % ± half the 95 % Wilson interval; the difference on {res['episodes']} paired episodes "
            f"(95 % bootstrap interval; Total's two-sided p = {p:.3g}):\n\n" + "\n".join(lines) + "\n")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, CompareRun)


def run(args) -> int:
    job = from_args(args, CompareRun)  # a parsed command line, or a CompareRun
    names = job.names.split(",") if job.names else [Path(job.eval_a).name, Path(job.eval_b).name]
    if len(names) != 2:
        raise CompareError(f"compare: --names expects two comma-separated names, found {job.names!r}")
    res = unpaired(job.eval_a, job.eval_b)
    if res is not None:
        print(unpaired_markdown(res, *names))
    else:
        res = compare(job.eval_a, job.eval_b, job.shared_only)
        print(markdown(res, *names))
    if job.json:
        from worldpilot.fileio import write_json

        write_json(job.json, res)
    return 0

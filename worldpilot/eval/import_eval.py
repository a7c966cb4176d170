"""`worldpilot import-eval`: the release's LIBERO-Plus evaluation files read into our evaluation's tables.

    worldpilot import-eval outputs/libero_plus/logs/RUN_STAMP --out eval/release [--libero-plus-root CLONE]
    worldpilot compare eval/plus-ours eval/release --shared-only

The files are the ones the release's LIBERO-Plus evaluation writes (`<suite>.json`, `<suite>.log`,
`overall_results.json`; their formats: eval/release_files.py). Every file given (directories are searched) is read
and checked. Per category and Total (every instance pooled, as the benchmark's) they become `results.json` and
`table.md` in our format, with a table per suite. With `--libero-plus-root` (the benchmark's clone) the logs' episodes
are matched to instance ids, each checked by its logged instruction, and written as `episodes.jsonl` records keyed as
our `--suite libero-plus` records are (`plus/<suite>/<id>`), so that `worldpilot compare` pairs them with one of ours;
otherwise, or when the ids cannot be matched (the reason is printed and recorded), only the category totals are
imported and `compare` shows the two side by side, unpaired. A resumed run (`--start-task-id`) is rebuilt from its
segments' logs; its json alone undercounts and is refused.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from worldpilot.eval import report
from worldpilot.eval.release_files import (
    FORMAT,
    OVERALL,
    ImportEvalError,
    Segment,
    bad,
    category_name,
    find_files,
    read_counts,
    read_log,
)
from worldpilot.fileio import write_json
from worldpilot.settings import add_fields, from_args, setting
from worldpilot.sim.libero import plus

# ---- episodes to instances ----------------------------------------------------------------------------------------


def _norm(text: str) -> str:
    return " ".join(text.split()).lower()


def pair(segments: list[Segment], root) -> tuple[list[dict], dict[str, list], str | None]:
    """(our episode records, {suite: the clone's instances}, why not) for the logs' episodes: task id t is instance
    t + 1 of the clone's classification, checked by its instruction. A task id in two logs takes the later log's
    (by the logs' first timestamps). Without a clone, or when an id does not match, no records and the reason."""
    if not segments:
        return [], {}, "the result files hold category totals only (no <suite>.log among them)"
    if root is None:
        return [], {}, ("without --libero-plus-root the logs' task ids cannot be matched to instances and their "
                        "categories")
    suites = sorted({s.suite for s in segments}, key=plus.SUITES.index)
    insts = {s: plus.catalog(root, suites=(s,), check=lambda _i: []) for s in suites}
    latest: dict[tuple[str, int], tuple[Segment, str, bool]] = {}
    for seg in sorted(segments, key=lambda g: (g.stamp, str(g.path))):
        for t, text, ok in seg.episodes:
            latest[(seg.suite, t)] = (seg, text, ok)
    records = []
    for (suite, t), (seg, text, ok) in sorted(latest.items(), key=lambda kv: (plus.SUITES.index(kv[0][0]), kv[0][1])):
        by_id = {i.id: i for i in insts[suite]}
        inst = by_id.get(t + 1)
        if inst is None:
            return [], insts, (f"{seg.path}: task id {t} has no instance {t + 1} in the clone's {suite} "
                               f"({len(by_id)} instances): another version of the benchmark")
        if _norm(text) != _norm(inst.instruction):
            return [], insts, (f"{seg.path}: task id {t} ran {text!r}, where the clone's instance {inst.id} "
                               f"({inst.name}) gives {inst.instruction!r}: another version of the benchmark")
        records.append({"key": inst.key, "group": inst.axis, "level": inst.level, "episode": inst.id, "base_seed": 0,
                        "task": inst.task, "instance": inst.name, "suite": suite, "success": ok, "instruction": text,
                        "source": str(seg.path)})
    return records, insts, None


# ---- per suite: which numbers ------------------------------------------------------------------------------------


def _from_records(records: list[dict]) -> dict[str, tuple[int, int]]:
    out = {a: (0, 0) for a in plus.COLUMNS}
    for r in records:
        s, n = out[r["group"]]
        out[r["group"]] = (s + bool(r["success"]), n + 1)
    return {a: c for a, c in out.items() if c[1]}


def _size_mismatch(counts: dict[Path, dict], insts: dict[str, list]) -> str | None:
    """Why the clone is not the benchmark the release ran, if a `<suite>.json`'s category sizes say so."""
    for path, c in counts.items():
        if path.stem not in insts:
            continue
        for a, (_, n) in c.items():
            size = sum(1 for i in insts[path.stem] if i.axis == a)
            if n != size:
                return (f"{path}: {category_name(a)} total_count {n}, where the clone's {path.stem} has {size}: "
                        "another version of the benchmark")
    return None


def _check_json(path: Path, counts: dict, seg: Segment | None, records: list[dict]) -> None:
    """A `<suite>.json` against the log of its own run (the log beside it): the same successes, per category when
    that log's episodes are all matched to instances."""
    if seg is None:
        return
    ran = {t for t, _, _ in seg.episodes}
    mine = [r for r in records if r["suite"] == seg.suite and r["source"] == str(seg.path)]
    if mine and len(mine) == len(ran):
        got = _from_records(mine)
        for a, (s, _) in counts.items():
            if s != got.get(a, (0, 0))[0]:
                raise bad(path, f"{category_name(a)}.success_count", f"{got.get(a, (0, 0))[0]}, the successes of "
                          f"its log {seg.path.name}", s)
    elif sum(s for s, _ in counts.values()) != sum(ok for _, _, ok in seg.episodes):
        raise bad(path, "success_count (all categories)", f"{sum(ok for _, _, ok in seg.episodes)}, the successes "
                  f"of its log {seg.path.name}", sum(s for s, _ in counts.values()))


def suite_counts(counts: dict[Path, dict], segments, records, insts) -> dict[str, tuple[dict, str]]:
    """{suite: ({axis: (successes, instances)}, where from)}: the episodes when they cover every instance of the
    suite, else the one complete run's `<suite>.json`; a resumed run's json alone is refused (it undercounts)."""
    by_log = {s.path.with_suffix(".json"): s for s in segments}
    out: dict[str, tuple[dict | None, str]] = {}
    resumed: dict[str, tuple[Path, int]] = {}
    for path, c in counts.items():
        seg = by_log.get(path)
        _check_json(path, c, seg, records)
        if seg is not None and seg.start > 0:
            resumed.setdefault(path.stem, (path, seg.start))
            continue
        if path.stem in out:
            raise ImportEvalError(f"{path}: a second complete result for {path.stem} (the first: {out[path.stem][1]});"
                                  " give one run's files")
        out[path.stem] = (c, str(path))
    for suite in sorted({r["suite"] for r in records}, key=plus.SUITES.index):
        mine = [r for r in records if r["suite"] == suite]
        if len(mine) == len(insts[suite]) or suite not in out:
            out[suite] = (_from_records(mine), "the logs' episodes")
    for suite, (path, start) in resumed.items():
        if suite not in out:
            raise ImportEvalError(f"{path}: written by a run resumed at task {start} (its log's start_task_id), so its "
                                  f"success_count covers tasks {start}.. only; give the earlier runs' logs too, with "
                                  f"--libero-plus-root CLONE, to rebuild {suite}'s categories from the episodes")
    for seg in segments:
        if seg.suite not in out:
            raise ImportEvalError(f"{seg.path}: no {seg.suite}.json beside it and no instance ids for its episodes "
                                  "(give --libero-plus-root CLONE, the benchmark's clone)")
    return {s: out[s] for s in sorted(out, key=plus.SUITES.index)}


# ---- the tables -------------------------------------------------------------------------------------------------


def _cells(counts: dict[str, tuple[int, int]]) -> tuple[dict, dict]:
    groups = {a: report.cell(*counts[a]) for a in plus.COLUMNS if a in counts}
    return groups, report.cell(sum(s for s, _ in counts.values()), sum(n for _, n in counts.values()))


def _pooled(per_suite: dict[str, dict]) -> dict[str, tuple[int, int]]:
    out: dict[str, tuple[int, int]] = {}
    for c in per_suite.values():
        for a, (s, n) in c.items():
            s0, n0 = out.get(a, (0, 0))
            out[a] = (s0 + s, n0 + n)
    return out


def _overall(paths: list[Path], per_suite: dict[str, dict], notes: list[str]) -> dict | None:
    """The category counts of `overall_results.json` when nothing per suite was given, else checked against the
    suites' sums (when all four are there: it pools the four)."""
    if len(paths) > 1:
        raise ImportEvalError(f"{paths[1]}: a second {OVERALL} (the first: {paths[0]}); give one run's files")
    if not paths:
        return None
    counts = read_counts(paths[0], overall=True)
    if not per_suite:
        notes.append(f"{paths[0]} alone: the four suites pooled, no per-suite split")
        return counts
    if set(per_suite) != set(plus.SUITES):
        notes.append(f"{paths[0]} not used: it pools all four suites, the suites given are {sorted(per_suite)}")
        return None
    summed = _pooled(per_suite)
    for a, c in counts.items():
        if summed.get(a) != c:
            raise bad(paths[0], f"{category_name(a)}", f"the suites' sum, success_count {summed.get(a, (0, 0))[0]} of "
                      f"total_count {summed.get(a, (0, 0))[1]}", {"success_count": c[0], "total_count": c[1]})
    return None


@dataclass(frozen=True)
class ImportEvalRun:
    """One `worldpilot import-eval` run; its arguments are derived from these fields (worldpilot/settings.py)."""

    logs: tuple[Path, ...] = setting(None, "the release's evaluation log directories (LOG_DIR: <suite>.json, "
                                           "<suite>.log, overall_results.json; searched through) or those files",
                                     kind=Path, nargs="+", metavar="LOGS", positional=True)
    out: Path = setting(None, "where results.json, table.md (and with the instance ids, episodes.jsonl) go",
                        kind=Path, required=True)
    libero_plus_root: Path | None = setting(None, "a clone of https://github.com/sylvestf/LIBERO-plus: the logs' task "
                                                  "ids become instance ids (checked by their instructions), so that "
                                                  "`compare` pairs them with our evaluation", kind=Path)
    label: str = setting("release", "the row's name in the tables")


_D = ImportEvalRun()  # the defaults `import_release` takes


def import_release(paths, out_dir, root=None, label: str = _D.label) -> dict:
    """Read the release's evaluation files (module docstring) into `out_dir` in our format; returns results.json."""
    out = Path(out_dir)
    cfg = out / "eval_config.json"
    if cfg.is_file() and json.loads(cfg.read_text()).get("format") != FORMAT:
        raise ImportEvalError(f"--out {out}: holds an evaluation of ours ({cfg}); give import-eval a directory of "
                              "its own")
    jsons, overall, logs = find_files(paths)
    counts = {p: read_counts(p) for p in jsons}
    segments = [read_log(p) for p in logs]
    records, insts, why = pair(segments, root)
    mismatch = _size_mismatch(counts, insts) if records else None
    if mismatch:
        records, why = [], mismatch
    notes = [f"not paired: {why}"] if why else []
    per = suite_counts(counts, segments, records, insts)
    by_suite = {s: c for s, (c, _) in per.items()}
    pooled = _overall(overall, by_suite, notes) or _pooled(by_suite)
    res = _results(pooled, per, records, insts, segments, label, root)
    res["source"] = {"format": FORMAT, "files": [str(p) for p in jsons + overall + logs], "paired": bool(records),
                     "reason": why, "notes": notes, "suites": {s: {"from": src, **_suite_cells(c)}
                                                               for s, (c, src) in per.items()}}
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("episodes.jsonl", "eval_config.json"):
        (out / stale).unlink(missing_ok=True)  # a re-import without the ids must not leave old pairs behind
    if records:
        (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        write_json(out / "eval_config.json", {"suite": "libero-plus", "format": FORMAT, "imported_from":
                                              res["source"]["files"], "checkpoint": res["checkpoint"]})
    write_json(out / "results.json", res)
    (out / "table.md").write_text(markdown(res))
    return res


def _suite_cells(counts: dict) -> dict:
    groups, total = _cells(counts)
    return {"groups": groups, "total": total}


def _results(pooled, per, records, insts, segments, label, root) -> dict:
    """results.json: report.summarize's when every suite's numbers are its episodes (levels included), else the
    cells of the counts; with the LIBERO-Plus counts our `--suite libero-plus` reports carry."""
    every = bool(records) and all(src == "the logs' episodes" for _, src in per.values())
    seeds = sorted({s.seed for s in segments if s.seed is not None})
    ckpts = sorted({s.checkpoint for s in segments if s.checkpoint})
    meta = {"preset": None, "seed": seeds[0] if len(seeds) == 1 else seeds, "checkpoint": ckpts[0] if len(ckpts) == 1
            else (ckpts or None)}
    if every:
        levels = sorted({r["level"] for r in records})
        groups = [a for a in plus.COLUMNS if any(r["group"] == a for r in records)]
        tasks = sorted({r["task"] for r in records})
        res = report.summarize(records, groups=groups, levels=levels, tasks=tasks, suite="libero-plus", **meta)
    else:
        groups, total = _cells(pooled)
        res = {"suite": "libero-plus", **meta, "episodes": total["episodes"], "groups": groups, "total": total,
               "tasks": {}, "timing": {}}
    selected = {a: n for a, (_, n) in pooled.items()}
    if every:  # the clone's instances of the suites run, whether the logs reach them all or not
        selected = {a: sum(1 for s in per for i in insts[s] if i.axis == a) for a in plus.COLUMNS}
    cats = {a: {"selected": selected.get(a, 0), "run": res["groups"].get(a, {}).get("episodes", 0), "skipped": 0}
            for a in plus.COLUMNS}
    run = sum(c["run"] for c in cats.values())
    res["label"] = label
    res["libero_plus"] = {"categories": cats, "selected": sum(c["selected"] for c in cats.values()), "run": run,
                          "skipped": 0, "complete": run == sum(c["selected"] for c in cats.values()),
                          "suites": list(per) or None, "limit": None, "instruction": "benchmark",
                          "root": None if root is None else str(root), "skipped_needs": {}}
    return res


def markdown(res: dict) -> str:
    """table.md: our `--suite libero-plus` report of the imported numbers, then one row per suite and where the
    numbers came from."""
    src = res["source"]
    text = report.plus_markdown(res)
    if not any("levels" in c for c in res["groups"].values()):  # category totals: no level to show
        text = text.split("\n## Success by difficulty level")[0]
    parts = [text.rstrip("\n"), "\n## Per suite\n"]
    rows = [{"groups": c["groups"], "total": c["total"]} for c in src["suites"].values()]
    if rows:
        parts.append(report.comparison_table(rows, labels=list(src["suites"]), first_column="Suite",
                                             columns=report.PLUS_COLUMNS).rstrip("\n"))
    parts.append("\n## Imported from\n")
    parts.append(f"The release's LIBERO-Plus evaluation ({FORMAT}: examples/LIBERO-plus/eval_files/eval_libero.py); "
                 + ("the episodes are paired with instance ids (`worldpilot compare` pairs them with ours)."
                    if src["paired"] else "category totals only: `worldpilot compare` shows them beside ours, "
                    "unpaired."))
    parts += [f"- {s}: {v['from']}" for s, v in src["suites"].items()] + [f"- {n}" for n in src["notes"]]
    return "\n".join(parts) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_fields(p, ImportEvalRun)


def run(args) -> int:
    job = from_args(args, ImportEvalRun)  # a parsed command line, or an ImportEvalRun
    res = import_release(job.logs, job.out, job.libero_plus_root, job.label)
    print(report.plus_table([res]))
    if not res["source"]["paired"]:
        print(f"not paired with instance ids: {res['source']['reason']}")
    print(f"wrote {job.out / 'results.json'}, {job.out / 'table.md'}"
          + (f", {job.out / 'episodes.jsonl'}" if res["source"]["paired"] else ""))
    return 0

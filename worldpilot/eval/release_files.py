"""The release's LIBERO-Plus evaluation files, read and checked (`worldpilot import-eval`, eval/import_eval.py).

What the release's `examples/LIBERO-plus/eval_files/eval_libero.py` (ZefuLin/WorldPilot a30e1fb) leaves in its log
directory (`--log-path`, the batch scripts' LOG_DIR), per LIBERO suite:

- `<suite>.json`: `{category: {"total_count", "success_count"}}` under the benchmark's seven category names
  (task_classification.json's). `total_count` counts every instance of the category in the suite, run or not;
  `success_count` this run's successes, only those from `--start-task-id` on when the run was a resumed one.
- `<suite>.log`: its log, `%(asctime)s [%(levelname)s] %(message)s` (the scripts `tee` the console into the same
  file, so tqdm's bars and stray prints sit between the records): an `Arguments: {...}` JSON block
  (`task_suite_name`, `start_task_id`, `num_trials_per_task`, `seed`, `pretrained_path`, ...), then for task id
  t = start_task_id, start_task_id + 1, ... one `Task: <instruction>` record and one `Success: True|False`, each
  followed by `# episodes completed so far: n`. Task id t is instance id t + 1 of the suite's classification.
- `aggregate_results.py` adds `overall_results.json` over the four suites: `{"overall" and each category:
  {"total_count", "success_count", "success_rate"}}`.

A malformed file raises `ImportEvalError`: one line naming the file, the field, what was expected and what was found.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from worldpilot.errors import UserError
from worldpilot.sim.libero import plus

FORMAT = "worldpilot-release"
_SUITE_FILE = re.compile(rf"^({'|'.join(plus.SUITES)})\.(json|log)$")
OVERALL = "overall_results.json"
_ARGS = re.compile(r"\[INFO\] Arguments: (\{\n.*?\n\})", re.S)
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \[", re.M)
_EVENT = re.compile(r"\[INFO\] (?:\nTask: (?P<task>[^\r\n]*)|Success: (?P<ok>True|False)\b|"
                    r"# episodes completed so far: (?P<n>\d+))")


class ImportEvalError(UserError, ValueError):
    """A release evaluation file that cannot be read as its format says: the file, the field, expected, found."""


def bad(path: Path, name: str, expected: str, found) -> ImportEvalError:
    return ImportEvalError(f"{path}: field {name!r}: expected {expected}, found {found!r}")


# ---- the files ------------------------------------------------------------------------------------------------


def find_files(paths) -> tuple[list[Path], list[Path], list[Path]]:
    """(the `<suite>.json` files, the `overall_results.json` files, the `<suite>.log` files) in `paths` (files, or
    directories searched through)."""
    found: list[Path] = []
    for p in (Path(x) for x in paths):
        if p.is_dir():
            found += sorted(q for q in p.rglob("*") if q.is_file() and (_SUITE_FILE.match(q.name)
                                                                        or q.name == OVERALL))
        elif p.is_file():
            if not (_SUITE_FILE.match(p.name) or p.name == OVERALL):
                raise ImportEvalError(f"{p}: expected one of the release's evaluation files (<suite>.json, "
                                      f"<suite>.log with <suite> one of {list(plus.SUITES)}, or {OVERALL}), found "
                                      "another name")
            found.append(p)
        else:
            raise ImportEvalError(f"{p}: no such file or directory")
    found = sorted(set(found))
    jsons = [p for p in found if p.suffix == ".json" and p.name != OVERALL]
    logs = [p for p in found if p.suffix == ".log"]
    overall = [p for p in found if p.name == OVERALL]
    if not found:
        raise ImportEvalError(f"{', '.join(map(str, paths))}: expected the release's evaluation files (<suite>.json, "
                              f"<suite>.log, {OVERALL}), found none")
    return jsons, overall, logs


def read_counts(path: Path, overall: bool = False) -> dict[str, tuple[int, int]]:
    """{axis: (successes, instances)} of a `<suite>.json` (or, `overall`, of `overall_results.json`: its rates and
    its "overall" entry checked against the counts)."""
    try:
        data = json.loads(path.read_text())
    except ValueError as err:
        raise ImportEvalError(f"{path}: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise bad(path, "(top level)", "a map of category names to counts", type(data).__name__)
    out = {}
    for name, entry in data.items():
        if overall and name == "overall":
            continue
        if name not in plus.CATEGORIES:
            raise bad(path, name, f"a category name, one of {list(plus.CATEGORIES)}", name)
        out[plus.CATEGORIES[name]] = _entry(path, name, entry, overall)
    if overall:
        if "overall" not in data:
            raise bad(path, "overall", "the four suites' pooled counts (aggregate_results.py writes them)", None)
        pooled = _entry(path, "overall", data["overall"], True)
        summed = (sum(s for s, _ in out.values()), sum(n for _, n in out.values()))
        if pooled != summed:
            raise bad(path, "overall", f"the categories' sums, success_count {summed[0]} of total_count {summed[1]}",
                       data["overall"])
    return out


def _entry(path: Path, name: str, entry, rate: bool) -> tuple[int, int]:
    if not isinstance(entry, dict):
        raise bad(path, name, "a map with total_count and success_count", entry)
    n, s = entry.get("total_count"), entry.get("success_count")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise bad(path, f"{name}.total_count", "an integer >= 0", n)
    if not isinstance(s, int) or isinstance(s, bool) or not 0 <= s <= n:
        raise bad(path, f"{name}.success_count", f"an integer from 0 to its total_count ({n})", s)
    if rate:
        r = entry.get("success_rate")
        if not isinstance(r, (int, float)) or isinstance(r, bool) or (n and abs(r - s / n) > 1e-9):
            raise bad(path, f"{name}.success_rate", f"success_count / total_count = {s / n if n else 0.0}", r)
    return s, n


@dataclass
class Segment:
    """One run of eval_libero.py as its log tells it: the suite, the first task id, and per task id run from there on
    (instruction, success)."""

    path: Path
    suite: str
    start: int
    stamp: str
    seed: int | None
    checkpoint: str | None
    episodes: list[tuple[int, str, bool]] = field(default_factory=list)


def read_log(path: Path) -> Segment:
    """The `Arguments` block and the episodes of one `<suite>.log`."""
    text = path.read_text(errors="replace")
    m = _ARGS.search(text)
    if m is None:
        raise bad(path, "Arguments", "the 'Arguments: {...}' block eval_libero.py logs at its start", None)
    try:
        args = json.loads(m.group(1))
    except ValueError as err:
        raise bad(path, "Arguments", f"a JSON block ({err})", m.group(1)[:60]) from None
    suite, start, trials = args.get("task_suite_name"), args.get("start_task_id"), args.get("num_trials_per_task")
    if suite not in plus.SUITES or suite != path.stem:
        raise bad(path, "Arguments.task_suite_name", f"the file's suite, {path.stem!r}", suite)
    if not isinstance(start, int) or isinstance(start, bool) or start < 0:
        raise bad(path, "Arguments.start_task_id", "an integer >= 0", start)
    if trials != 1:
        raise bad(path, "Arguments.num_trials_per_task", "1 (LIBERO-Plus: one trial per instance)", trials)
    stamp = _STAMP.search(text)
    seg = Segment(path, suite, start, stamp.group(1) if stamp else "", args.get("seed"), args.get("pretrained_path"))
    task, counted = None, None
    for ev in _EVENT.finditer(text, m.end()):
        if ev.group("task") is not None:
            task = ev.group("task")
        elif ev.group("ok") is not None:
            if task is None:
                raise bad(path, "Task", f"a 'Task: ...' record before episode {len(seg.episodes) + 1}'s 'Success:'",
                           None)
            seg.episodes.append((start + len(seg.episodes), task, ev.group("ok") == "True"))
            task = None
        else:
            counted = int(ev.group("n"))
    if counted is not None and counted != len(seg.episodes):
        raise bad(path, "# episodes completed so far", f"{len(seg.episodes)} (its 'Success:' records)", counted)
    return seg


def category_name(axis: str) -> str:
    """The benchmark's category name of one of our axes ("camera" -> "Camera Viewpoints")."""
    return next(k for k, v in plus.CATEGORIES.items() if v == axis)

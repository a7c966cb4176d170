"""What a study leaves to commit (`worldpilot study --results DIR`), its run history, and `--report-only`.

DIR gets the report (study.md, study.json, the figures), run.json (the command, git revision, machine, date, sizes,
every invocation's wall time and the shared stages' seconds) and per cell cells/<cell>_s<seed>/: the evaluation's
results.json, table.md and eval_config.json, its episodes without the per-step timings (episodes.jsonl: key, group,
level, task, success, steps) and cell.json (the exact commands, training and evaluation seconds). No checkpoint:
the directory stays a few MB, and `worldpilot study --report-only --out DIR` rebuilds the report from it alone.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import threading
import time
from pathlib import Path

from worldpilot.errors import UserError
from worldpilot.experiments.study_report import SLIM_KEYS, write_report
from worldpilot.fileio import atomic_write, sha256_file, write_json

EVAL_FILES = ("results.json", "table.md", "eval_config.json")


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def git_revision() -> str:
    """HEAD of the checkout this package runs from (with "-dirty" for uncommitted changes), or "unknown"."""
    repo = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


def machine() -> dict:
    """The CPU model and count, memory, OS and the versions the numbers depend on."""
    import torch

    def first(path: str, key: str) -> str | None:
        try:
            return next((ln.split(":", 1)[1].strip() for ln in Path(path).read_text().splitlines()
                         if ln.startswith(key)), None)
        except OSError:
            return None

    mem = first("/proc/meminfo", "MemTotal")
    return {"cpu": first("/proc/cpuinfo", "model name") or platform.processor(), "cpus": os.cpu_count(),
            "memory": mem, "os": platform.platform(), "python": platform.python_version(), "torch": torch.__version__}


HEARTBEAT_S = 120.0  # how often a running study rewrites its history entry (`heartbeat`)
_HISTORY = threading.Lock()  # the cell hook and the heartbeat both rewrite history.json


def heartbeat(out: Path, results: Path | None, t0: float, ran, total: int,
              every: float = HEARTBEAT_S) -> threading.Event:
    """Rewrite this invocation's history entry (and its copy in `results`) every `every` seconds from a daemon
    thread, `ran()` cells run so far, until the returned event is set: an invocation killed between two cells (a
    session's end) keeps its wall time up to the last beat, not only up to its last finished cell."""
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(every):
            history(out, t0, ran(), total)
            if results is not None:
                copy_history(out, results)
    threading.Thread(target=beat, name="study-heartbeat", daemon=True).start()
    return stop


def copy_history(src: Path, dest: Path) -> bool:
    """DEST/history.json := SRC/history.json, whole or not at all (the cell hook and the heartbeat both copy it, and
    a kill mid-copy must not truncate the committed record); -> False when SRC has none."""
    if not (src / "history.json").is_file():
        return False
    with _HISTORY:
        atomic_write(dest / "history.json", lambda tmp: shutil.copyfile(src / "history.json", tmp))
    return True


def history(out: Path, t0: float, ran: int, total: int) -> list[dict]:
    """DIR/history.json with this invocation appended (start, end, wall seconds, cells run, git revision)."""
    with _HISTORY:
        return _history(out, t0, ran, total)


def _history(out: Path, t0: float, ran: int, total: int) -> list[dict]:
    path = out / "history.json"
    runs = json.loads(path.read_text()) if path.is_file() else []
    if not runs and (out / "study.json").is_file():  # a study run before the history was kept: its own record
        old = json.loads((out / "study.json").read_text())
        if "seconds" in old:
            runs.append({"seconds": old["seconds"], "note": "a run before history.json was kept (its study.json)"})
    now = time.time()
    entry = {"started": _iso(t0), "ended": _iso(now), "seconds": round(now - t0, 1), "cells_run": ran,
             "cells": total, "git": git_revision()}
    # written again after every finished cell and every heartbeat: a killed invocation keeps its entry so far
    runs = [r for r in runs if r.get("started") != entry["started"]] + [entry]
    write_json(path, runs)
    return runs


def _slim(src: Path, dst: Path) -> None:
    lines = [json.dumps({k: r[k] for k in SLIM_KEYS if k in r})
             for r in (json.loads(ln) for ln in src.read_text().splitlines() if ln.strip())]
    atomic_write(dst, lambda tmp: tmp.write_text("\n".join(lines) + "\n"))


def _train_seconds(run: Path) -> float | None:
    try:
        rows = (run / "log.jsonl").read_text().splitlines()
        return round(float(json.loads(rows[-1])["train_s"]), 1)
    except (OSError, IndexError, KeyError, ValueError):
        return None


def cell_inputs(out: Path, commands: list[list[str]], files: list[Path], known: dict | None = None) -> dict:
    """What a cell's result depends on, comparable across machines and sessions: its commands with the study
    directory written as OUT, and the sha256 of the weight files it reads (its WAM's, its encoder's), so a cell
    made with another WAM never counts as this one. `known`: digests already computed (file -> sha256), shared by
    the cells of one grid, which read the same few weight files."""
    root, pkg = str(out), str(Path(__file__).resolve().parents[1])  # the package's shipped weights: PKG
    cmds = [[a.replace(pkg, "PKG").replace(root, "OUT") for a in cmd] for cmd in commands]
    known = {} if known is None else known
    digests = {}
    for d in files:
        for f in sorted(Path(d).glob("*.safetensors")):  # the weights, not the records beside them (dates, paths)
            if f not in known:
                known[f] = sha256_file(f)
            digests[f"{Path(d).name}/{f.name}"] = known[f]
    return {"commands": cmds, "files": digests}


def export_cell(out: Path, dest: Path, name: str, commands: list[list[str]], inputs: dict | None) -> bool:
    """Copy finished cell `name` of study `out` to `dest` (results, table, eval config, slim episodes, cell.json
    with its commands, seconds and inputs); -> False when it has no finished evaluation."""
    src, d = out / "cells" / name, dest / "cells" / name
    if not (src / "eval" / "results.json").is_file():
        return False
    d.mkdir(parents=True, exist_ok=True)
    for f in EVAL_FILES:
        shutil.copyfile(src / "eval" / f, d / f)
    _slim(src / "eval" / "episodes.jsonl", d / "episodes.jsonl")
    res = json.loads((src / "eval" / "results.json").read_text())
    rec = {"commands": [["worldpilot", *cmd] for cmd in commands], "train_s": _train_seconds(src / "run"),
           "eval_s": res.get("wall_s")}
    if (src / "restored.json").is_file():  # brought back from an earlier session's export: keep its record
        rec = json.loads((src / "restored.json").read_text())
    elif inputs is not None:
        rec["inputs"] = inputs
    write_json(d / "cell.json", rec)
    copy_history(out, dest)
    return True


def restore_cells(out: Path, dest: Path, names_inputs: dict[str, dict]) -> list[str]:
    """Bring back into study `out` the cells an earlier session exported to `dest` (`--results`) whose inputs
    (`cell_inputs`) are this grid's: a session's finished cells survive a new checkout that has only the committed
    export. A cell exported without inputs, or with others (another WAM, other commands), is run again. -> the
    names restored."""
    restored = []
    for name, inputs in names_inputs.items():
        src, d = dest / "cells" / name, out / "cells" / name
        if (d / "eval" / "results.json").is_file() or not (src / "cell.json").is_file():
            continue
        rec = json.loads((src / "cell.json").read_text())
        if rec.get("inputs") != inputs or not all((src / f).is_file() for f in (*EVAL_FILES, "episodes.jsonl")):
            continue
        (d / "eval").mkdir(parents=True, exist_ok=True)
        for f in (*EVAL_FILES, "episodes.jsonl"):
            shutil.copyfile(src / f, d / "eval" / f)
        write_json(d / "restored.json", rec)
        restored.append(name)
    if restored and not (out / "history.json").is_file():  # the earlier sessions' wall times count on
        if not copy_history(dest, out) and (dest / "run.json").is_file():
            earlier = json.loads((dest / "run.json").read_text()).get("history")
            if earlier:
                write_json(out / "history.json", earlier)
    return restored


def export(out: Path, dest: Path, cells: list, seeds: list[int], meta: dict, commands: dict,
           inputs: dict | None = None) -> Path:
    """Copy what the report needs from study directory `out` to `dest` and write the report there from it."""
    for c in cells:
        for s in seeds:
            name = f"{c.name}_s{s}"
            if name in commands:
                export_cell(out, dest, name, commands[name], (inputs or {}).get(name))
    stages = json.loads((out / "timings.json").read_text()) if (out / "timings.json").is_file() else {}
    cmd = f"worldpilot study --grid {meta['grid']} --out {out} --results {dest}"
    run = {"command": cmd, "git": git_revision(), "machine": machine(), "exported": _iso(time.time()), **meta,
           "seeds": seeds, "shared_stages_s": stages}
    dest.mkdir(parents=True, exist_ok=True)
    write_json(dest / "run.json", run)
    write_report(dest, cells, seeds, meta)
    return dest


def report_only(out: Path, grid: str, cells: list, seeds: list[int], sizes) -> int:
    """Rewrite the report of `out` (a study or an exported directory) from its cells; run nothing."""
    if not (out / "cells").is_dir():
        raise UserError(f"study --report-only: {out / 'cells'} not found; --out must be a study directory or one "
                         "exported with --results")
    meta = {"grid": grid, "sizes": sizes.record()}
    for name in ("run.json", "history.json"):
        if (out / name).is_file():
            rec = json.loads((out / name).read_text())
            meta = {**meta, **rec} if isinstance(rec, dict) else {**meta, "history": rec}
    keep = {k: meta[k] for k in ("grid", "sizes", "seconds", "history") if k in meta}
    write_report(out, cells, seeds, keep)
    print(f"[study] rewrote {out / 'study.md'} and {out / 'study.json'} from {out / 'cells'}")
    return 0

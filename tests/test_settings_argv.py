"""Settings that write their own command line (`worldpilot.settings.to_argv`), and the demo's and the study's commands
built from them.

(a) every command's settings dataclass goes through `to_argv` and back through the real `worldpilot` parser to an
equal object: at its defaults and with each field in turn set to another value;
(b) the commands the demo (recipes smoke and default on the tabletop, default resumed, smoke on Metaworld and on
LIBERO) and the study (every grid's shared stages and every cell, fresh and resumed) build, listed without running
anything (`Stages.run` recorded), parse to the same settings as the ones recorded in tests/data/golden_commands.json,
which were built by the hand-written command lines of commit 3a0b3cd (recorded on HEAD efac2cd, whose worldpilot/ is
3a0b3cd's, from a `git archive` of it, before `to_argv` existed); the stages have the same names (the study's WAM and
prior stages are named by a hash of their commands: equal names, word-for-word equal commands), and every command is
word for word the recorded one but the few in REWORDED;
(c) recipe.py, study.py and demo.py write no `"--flag"` literal for a flag that a settings dataclass owns: their
commands come from settings objects.

`python tests/test_settings_argv.py --write` records the golden again (after a deliberate change of a command).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "tests" / "data" / "golden_commands.json"
PKG = str(REPO / "worldpilot")


def _plain(x, tmp: str):
    """Commands with the temporary directory as <TMP> and the package as <PKG> (stable across checkouts)."""
    if isinstance(x, (list, tuple)):
        return [_plain(v, tmp) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v, tmp) for k, v in x.items()}
    if isinstance(x, str):
        return x.replace(tmp, "<TMP>").replace(PKG, "<PKG>")
    return x


class _Recorder:
    """Stands in for `Stages.run`: the stages' names and commands, in order, none run. A stage named by a hash of
    its commands (the study's `_balanced`: NAME-<sha1[:8]>) is recorded as NAME-<the hash of its commands with
    <TMP> and <PKG>>, so that equal names mean word-for-word equal commands wherever the test runs."""

    def __init__(self, tmp: Path):
        self.stages = []

        def run(st, name, settings, commands):
            flat = _commands(commands)
            tag = hashlib.sha1(json.dumps(flat).encode()).hexdigest()[:8]
            if name.endswith(f"-{tag}"):
                name = name[:-8] + hashlib.sha1(json.dumps(_plain(flat, str(tmp))).encode()).hexdigest()[:8]
            self.stages.append({"stage": name, "commands": commands})
        self.run = run


def _demo(tmp: Path, recipe: str, suite: str, resumed: bool, monkeypatch) -> list[dict]:
    from worldpilot.eval import report
    from worldpilot.experiments import demo, stages

    rec = _Recorder(tmp)
    monkeypatch.setattr(stages.Stages, "run", rec.run)
    monkeypatch.setattr(demo, "_summary", lambda *a, **k: "")
    monkeypatch.setattr(report, "id_success", lambda res: {})
    monkeypatch.setattr(report, "plot_curve", lambda points, path: None)
    out = tmp / f"demo-{suite}-{recipe}{'-resumed' if resumed else ''}"
    pr = demo.preset_for(suite, recipe)
    policies = ("baseline", "full")
    for name in policies:  # the snapshots the learning curve evaluates
        for k in range(1, pr.curve_points + 1):
            step = f"step_{k * max(1, pr.policy_steps // pr.curve_points)}"
            for d, f in ((out / "runs" / name / "snapshots" / step, "snapshot.json"),
                         (out / "eval" / "curve" / name / step, "results.json")):
                d.mkdir(parents=True)
                (d / f).write_text("{}")
        if resumed:
            (out / "runs" / name / "state").mkdir(parents=True, exist_ok=True)
            (out / "runs" / name / "state" / "state.json").write_text("{}")
    if resumed:
        (out / "wam" / "train_state").mkdir(parents=True)
    assert demo.run(demo.DemoRun(recipe=recipe, out=str(out), suite=suite)) == 0
    return rec.stages


def _study(tmp: Path, grid_name: str, monkeypatch) -> dict:
    from worldpilot.experiments import stages, study

    rec = _Recorder(tmp)
    monkeypatch.setattr(stages.Stages, "run", rec.run)
    grid = study.GRIDS[grid_name]
    out = tmp / f"study-{grid_name}"
    study._shared(study.Stages(out), out, list(grid.cells), grid.sizes, list(grid.cells), grid.suite)
    cells = {}
    for s in grid.seeds:
        for c in grid.cells:
            if s in grid.seeds_of(c):
                cells[f"{c.name}_s{s}"] = study._cell_commands(out, c, s, grid.sizes, record=True,
                                                               scenes_per_seed=grid.scenes_per_seed, suite=grid.suite)
    for c in grid.cells:  # a killed cell resumes (`--resume`)
        d = out / "cells" / f"{c.name}_s0" / "run" / "state"
        d.mkdir(parents=True)
        (d / "state.json").write_text("{}")
        cells[f"{c.name}_s0-resumed"] = study._cell_commands(out, c, 0, grid.sizes, scenes_per_seed=grid.scenes_per_seed,
                                                             suite=grid.suite)
    return {"stages": rec.stages, "cells": cells}


def build_all(tmp: Path, monkeypatch) -> dict:
    """Every command the demo and the study build, by what builds them, without running any."""
    from worldpilot.experiments import study

    out = {}
    for suite, recipe, resumed in (("tabletop", "smoke", False), ("tabletop", "default", False),
                                   ("tabletop", "default", True), ("metaworld", "smoke", False),
                                   ("libero", "smoke", False)):
        with monkeypatch.context() as m:
            out[f"demo/{suite}/{recipe}{'/resumed' if resumed else ''}"] = _demo(tmp, recipe, suite, resumed, m)
    for name in study.GRIDS:
        with monkeypatch.context() as m:
            out[f"study/{name}"] = _study(tmp, name, m)
    return _plain(out, str(tmp))


def _command(name: str):
    """`worldpilot NAME`'s parser (the real one, worldpilot.cli's)."""
    import argparse

    from worldpilot.cli import build_parser

    parser = build_parser(name)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
    return parser, sub


def _parse(cmd: list[str]):
    return _command(cmd[0])[0].parse_args(cmd)


# texts for a field with a parser of its own (`kind`): the first few it reads become its test values
_TEXTS = ("1,2", "1/4", "camera,light", "latent", "libero_spatial,libero_goal", "ws://host:1", "some/dir", "3")


def _others(f):
    """Values other than field `f`'s default its flag can take, most likely valid first."""
    import dataclasses

    md, d = f.metadata, f.default
    kind = md.get("kind") or (str if md.get("repeat") or d is None else type(d))  # argparse's type (none: str)
    if isinstance(d, bool):
        return [not d]
    if md.get("choices"):
        return [c for c in md["choices"] if c != d]
    if kind is int:
        one = [3, (d or 0) + 1]
    elif kind is float:
        one = [0.25, 0.5, (d or 0) / 2, (d or 0) + 1]
    elif kind in (str, Path):
        one = [kind("some/x"), kind("x")]
    else:  # a parser of its own (eval's axes, levels, shard, the WAM's address, ...)
        one = []
        for t in _TEXTS:
            try:
                one.append(kind(t))
            except Exception:  # noqa: BLE001 (any text it refuses)
                pass
    if md.get("repeat") or md.get("nargs") is not None:
        return [tuple(one[:2])] if one else []
    return [v for v in one if v != d and not (dataclasses.is_dataclass(v))]


def _base(cls):
    """The required and positional fields of `cls` (and what it nests) filled in, the rest left out."""
    import dataclasses

    from worldpilot.settings import _is_flag

    out = {}
    for f in dataclasses.fields(cls):
        if not _is_flag(f):
            if isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory):
                out.update(_base(f.default_factory))
            continue
        if f.metadata.get("required") or f.metadata.get("positional"):
            kind = f.metadata.get("kind") or str
            v = kind(f"req/{f.name}")
            out[f.name] = (v, kind(f"req/{f.name}2")) if f.metadata.get("nargs") is not None else v
    return out


def _settings_fields(cls):
    import dataclasses

    from worldpilot.settings import _is_flag

    for f in dataclasses.fields(cls):
        if _is_flag(f):
            yield f
        elif isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory):
            yield from _settings_fields(f.default_factory)


def test_every_commands_settings_round_trip_through_to_argv():
    """Each command's settings dataclass, at its defaults and with each field in turn at another value: `to_argv`
    writes a line the command's real parser reads back to the same object; a field no value of which round-trips
    (all refused by the dataclass) is named."""
    from worldpilot.cli import COMMANDS
    from worldpilot.settings import build, from_args, to_argv

    untested = []
    for name in COMMANDS:
        parser, sub = _command(name)
        cls, nested = sub.settings_class, sub.settings_nested
        base = _base(cls)
        obj = build(cls, **base)
        for argv in (to_argv(obj), to_argv(obj, defaults=True)):
            assert from_args(parser.parse_args([name, *argv]), cls, nested) == obj, (name, argv)
        for f in _settings_fields(cls):
            done = False
            for v in _others(f):
                try:
                    other = build(cls, **{**base, f.name: v})
                except Exception:  # noqa: BLE001 (a value the dataclass refuses: try the next)
                    continue
                argv = to_argv(other)
                back = from_args(parser.parse_args([name, *argv]), cls, nested)
                assert back == other, (name, f.name, v, argv)
                assert argv != to_argv(obj) or other == obj, (name, f.name)
                done = True
                break
            if not done:
                untested.append(f"{name} {f.name}")
    assert untested == [], untested


def test_to_argv_writes_each_kind_of_flag_as_its_parser_reads_it():
    import dataclasses

    from worldpilot.settings import setting, to_argv

    @dataclasses.dataclass(frozen=True)
    class Opts:
        level: int = setting(1, "")

    @dataclasses.dataclass(frozen=True)
    class Run:
        name: str = setting(None, "", kind=str, positional=True)
        out: str = setting(None, "", kind=str, required=True)
        on: bool = setting(False, "")
        keep: bool = setting(True, "", flag="--no-keep", dest_off=True)
        extra: tuple = setting((), "", repeat=True)
        many: tuple = setting(None, "", kind=Path, nargs="+")
        size: int = setting(2, "", was="--old-size")
        maybe: str | None = setting(None, "", kind=str)
        opts: Opts = dataclasses.field(default_factory=Opts)

    run = Run(name="n", out="o", on=True, keep=False, extra=("a", "b"), many=(Path("x"), Path("y")), size=3,
              opts=Opts(level=4))
    assert to_argv(run) == ["n", "--out", "o", "--on", "--no-keep", "--extra", "a", "--extra", "b", "--many", "x",
                            "y", "--size", "3", "--level", "4"]
    assert to_argv(Run(name="n", out="o")) == ["n", "--out", "o"]  # the defaults, None, an empty repeat: unwritten
    assert to_argv(Run(name="n", out="o"), first=("size", "out", "level")) == ["n", "--size", "2", "--out", "o",
                                                                              "--level", "1"]
    assert "--old-size" not in to_argv(run, defaults=True)


def _commands(x) -> list[list[str]]:
    """The commands of a stage's lanes or a cell's list, flattened in order."""
    if x and isinstance(x[0], str):
        return [x]
    return [c for y in x for c in _commands(y)]


def _entries(data: dict) -> dict[str, list[list[str]]]:
    """(what built it, stage or cell) -> its commands, for every demo and study entry of `build_all`."""
    out = {}
    for key, v in data.items():
        if key.startswith("demo/"):
            for i, st in enumerate(v):
                out[f"{key} #{i} {st['stage']}"] = _commands(st["commands"])
        else:
            for i, st in enumerate(v["stages"]):
                out[f"{key} #{i} {st['stage']}"] = _commands(st["commands"])
            out.update({f"{key} cell {name}": _commands(cmds) for name, cmds in v["cells"].items()})
    return out


# the commands whose words changed (parsing to the same settings): a flag the hand-written line gave twice, the
# later one winning (the demo's grounding set `--steps 0` after the encoder's steps; a study cell's own view-swap
# share after the recipe's), is written once, with the value that won
REWORDED = ("demo/tabletop/smoke #1 grounding-set", "demo/metaworld/smoke #2 grounding-set",
            "demo/libero/smoke #2 grounding-set", "study/paper cell full@no-view-swap_s", "study/paper cell "
            "latent@no-view-swap_s")


# deliberate changes since the golden was recorded, (entry prefix, stage) -> the settings that now differ, as the
# new command parses them: the demo's tabletop collect runs on both cores from 100 episodes (the files are
# byte-identical at 1 and 2 workers, each episode seeded alone)
CHANGED = {("demo/tabletop/default", "collect-demos"): {"workers": 2}}


def _changed(key: str) -> dict:
    return next((d for (prefix, stage), d in CHANGED.items() if key.startswith(prefix) and key.endswith(stage)), {})


def test_the_demo_and_the_study_build_the_commands_they_built_before(tmp_path, monkeypatch):
    """Every command the demo and the study build parses, through the real `worldpilot` parser, to the same settings
    as the one recorded (tests/data/golden_commands.json, worldpilot/ at 3a0b3cd); the stages are the same, under
    the same names (the study's WAM and prior stages carry a hash of their commands); and every command is
    word for word the recorded one but those in REWORDED (a flag given twice there is written once)."""
    golden, now = _entries(json.loads(GOLDEN.read_text())), _entries(build_all(tmp_path, monkeypatch))
    assert list(now) == list(golden)
    reworded = []
    for key, cmds in now.items():
        assert len(cmds) == len(golden[key]), key
        for new, old in zip(cmds, golden[key]):
            assert new[0] == old[0], key
            parsed, recorded, changed = vars(_parse(new)), vars(_parse(old)), _changed(key)
            assert {k: parsed[k] for k in changed} == changed, key
            assert {**parsed, **{k: recorded[k] for k in changed}} == recorded, (key, new, old)
            if new != old and not changed:
                reworded.append(key)
    assert all(k.startswith(REWORDED) for k in reworded), sorted(set(reworded))
    assert all(any(k.startswith(p) and k.endswith(st) for k in now) for p, st in CHANGED), CHANGED
    assert any(k.startswith(REWORDED[-1]) for k in reworded)


SCANNED = ("worldpilot/experiments/recipe.py", "worldpilot/experiments/study.py", "worldpilot/experiments/demo.py")


def test_the_recipe_the_study_and_the_demo_write_no_flag_by_hand():
    """No string in recipe.py, study.py or demo.py is a flag some command's settings dataclass owns ("--lead-weight"):
    their commands are settings objects written by `to_argv`. A setting's own `flag=` and former spelling (`was=`)
    are its declaration, not a command line; flags inside a sentence (help, errors) are text."""
    import ast

    from worldpilot.cli import COMMANDS

    owned = {o for name in COMMANDS for a in _command(name)[1]._actions if getattr(a, "setting", None) is not None
             for o in a.option_strings}
    assert {"--lead-weight", "--replan-every", "--kick", "--no-progress", "--oracle-prior"} <= owned
    found = []
    for rel in SCANNED:
        tree = ast.parse((REPO / rel).read_text())
        declared = {id(k.value) for node in ast.walk(tree) if isinstance(node, ast.Call)
                    for k in node.keywords if k.arg in ("flag", "was")}
        found += [f"{rel}:{node.lineno}: {node.value!r}" for node in ast.walk(tree)
                  if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in owned
                  and id(node) not in declared]
    assert found == [], found


def _write() -> None:
    import tempfile

    import pytest

    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        data = build_all(Path(tmp), mp)
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {GOLDEN}")


if __name__ == "__main__" and "--write" in sys.argv:
    _write()

"""One name per meaning, one home per setting (issue 46): every command's flags against the registry of meanings.

Each flag is a `setting` field of the command's config dataclass (worldpilot/settings.py), the one place its default,
help and type are written: the parser's default must be that field's, and a function of the command's module that
takes the same setting as a parameter must not default to another value. A flag name that several commands take is in
`MEANINGS` (worldpilot/settings.py) with its one meaning, and has the same destination, type, choices and default in
every one of them, unless MEANINGS names the commands where those are each command's own and says why. A name that
meant two things was renamed; its old spelling answers, for one release, with an error that names the new one. The
WAM reference is recorded as `wam`; records written as `wam_dir` before still name their WAM.
"""

import ast
import dataclasses
import importlib
import inspect
from collections import defaultdict
from pathlib import Path

import pytest

from worldpilot.cli import COMMANDS, build_parser, main
from worldpilot.settings import ANY, MEANINGS, Renamed

# (command, old spelling, new spelling, a value to give it) of every renamed flag
RENAMED = [("precompute", "--steps", "--wam-steps", "5"), ("demo", "--preset", "--recipe", "smoke"),
           ("demo", "--encoder", "--encoder-source", "train"), ("demo", "--wam", "--wam-source", "train"),
           ("grounding-set", "--grid", "--label-grid", "8"), ("wam-control", "--kind", "--control", "null"),
           ("wam-control", "--wam", "--from-wam", "W"), ("plan", "--backbone", "--vlm", "qwen3-vl-4b")]


def _command(name: str):
    parser = build_parser(name)
    return next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[name]


def _flags(name: str) -> list:
    """The command's flags (not --help, not a renamed flag's old spelling)."""
    return [a for a in _command(name)._actions if a.option_strings and a.dest != "help" and not isinstance(a, Renamed)]


def _type(a) -> str | None:
    """The parsed type's name; a str and a Path read the same text (which one the code holds is its own choice)."""
    t = a.type
    return None if t in (None, str, Path) else getattr(t, "__name__", repr(t))


def _signature(a) -> tuple:
    return (a.dest, type(a).__name__, _type(a), a.nargs, None if a.choices is None else frozenset(a.choices),
            repr(a.default))


@pytest.fixture(scope="module")
def every():
    """{flag: {command: its argparse action}} over every command."""
    out = defaultdict(dict)
    for name in COMMANDS:
        for a in _flags(name):
            out[a.option_strings[0]][name] = a
    return out


def test_every_command_is_built():
    """A command whose module fails to import would show as "not built yet" and take no flags at all."""
    broken = [n for n in COMMANDS if _command(n).get_default("func").__qualname__.startswith("_not_built")]
    assert broken == []


def test_every_flag_has_one_home_and_its_default():
    """Each flag is declared by a `setting` field, and argparse's default is the field's (a repeatable flag's is
    None, read back as the field's empty tuple; a required one has none)."""
    homeless, moved = [], []
    for name in COMMANDS:
        for a in _flags(name):
            f = getattr(a, "setting", None)
            if not isinstance(f, dataclasses.Field):
                homeless.append((name, a.option_strings[0]))
                continue
            md = f.metadata
            expected = None if md.get("repeat") or md.get("required") else f.default
            if a.default != expected:
                moved.append((name, a.option_strings[0], a.default, f"{a.owner} = {f.default!r}"))
    assert homeless == [], "flags not declared by a setting field (worldpilot/settings.py)"
    assert moved == [], "flags whose parsed default is not their field's"


def test_a_function_of_a_command_takes_its_flags_defaults():
    """A function in a command's module whose parameter is named as one of the command's settings defaults to that
    setting's default (or to none): the same knob must not start from two values, one on the command line and one
    from Python."""
    second = []
    for name, (module, _) in COMMANDS.items():
        fields = {a.dest: a.setting for a in _flags(name) if hasattr(a, "setting")}
        mod = importlib.import_module(module)
        for fn in [v for v in vars(mod).values() if inspect.isfunction(v) and v.__module__ == mod.__name__]:
            for p in inspect.signature(fn).parameters.values():
                f = fields.get(p.name)
                if f is None or p.default is inspect.Parameter.empty or f.metadata.get("required"):
                    continue
                same = p.default == f.default or (isinstance(f.default, tuple) and tuple(p.default or ()) == f.default)
                if not same:
                    second.append((name, f"{fn.__name__}({p.name}={p.default!r})", f"{name} "
                                   f"--{p.name.replace('_', '-')} {f.default!r}"))
    assert second == []


def _literal_defaults(tree: ast.Module):
    """(qualified name, parameter, default) of every literal default of a public function or class's __init__."""
    for node in tree.body:
        if not isinstance(node, (ast.FunctionDef, ast.ClassDef)) or node.name.startswith("_"):
            continue
        fns = [(node.name, node)] if isinstance(node, ast.FunctionDef) else [
            (f"{node.name}.__init__", n) for n in node.body if isinstance(n, ast.FunctionDef) and n.name == "__init__"]
        for qual, fn in fns:
            a = fn.args
            pos = a.posonlyargs + a.args
            pairs = [*zip(pos[len(pos) - len(a.defaults):], a.defaults), *zip(a.kwonlyargs, a.kw_defaults)]
            for arg, d in pairs:
                if isinstance(d, ast.Constant) and d.value is not None:
                    yield qual, arg.arg, d.value


def test_a_library_default_is_read_from_its_setting():
    """Where a command's module offers the same setting to Python (a public function's or class's parameter named as
    the flag's field), its default is the field's read back (`_D.port`, `_D = ServeRun()`), never a second literal."""
    written_twice = []
    for name, (module, _) in COMMANDS.items():
        dests = {a.dest for a in _flags(name) if hasattr(a, "setting")}
        tree = ast.parse(inspect.getsource(importlib.import_module(module)))
        written_twice += [(name, f"{qual}({arg}={value!r})") for qual, arg, value in _literal_defaults(tree)
                          if arg in dests]
    assert written_twice == []


def test_a_shared_flag_name_has_one_meaning(every):
    shared = {flag: by for flag, by in every.items() if len(by) > 1}
    assert sorted(set(shared) - set(MEANINGS)) == [], "flags several commands take, without a meaning in MEANINGS"
    assert sorted(set(MEANINGS) - set(shared)) == [], "MEANINGS entries for flags no two commands share"
    differ = {}
    for flag, by in shared.items():
        meaning = MEANINGS[flag]
        assert bool(meaning.differs) == bool(meaning.why), f"{flag}: MEANINGS' differs and why come together"
        if len({_signature(a) for a in by.values()}) > 1:
            outside = [] if meaning.differs == ANY else sorted(set(by) - set(meaning.differs))
            if outside:
                differ[flag] = {c: _signature(a) for c, a in by.items()}
    assert differ == {}, ("a flag whose dest, type, choices or default differ between commands MEANINGS does not "
                          "list as its own (`differs`): one name, two meanings or two defaults")


def test_a_per_command_flag_keeps_its_type_and_destination(every):
    """Where the defaults are each command's own, the flag still stores the same kind of value under one name
    (the study parses its --seeds itself, MEANINGS says why)."""
    split = {flag: {(a.dest, type(a).__name__, a.nargs) for a in by.values()} for flag, by in every.items()
             if len(by) > 1}
    assert {f: s for f, s in split.items() if len(s) > 1} == {}


@pytest.mark.parametrize("command,old,new,value", RENAMED)
def test_an_old_spelling_names_the_new_one(command, old, new, value, capsys):
    assert any(new in a.option_strings for a in _flags(command))
    assert not any(old in a.option_strings for a in _flags(command))
    with pytest.raises(SystemExit) as e:
        main([command, old, value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"{old} was renamed {new}" in err and command in err
    assert old not in _command(command).format_help().replace(new, "")  # hidden from the help


def test_a_record_written_before_the_rename_still_names_its_wam(tmp_path):
    """The WAM reference is recorded as `wam` (a checkpoint's extra, a prior cache's manifest); records written as
    `wam_dir` still name their WAM, and an old cache resumes under the new header."""
    import json

    from helpers import write_full_run

    from worldpilot.runtime.policy import Policy
    from worldpilot.wam.cache import CacheWriter
    from worldpilot.wam.common import recorded_wam

    assert recorded_wam({"wam": "ws://h:1"}) == "ws://h:1" and recorded_wam({"wam_dir": "/w"}) == "/w"
    assert recorded_wam({}) is None
    root = write_full_run(tmp_path)
    config = root / "run" / "checkpoint" / "config.json"  # rewritten as a run from before the rename has it
    meta = json.loads(config.read_text())
    meta["extra"]["wam_dir"] = meta["extra"].pop("wam")
    config.write_text(json.dumps(meta))
    assert Policy.from_checkpoint(root / "run").wam is not None
    header = {"source": "tiny-wam", "num_frames": 4,
              "shard_size": 2, "fields": {}, "wam": str(root / "wam")}
    new = CacheWriter(tmp_path / "p", header).header  # the manifest a cache is first written with
    old = {k: v for k, v in new.items() if k != "wam"} | {"wam_dir": "/elsewhere"}
    (tmp_path / "p" / "manifest.json").write_text(json.dumps({**old, "complete": False, "shards": []}))
    CacheWriter(tmp_path / "p", header)  # resumes: the WAM's key is informational, old or new


@pytest.mark.parametrize("command", ["train", "eval", "precompute", "serve", "serve-wam"])
def test_the_wam_reference_is_one_typed_value(command, capsys):
    """--wam is the same typed value in every command: a directory or a ws://, wss:// or cosmos-bridge:// address;
    another scheme stops the command naming the flag and what it expected."""
    from worldpilot.wam.common import wam_ref

    assert [a.type for a in _flags(command) if "--wam" in a.option_strings] == [wam_ref]
    for ok in ("runs/wam", "/abs/wam", "ws://h:8100", "wss://h:8100", "cosmos-bridge://h:8002?stats=/s.json"):
        assert wam_ref(ok) == ok
    with pytest.raises(SystemExit):
        main([command, "--wam", "http://h:1"])
    err = capsys.readouterr().err
    assert "argument --wam: expected a WAM directory, ws://HOST:PORT" in err and "'http://h:1'" in err

"""worldpilot/settings.py: a dataclass's `setting` fields as flags (`add_fields`) and back (`from_args`)."""

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from worldpilot.settings import add_fields, from_args, setting


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x)


@dataclass(frozen=True)
class Inner:
    limit: int | None = setting(None, "at most n", kind=int)
    names: tuple[str, ...] = setting(("a",), "comma-separated", kind=lambda t: tuple(t.split(",")))


@dataclass(frozen=True)
class Job:
    src: Path = setting(None, "the input", kind=Path, positional=True, metavar="SRC")
    out: Path = setting(None, "the output", kind=Path, required=True)
    seeds: tuple[int, ...] = setting((0,), "comma-separated seeds", kind=_ints)
    torch_threads: int = setting(1, "threads", flag="--threads")
    quiet: bool = setting(False, "no output")
    merge: tuple[Path, ...] | None = setting(None, "directories to join", kind=Path, nargs="+", metavar="DIR")
    extra: tuple[str, ...] = setting((), "repeatable", repeat=True)
    inner: Inner = field(default_factory=Inner)
    note: str = "not a flag"  # a plain field stays off the line


NESTED = {"inner": (Inner, "the inner heading")}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_fields(p, Job, NESTED)
    return p


def test_flags_and_back():
    p = _parser()
    job = from_args(p.parse_args(["in", "--out", "o"]), Job, NESTED)
    assert job == Job(src=Path("in"), out=Path("o"))  # the defaults; a positional's and a required flag's kind
    assert isinstance(job.src, Path) and isinstance(job.out, Path)
    job = from_args(p.parse_args(["in", "--out", "o", "--seeds", "1,2", "--threads", "3", "--quiet", "--merge", "a",
                                  "b", "--extra", "x", "--extra", "y", "--limit", "4", "--names", "p,q"]), Job, NESTED)
    assert job == Job(src=Path("in"), out=Path("o"), seeds=(1, 2), torch_threads=3, quiet=True,
                      merge=(Path("a"), Path("b")), extra=("x", "y"), inner=Inner(limit=4, names=("p", "q")))
    assert "--note" not in p.format_help()


def test_what_argparse_is_told():
    p = _parser()
    by_dest = {a.dest: a for a in p._actions}
    assert by_dest["src"].option_strings == [] and by_dest["src"].metavar == "SRC"  # positional
    assert by_dest["torch_threads"].option_strings == ["--threads"]
    assert by_dest["merge"].nargs == "+" and by_dest["merge"].default is None
    assert by_dest["out"].required and by_dest["out"].type is Path
    inner = next(g for g in p._action_groups if g.title == "the inner heading")
    assert [a.dest for a in inner._group_actions] == ["limit", "names"]
    with pytest.raises(SystemExit):
        p.parse_args(["--out", "o"])  # the positional is required


def test_a_dataclass_passes_through():
    job = Job(src=Path("x"), out=Path("y"))
    assert from_args(job, Job, NESTED) is job  # a command's `run` takes its settings from Python too

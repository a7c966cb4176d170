"""Settings written once: a dataclass field that is also its command-line flag.

A field made with `setting(default, help, ...)` carries its flag (`--<name with dashes>` unless `flag=`), its type
(`kind=` or the default's; a bool is a switch), choices, metavar, and whether it repeats or is required.
`add_fields(parser, cls, nested)` adds every such field of `cls` as a flag (the fields of a nested dataclass too, in an
argument group when one is named), and `from_args(args, cls, nested)` builds `cls` back from the parsed flags, so a
command's settings are its config dataclass and nothing else (`train`: train/run_config.py; `train-wam`:
train/wam_command.py; `pretrain-encoder`: train/pretrain_encoder.py; `precompute`: wam/precompute.py; the prior-plan
flags of `eval` and `serve`: runtime/prior_plan.py).

A small generator of our own rather than tyro or draccus: either would be a new dependency and spells nested
flags its own way (`--model.lead-weight`), where every flag name the demo, the study and users type stays as it was.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import field


def setting(default, help: str = "", *, flag: str | None = None, choices=None, metavar: str | None = None,
            kind=None, repeat: bool = False, required: bool = False, dest_off: bool = False):
    """A dataclass field that is also a command-line flag: `--<name with dashes>` unless `flag`; its type from
    `kind` or the default's (a bool is a switch: `dest_off` makes the flag switch a True default off);
    `repeat`: the flag may be given several times (a tuple)."""
    return field(default=default, metadata={"help": help, "flag": flag, "choices": choices, "metavar": metavar,
                                            "kind": kind, "repeat": repeat, "required": required,
                                            "dest_off": dest_off})


def _add(p, f: dataclasses.Field) -> None:
    md = f.metadata
    flag = md.get("flag") or f"--{f.name.replace('_', '-')}"
    kw = {"dest": f.name, "help": md.get("help") or None}
    if md.get("required"):
        kw["required"] = True
    elif isinstance(f.default, bool):
        kw.update(action="store_false" if md.get("dest_off") else "store_true")
    elif md.get("repeat"):
        kw.update(action="append", default=None)
    else:
        kw.update(default=f.default, type=md.get("kind") or type(f.default))
    if md.get("choices"):
        kw["choices"] = list(md["choices"])
    if md.get("metavar"):
        kw["metavar"] = md["metavar"]
    p.add_argument(flag, **kw)


def add_fields(p: argparse.ArgumentParser, cls, nested: dict | None = None) -> None:
    """Every field of dataclass `cls` as a flag, in field order; `nested` maps a field holding a dataclass to that
    class, or to (class, group title) for its flags to be listed under a heading of their own."""
    nested = nested or {}
    for f in dataclasses.fields(cls):
        if f.name in nested:
            sub, title = _nested(nested[f.name])
            group = p.add_argument_group(title) if title else p
            for g in _flags(sub):
                _add(group, g)
        elif _is_flag(f):
            _add(p, f)


def _nested(entry) -> tuple:
    """A `nested` entry, a class or (class, group title), as (class, title or None)."""
    return entry if isinstance(entry, tuple) else (entry, None)


def _is_flag(f: dataclasses.Field) -> bool:
    """A field made by `setting` (a plain field, e.g. one another flag of the command sets, stays off the line)."""
    return "help" in f.metadata


def _flags(cls) -> list:
    return [f for f in dataclasses.fields(cls) if _is_flag(f)]


def from_args(args: argparse.Namespace, cls, nested: dict | None = None):
    """The parsed command line (`add_fields(parser, cls, nested)`) as a `cls`."""
    nested = nested or {}
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name in nested:
            sub, _ = _nested(nested[f.name])
            kw[f.name] = sub(**{g.name: _value(args, g) for g in _flags(sub)})
        elif _is_flag(f):
            kw[f.name] = _value(args, f)
    return cls(**kw)


def _value(args, f: dataclasses.Field):
    v = getattr(args, f.name)
    return tuple(v or ()) if f.metadata.get("repeat") else v

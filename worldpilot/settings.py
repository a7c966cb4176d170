"""Settings written once: a dataclass field that is also its command-line flag.

A field made with `setting(default, help, ...)` carries its flag (`--<name with dashes>` unless `flag=`), its type
(`kind=` or the default's; a bool is a switch), choices, metavar, and whether it repeats, takes several values
(`nargs=`), is required, or is a positional argument (`positional=True`).
`add_fields(parser, cls, nested)` adds every such field of `cls` as a flag (the fields of a nested dataclass too, in an
argument group when one is named), and `from_args(args, cls, nested)` builds `cls` back from the parsed flags, so a
command's settings are its config dataclass and nothing else. Every command's are (docs/design.md §5 lists them):
`train` (train/run_config.py), `train-wam` (train/wam_command.py), `pretrain-encoder` (train/pretrain_encoder.py),
`precompute` (wam/precompute.py), `eval` (eval/suite.py), `compare` (eval/compare.py), `serve` (serve/server.py),
`serve-wam` (serve/wam_server.py), `collect` (sim/collect.py), `grounding-set` (sim/grounding.py), `wam-control`
(wam/controls.py), `import-priors` (wam/external.py), `demo` (experiments/demo.py) and `study`
(experiments/study.py); the prior-plan flags of `eval` and `serve` (runtime/prior_plan.py) and the LIBERO-Plus
selection of `eval` and `collect` (sim/libero/plus.py) are dataclasses those commands nest.

A small generator of our own rather than tyro or draccus: either would be a new dependency and spells nested
flags its own way (`--model.lead-weight`), where every flag name the demo, the study and users type stays as it was.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import field


def setting(default, help: str = "", *, flag: str | None = None, choices=None, metavar: str | None = None,
            kind=None, repeat: bool = False, required: bool = False, dest_off: bool = False,
            nargs: str | int | None = None, positional: bool = False):
    """A dataclass field that is also a command-line flag: `--<name with dashes>` unless `flag`; its type from
    `kind` (any callable from the flag's text to the value, e.g. `Path` or a list parser) or the default's (a bool
    is a switch: `dest_off` makes the flag switch a True default off); `repeat`: the flag may be given several
    times (a tuple); `nargs` (argparse's: "+", "*", N): the flag takes several values (a tuple); `positional`: an
    argument named by its place on the line (metavar: its name in the help), not a flag."""
    return field(default=default, metadata={"help": help, "flag": flag, "choices": choices, "metavar": metavar,
                                            "kind": kind, "repeat": repeat, "required": required,
                                            "dest_off": dest_off, "nargs": nargs, "positional": positional})


def _add(p, f: dataclasses.Field) -> None:
    md = f.metadata
    kind = md.get("kind") or (None if f.default is None else type(f.default))
    kw = {"help": md.get("help") or None}
    if md.get("positional"):  # its name is its dest; argparse takes no dest, default or required for one
        kw["type"] = kind
    elif md.get("required"):
        kw.update(required=True, type=kind)
    elif isinstance(f.default, bool):
        kw.update(action="store_false" if md.get("dest_off") else "store_true")
    elif md.get("repeat"):
        kw.update(action="append", default=None)
    else:
        kw.update(default=f.default, type=kind)
    if md.get("nargs") is not None:
        kw["nargs"] = md["nargs"]
    if md.get("choices"):
        kw["choices"] = list(md["choices"])
    if md.get("metavar"):
        kw["metavar"] = md["metavar"]
    if md.get("positional"):
        p.add_argument(f.name, **kw)
    else:
        p.add_argument(md.get("flag") or f"--{f.name.replace('_', '-')}", dest=f.name, **kw)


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
    """The parsed command line (`add_fields(parser, cls, nested)`) as a `cls`; a `cls` already (a command run from
    Python) as it is."""
    if isinstance(args, cls):
        return args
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
    if f.metadata.get("repeat"):
        return tuple(v or ())
    return tuple(v) if f.metadata.get("nargs") is not None and v is not None else v

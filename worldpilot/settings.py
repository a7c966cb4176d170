"""Settings written once: a dataclass field that is also its command-line flag.

A field made with `setting(default, help, ...)` carries its flag (`--<name with dashes>` unless `flag=`), its type
(`kind=` or the default's; a bool is a switch), choices, metavar, and whether it repeats, takes several values
(`nargs=`), is required, or is a positional argument (`positional=True`).
`add_fields(parser, cls, nested)` adds every such field of `cls` as a flag (the fields of a nested dataclass too, in an
argument group when one is named), and `from_args(args, cls, nested)` builds `cls` back from the parsed flags, so a
command's settings are its config dataclass and nothing else; `to_argv(obj)` writes a settings object back as the
command line its parser reads as `obj` (`build(cls, **fields)` makes one from field names), so that a command run
by another (the demo's, the study's) is a settings object too, never a string of flags. Every command's are (docs/design.md §5 lists them):
`train` (train/run_config.py), `train-wam` (train/wam_command.py), `pretrain-encoder` (train/pretrain_encoder.py),
`precompute` (wam/precompute.py), `eval` (eval/suite.py), `compare` (eval/compare.py), `serve` (serve/server.py),
`serve-wam` (serve/wam_server.py), `collect` (sim/collect.py), `grounding-set` (sim/grounding.py), `wam-control`
(wam/controls.py), `import-priors` (wam/external.py), `demo` (experiments/demo.py) and `study`
(experiments/study.py); the prior-plan flags of `eval` and `serve` (runtime/prior_plan.py) and the LIBERO-Plus
selection of `eval` and `collect` (sim/libero/plus.py) are dataclasses those commands nest.

One name per meaning: `MEANINGS` holds what each flag name several commands take means, and where its default is
each command's own (tests/test_flag_meanings.py walks every parser against it); a flag renamed because its name
meant two things keeps its old spelling for one release (`setting(..., was="--old")`), answering with an error that
names the new one.

A small generator of our own rather than tyro or draccus: either would be a new dependency and spells nested
flags its own way (`--model.lead-weight`), where every flag name the demo, the study and users type stays as it was.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field


def setting(default, help: str = "", *, flag: str | None = None, choices=None, metavar: str | None = None,
            kind=None, repeat: bool = False, required: bool = False, dest_off: bool = False,
            nargs: str | int | None = None, positional: bool = False, was: str | None = None):
    """A dataclass field that is also a command-line flag: `--<name with dashes>` unless `flag`; its type from
    `kind` (any callable from the flag's text to the value, e.g. `Path` or a list parser) or the default's (a bool
    is a switch: `dest_off` makes the flag switch a True default off); `repeat`: the flag may be given several
    times (a tuple); `nargs` (argparse's: "+", "*", N): the flag takes several values (a tuple); `positional`: an
    argument named by its place on the line (metavar: its name in the help), not a flag; `was`: the flag's former
    spelling in this command, which for one release answers with an error naming the new one."""
    return field(default=default, metadata={"help": help, "flag": flag, "choices": choices, "metavar": metavar,
                                            "kind": kind, "repeat": repeat, "required": required,
                                            "dest_off": dest_off, "nargs": nargs, "positional": positional,
                                            "was": was})


class Renamed(argparse.Action):
    """A flag's former spelling (`setting(..., was=...)`): hidden from the help, it stops the command with an error
    that names the new spelling (kept for one release, so that a script written for the old one says what to change)."""

    def __init__(self, option_strings, dest, new: str, **kw):
        super().__init__(option_strings, dest=argparse.SUPPRESS, nargs="?", default=argparse.SUPPRESS,
                         help=argparse.SUPPRESS)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string} was renamed {self.new} in `{parser.prog}` (the old spelling will be dropped "
                     f"in the next release)")


def flag_of(f: dataclasses.Field) -> str:
    """The flag a `setting` field is spelled as on the command line."""
    return f.metadata.get("flag") or f"--{f.name.replace('_', '-')}"


def _add(p, f: dataclasses.Field, owner: str = "") -> None:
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
        action = p.add_argument(f.name, **kw)
    else:
        action = p.add_argument(flag_of(f), dest=f.name, **kw)
    action.owner, action.setting = owner, f  # the dataclass field declaring it (tests/test_flag_meanings.py reads it)
    if md.get("was"):
        p.add_argument(md["was"], action=Renamed, new=flag_of(f))


def add_fields(p: argparse.ArgumentParser, cls, nested: dict | None = None) -> None:
    """Every field of dataclass `cls` as a flag, in field order; `nested` maps a field holding a dataclass to that
    class, or to (class, group title) for its flags to be listed under a heading of their own."""
    nested = nested or {}
    p.settings_class, p.settings_nested = cls, nested  # the command's settings (`command_settings`)
    for f in dataclasses.fields(cls):
        if f.name in nested:
            sub, title = _nested(nested[f.name])
            group = p.add_argument_group(title) if title else p
            for g in _flags(sub):
                _add(group, g, f"{sub.__qualname__}.{g.name}")
        elif _is_flag(f):
            _add(p, f, f"{cls.__qualname__}.{f.name}")


def command_settings(module: str):
    """The settings dataclass of the command whose module is `module` (worldpilot.cli.COMMANDS): the class its
    `add_arguments` gives `add_fields`. The module is imported by name, as the command line imports it, so that the
    demo and the study build the settings of `train`'s commands without importing train/ (docs/design.md §7)."""
    import importlib

    p = argparse.ArgumentParser()
    importlib.import_module(module).add_arguments(p)
    return p.settings_class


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


def build(cls, **values):
    """A `cls` from field names and values, a nested dataclass's fields named as their own (TrainRun's
    `lead_weight=8` sets `model.lead_weight`, as `--lead-weight 8` does), the others at their defaults: a command's
    settings written the way its command line names them. A name that is no flag of `cls` is an error."""
    left = dict(values)
    kw = {}
    for f in dataclasses.fields(cls):
        if _is_flag(f):
            if f.name in left:
                kw[f.name] = left.pop(f.name)
        elif isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory):
            sub = f.default_factory
            mine = {g.name: left.pop(g.name) for g in _flags(sub) if g.name in left}
            if mine:
                kw[f.name] = build(sub, **mine)
    if left:
        raise TypeError(f"{cls.__qualname__}: no setting named {sorted(left)}")
    return cls(**kw)


def to_argv(obj, *, first=(), defaults: bool = False) -> list[str]:
    """The command line that `obj`'s command parses back to `obj` (`add_fields(parser, type(obj), nested)`, then
    `from_args`): its positional arguments, then every flag field, a nested dataclass's at its place, whose value is
    not its default (with `defaults`: every one). `first`: fields by name (a nested dataclass's too) written ahead
    of the others, in this order, and written even at their default: a caller keeps the order its recorded command
    lines had (the study's cells resume only under the same commands).

    Each value is written as its flag reads it: a switch as the flag alone where it differs from the parser's
    default (never otherwise: argparse has no spelling for it), a repeated flag once per value, `nargs` values one
    word each, a tuple joined by "," (or "/", whichever the field's `kind` reads back as the same tuple), anything
    else by str(). None is "not given": never written. A former spelling (`was=`) never is either. A value the
    parser cannot read back (a plain field off its default, a tuple no separator rebuilds) raises ValueError."""
    leaves = _leaves(obj)
    unknown = [n for n in first if n not in leaves]
    if unknown:
        raise ValueError(f"{type(obj).__qualname__}: no setting named {unknown}")
    positional, flags = [], []
    for name in [*first, *(n for n in leaves if n not in first)]:
        f, v = leaves[name]
        if f.metadata.get("positional"):
            continue
        if name in first or defaults or f.metadata.get("required") or not _same(v, f.default):
            flags += _words(f, v)
    for f, v in leaves.values():  # in field order, ahead of the flags
        if f.metadata.get("positional") and v is not None:
            positional += _words(f, v)
    return positional + flags


def _leaves(obj, into: dict | None = None) -> dict:
    """Field name -> (field, value) of every flag field of `obj` and of the dataclasses it nests, in parser order."""
    into = {} if into is None else into
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if _is_flag(f):
            if f.name in into:
                raise ValueError(f"{type(obj).__qualname__}: two settings named {f.name!r}")
            into[f.name] = (f, v)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            _leaves(v, into)
        elif f.default is not dataclasses.MISSING and not _same(v, f.default):
            raise ValueError(f"{type(obj).__qualname__}.{f.name} = {v!r} is no flag: the command line cannot say it")
    return into


def _same(v, default) -> bool:
    return v == default or (isinstance(v, (tuple, list)) and isinstance(default, (tuple, list))
                            and tuple(v) == tuple(default))


def _words(f: dataclasses.Field, v) -> list[str]:
    """A field's value as the words of its command line (none for None, for an empty repeat, for a switch left
    where the parser leaves it)."""
    md = f.metadata
    if v is None:
        return []
    if md.get("positional"):
        return [_text(f, x) for x in v] if md.get("nargs") is not None else [_text(f, v)]
    flag = flag_of(f)
    if isinstance(f.default, bool) and not md.get("required"):
        on = not v if md.get("dest_off") else bool(v)  # whether the flag is given
        if on:
            return [flag]
        if v != f.default:
            raise ValueError(f"{flag}: {v!r} has no spelling (the flag switches {f.default!r} to {not f.default!r})")
        return []
    if md.get("repeat"):
        return [w for x in v for w in (flag, _text(f, x))]
    if md.get("nargs") is not None:
        if not v and md["nargs"] == "+":
            raise ValueError(f"{flag}: takes one value or more, found none")
        return [flag, *(_text(f, x) for x in v)]
    return [flag, _text(f, v)]


def _text(f: dataclasses.Field, v) -> str:
    """One value as the flag's text: str(), a tuple joined by the separator its `kind` reads back."""
    if not isinstance(v, (tuple, list)):
        return str(v)
    kind = f.metadata.get("kind") or (None if f.default is None else type(f.default))
    if kind in (None, str):  # a comma-separated list the command splits itself (eval's --tasks)
        return ",".join(str(x) for x in v)
    for sep in (",", "/"):
        text = sep.join(str(x) for x in v)
        try:
            if kind is not None and tuple(kind(text)) == tuple(v):
                return text
        except (ValueError, TypeError, argparse.ArgumentTypeError):
            pass
    raise ValueError(f"{flag_of(f)}: no text that {getattr(kind, '__name__', kind)} reads back as {v!r}")


@dataclass(frozen=True)
class Meaning:
    """What a flag name means in every command that has it (MEANINGS). `differs`: the commands where its default,
    choices or parsed type are each command's own (ANY: in every command that takes it), with `why`; a flag without
    it has one default and one type wherever it appears, and a command outside `differs` taking the flag is a new
    meaning to look at."""

    text: str
    differs: tuple[str, ...] = ()
    why: str = ""


_TRAINERS = ("train", "train-wam", "pretrain-encoder")
ANY = ("*",)  # Meaning.differs: whichever command takes the flag

# Every flag name that more than one command takes, and its one meaning (tests/test_flag_meanings.py checks the
# parsers against it). A name that meant two things was renamed (`setting(..., was=...)` keeps the old spelling
# answering with the new one for a release): precompute --steps is --wam-steps (the WAM's denoising steps, not
# training steps), demo --preset --recipe (its size, not a policy preset), demo --encoder and --wam --encoder-source
# and --wam-source (where they come from, not a directory), grounding-set --grid --label-grid (label cells, not a
# study grid), wam-control --kind --control and --wam --from-wam, plan --backbone --vlm (a VLM name or directory,
# not train's backbone kind).
MEANINGS: dict[str, Meaning] = {
    "--batch-size": Meaning("samples per step of the model the command trains or runs", (*_TRAINERS, "precompute",
                            "plan"), "each command batches a different model (plan: per GPU of the run it sizes)"),
    "--categories": Meaning("LIBERO-Plus: which perturbation categories' released instances"),
    "--checkpoint": Meaning("the policy's RUN (or RUN/checkpoint) directory"),
    "--data": Meaning("the LeRobot dataset directory the command reads"),
    "--device": Meaning("where the model runs (cpu, cuda, ...)", ("train", "eval", "precompute", "serve", "serve-wam"),
                        "train takes the GPU by itself (auto); the commands that run a trained model stay on the CPU "
                        "unless told"),
    "--drop-prior": Meaning("priors withheld from the policy at test time (its learned null instead)"),
    "--encoder": Meaning("a pretrained encoder directory (`worldpilot pretrain-encoder`)"),
    "--episodes": Meaning("how many episodes the command runs", ("collect", "eval"),
                          "collect: in all; eval: per (axis, level)"),
    "--extra-data": Meaning("another dataset whose frames are added to --data's (repeatable)"),
    "--host": Meaning("the interface a server listens on"),
    "--image-size": Meaning("the camera images' side, pixels", ("collect", "grounding-set", "pretrain-encoder",
                            "plan"), "plan sizes a real-scale run (224 px), the others render the embedded 64 px"),
    "--json": Meaning("also write the numbers to this JSON file"),
    "--key-map": Meaning("a dataset's own column names mapped onto ours"),
    "--lead-steps": Meaning("the leading actions of a chunk --lead-weight covers"),
    "--lead-weight": Meaning("the loss weight of a chunk's leading actions", ("train", "train-wam"),
                             "train: the paper's uniform loss (1); train-wam: its action model's (8)"),
    "--libero-axes": Meaning("LIBERO: the seeded axes' mechanisms (official or worldpilot)"),
    "--libero-plus-instruction": Meaning("LIBERO-Plus: which instruction an instance is given"),
    "--libero-plus-root": Meaning("LIBERO-Plus: the released instances' directory"),
    "--limit": Meaning("LIBERO-Plus: at most n instances of each (suite, category)"),
    "--lr": Meaning("the peak learning rate", _TRAINERS, "each trains a different model (train-wam: its kind's)"),
    "--no-progress": Meaning("no progress bar"),
    "--oracle-prior": Meaning("hand the policy the expert's next actions as its trajectory prior"),
    "--out": Meaning("the command's output directory", ANY,
                     "demo and study have one under runs/, the others ask for it (every command that writes one)"),
    "--protocol": Meaning("whose conventions the command follows: worldpilot (this project's, the default) or the "
                          "authors' release's", ("eval", "serve-wam"),
                          "serve-wam: the WAM server's wire protocol (cosmos-bridge); eval: the evaluation protocol "
                          "(release: the release's LIBERO-Plus runner)"),
    "--port": Meaning("the port a server listens on", ("serve", "serve-wam"),
                      "a policy server and its WAM server run side by side on one host"),
    "--preset": Meaning("the policy's ablation preset (docs/design.md §3)", ("train", "plan"),
                        "plan sizes the authors' release (full@release) by default"),
    "--prior-every": Meaning("ask the WAM for priors every n decisions, reusing them between"),
    "--prior-feature-trigger": Meaning("with reuse: ask the WAM again when the policy's features moved this far"),
    "--prior-trigger": Meaning("with reuse: ask the WAM again when the robot state moved this far"),
    "--priors": Meaning("a prior cache directory (`worldpilot precompute`)"),
    "--randomize": Meaning("collect's visual randomization (appearance or visual)"),
    "--resume": Meaning("continue a killed or finished-early run in --out"),
    "--save-every": Meaning("steps between resumable saves", _TRAINERS, "each trains a different model"),
    "--scenes": Meaning("labelled scenes in the grounding set"),
    "--seed": Meaning("the seed of what the command draws"),
    "--seeds": Meaning("the seeds the command repeats its work at, comma-separated", ("eval", "study"),
                       "eval: its scenes' base seeds, (0,); study: its cells' policy seeds, the grid's by default "
                       "(parsed by the study, which names a bad one)"),
    "--shard-size": Meaning("frames per shard of a prior cache"),
    "--size": Meaning("the model size of what the command trains"),
    "--steps": Meaning("optimizer steps of the model the command trains", (*_TRAINERS, "plan"),
                       "each trains a different model (plan: the steps of the run it sizes)"),
    "--strategy": Meaning("how training is spread over GPUs", ("train", "plan"),
                          "plan also sizes the release's DeepSpeed ZeRO-2, which train does not run, and sizes FSDP "
                          "by default"),
    "--suite": Meaning("the benchmark", ("collect", "demo", "eval", "grounding-set", "pretrain-encoder"),
                       "libero-plus only where its released instances are read (collect, eval)"),
    "--suites": Meaning("LIBERO-Plus: which LIBERO suites' instances"),
    "--tasks": Meaning("comma-separated task names (default: all)"),
    "--threads": Meaning("torch CPU threads (0: torch's default)", ("eval", "precompute", "pretrain-encoder",
                         "serve", "serve-wam", "train", "train-wam"),
                         "eval's are per rollout worker (two by default): 1 keeps them off each other's cores"),
    "--wam": Meaning("the WAM: a WAM directory, or where a WAM is used (not served) also ws://HOST:PORT of "
                     "`worldpilot serve-wam` or a cosmos-bridge:// address"),
    "--wam-overlap": Meaning("run the WAM on a second thread beside the policy's own encoder (the same actions)"),
    "--wam-stop-step": Meaning("run only the WAM's first k denoising steps"),
    "--workers": Meaning("processes the command's work is spread over", ("collect", "eval", "grounding-set",
                         "pretrain-encoder"), "collect runs its episodes in this process unless told; the others use two"),
}

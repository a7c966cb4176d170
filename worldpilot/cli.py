"""The `worldpilot` command (docs/design.md §5).

Each subcommand lives in a module exposing `add_arguments(parser)` and `run(args) -> int`; this file
only wires them. A subcommand whose module is not built yet says so and exits non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from worldpilot.errors import UserError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("worldpilot.sim.collect", "run the scripted experts and write a LeRobot v3.0 dataset"),
    "grounding-set": ("worldpilot.sim.grounding", "render the labelled scenes an encoder is pretrained on (grounding)"),
    "pretrain-encoder": ("worldpilot.train.pretrain_encoder",
                         "pretrain the tiny backbone's image-language encoder on labelled scenes (grounding)"),
    "train-wam": ("worldpilot.train.wam_command", "train the embedded world-action model (feature-space, or VAE + latent DiT)"),
    "wam-control": ("worldpilot.wam.controls", "the steering controls: a null-information WAM, the oracle and shuffled prior caches"),
    "precompute": ("worldpilot.wam.precompute", "run the frozen WAM over a dataset into the prior cache"),
    "import-priors": ("worldpilot.wam.external", "import priors computed elsewhere into the prior cache"),
    "train": ("worldpilot.train.trainer", "train a World Pilot policy (any preset) on a dataset + prior cache"),
    "eval": ("worldpilot.eval.suite", "evaluate a checkpoint on a suite (tabletop, metaworld, libero) and its 7 perturbation axes"),
    "compare": ("worldpilot.eval.compare", "two evaluations side by side on the same scenes, with the paired difference"),
    "import-eval": ("worldpilot.eval.import_eval", "read the release's LIBERO-Plus evaluation logs into our tables (per "
                                                   "category and Total), for compare"),
    "demo": ("worldpilot.experiments.demo", "the whole chain on the embedded default: collect, WAM, priors, train, eval"),
    "study": ("worldpilot.experiments.study", "the paper's tables as a grid of (preset, seed) cells, trained and evaluated, resumable"),
    "serve": ("worldpilot.serve.server", "serve a checkpoint over websocket + msgpack (openpi-compatible)"),
    "serve-wam": ("worldpilot.serve.wam_server", "serve a WAM over websocket + msgpack: --wam ws://HOST:PORT elsewhere"),
    "plan": ("worldpilot.experiments.plan", "a real-scale run's parameters, memory per GPU and throughput needed, from "
                                            "the model built on the meta device (--dry-run)"),
}


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Each flag's default after its help, unless it is None (its help says what then) or the help names it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default is None or "default" in text.lower():
            return text
        return super()._get_help_string(action)


def _not_built(name: str, err: Exception):
    def run(args) -> int:
        print(f"worldpilot {name}: not built yet ({err.__class__.__name__}: {err})", file=sys.stderr)
        return 2

    return run


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """Only the selected command's module is imported (the others pull in torch, MuJoCo, transformers)."""
    parser = argparse.ArgumentParser(
        prog="worldpilot",
        description="World Pilot: train VLA policies steered by a frozen world-action model.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run `worldpilot <command> --help` for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"worldpilot {__import__('worldpilot').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name, (module, help_) in COMMANDS.items():
        if name != selected:
            sub.add_parser(name, help=help_)
            continue
        try:
            mod = importlib.import_module(module)
            add, run = mod.add_arguments, mod.run
        except (ImportError, AttributeError) as err:  # a module not built yet
            p = sub.add_parser(name, help=f"{help_} [not built yet]")
            p.set_defaults(func=_not_built(name, err))
            continue
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip().split("\n\n")[0],
                           formatter_class=_Help)
        add(p)
        p.set_defaults(func=run)
    return parser


# errors that describe a bad input (a flag, a dataset file, the prior cache, a checkpoint...): their message names
# the field and the fix, so the command prints it on one line instead of a stack trace (worldpilot/errors.py)
USER_ERRORS = (UserError, FileNotFoundError)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    selected = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(selected)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted; finished work is kept and a re-run resumes", file=sys.stderr)
        return 130
    except USER_ERRORS as err:
        if os.environ.get("WORLDPILOT_TRACEBACK"):
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err  # KeyError's str() adds quotes
        print(f"worldpilot {args.command}: error: {msg}\n(WORLDPILOT_TRACEBACK=1 shows where it was raised)",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

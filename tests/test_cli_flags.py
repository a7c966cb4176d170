"""The command line's flags: one name per meaning across commands, none that nothing uses, and each as recorded.

A flag counts as used when a test, the demo or the study, a benchmark, the Makefile or the docs name it: a flag
nobody names is one nobody can find, and one nobody checks. tests/cli_flags.json records every command's flags
(dest, default, choices, type, ...): a flag derived from a dataclass (worldpilot/settings.py) cannot change by
accident; after a deliberate change, `python tests/test_cli_flags.py --write` records the new ones.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

from worldpilot.cli import COMMANDS, build_parser

REPO = Path(__file__).resolve().parents[1]
RECORDED = REPO / "tests" / "cli_flags.json"
# meanings with one name: the progress bars are --no-progress, torch's CPU threads --threads, in every command
RETIRED = ("--quiet", "--torch-threads")


def _command(name: str):
    parser = build_parser(name)
    return next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[name]


def flags() -> dict[str, list[str]]:
    out = {}
    for name in COMMANDS:
        out[name] = [o for a in _command(name)._actions for o in a.option_strings if o.startswith("--") and o != "--help"]
    return out


def _plain(v):
    """A default or choices as JSON holds it (a tuple and a list alike)."""
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v if v is None or isinstance(v, (bool, int, float, str)) else f"{type(v).__name__}:{v}"


def flag_table() -> dict[str, dict[str, dict]]:
    """{command: {option strings (a positional: its name): what argparse does with it}}, for every command."""
    out = {}
    for name in COMMANDS:
        sub = _command(name)
        groups = {id(a): g.title for g in sub._action_groups for a in g._group_actions}
        out[name] = {" ".join(a.option_strings) or a.dest: {
            "dest": a.dest, "default": _plain(a.default), "choices": _plain(a.choices), "required": a.required,
            "nargs": a.nargs, "action": type(a).__name__, "metavar": a.metavar, "group": groups.get(id(a)),
            "type": None if a.type in (None, str) else getattr(a.type, "__name__", repr(a.type))}
            for a in sub._actions if a.dest != "help"}
    return out


def test_every_flag_is_as_recorded():
    recorded, now = json.loads(RECORDED.read_text()), flag_table()
    changed = {(c, f): (recorded.get(c, {}).get(f), now.get(c, {}).get(f)) for c in set(recorded) | set(now)
               for f in set(recorded.get(c, {})) | set(now.get(c, {}))
               if recorded.get(c, {}).get(f) != now.get(c, {}).get(f)}
    assert not changed, (f"flags differ from {RECORDED.name} (recorded -> now): {changed}; after a deliberate change, "
                         "`python tests/test_cli_flags.py --write`")


def test_one_name_per_meaning_and_every_flag_is_used_somewhere():
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "tests", "docs", "README.md", "Makefile",
                             "benchmarks", "worldpilot/experiments"], cwd=REPO, capture_output=True, text=True,
                            check=True).stdout.split()
    corpus = "\n".join((REPO / f).read_text() for f in listed if (REPO / f).is_file() and not f.endswith(".png")
                       and f not in ("tests/test_cli_flags.py", "tests/cli_flags.json"))
    every = flags()
    assert not [(c, f) for c, fs in every.items() for f in fs if f in RETIRED]
    unused = [(c, f) for c, fs in every.items() for f in fs if not re.search(re.escape(f) + r"(?![\w-])", corpus)]
    assert unused == []
    assert "--no-progress" in every["train"] and "--threads" in every["eval"] and "--threads" in every["serve"]


def test_the_readmes_no_progress_claim_is_true():
    """The README names the commands that take `--no-progress`: exactly those whose parser has it."""
    text = " ".join((REPO / "README.md").read_text().split())
    m = re.search(r"The commands that draw progress bars take `--no-progress`: ([a-z, -]+);", text)
    assert m, "README.md: the sentence naming the commands that take --no-progress is missing"
    claimed = {c.strip() for c in m.group(1).split(",")}
    assert claimed == {c for c, fs in flags().items() if "--no-progress" in fs}


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    RECORDED.write_text(json.dumps(flag_table(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {RECORDED}")

"""The command line's flags: one name per meaning across commands, and none that nothing uses.

A flag counts as used when a test, the demo or the study, a benchmark, the Makefile or the docs name it: a flag
nobody names is one nobody can find, and one nobody checks.
"""

import re
import subprocess
from pathlib import Path

from worldpilot.cli import COMMANDS, build_parser

REPO = Path(__file__).resolve().parents[1]
# meanings with one name: the progress bars are --no-progress, torch's CPU threads --threads, in every command
RETIRED = ("--quiet", "--torch-threads")


def flags() -> dict[str, list[str]]:
    out = {}
    for name in COMMANDS:
        parser = build_parser(name)
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices[name]
        out[name] = [o for a in sub._actions for o in a.option_strings if o.startswith("--") and o != "--help"]
    return out


def test_one_name_per_meaning_and_every_flag_is_used_somewhere():
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "tests", "docs", "README.md", "Makefile",
                             "benchmarks", "worldpilot/experiments"], cwd=REPO, capture_output=True, text=True,
                            check=True).stdout.split()
    corpus = "\n".join((REPO / f).read_text() for f in listed if (REPO / f).is_file() and not f.endswith(".png")
                       and f != "tests/test_cli_flags.py")
    every = flags()
    assert not [(c, f) for c, fs in every.items() for f in fs if f in RETIRED]
    unused = [(c, f) for c, fs in every.items() for f in fs if not re.search(re.escape(f) + r"(?![\w-])", corpus)]
    assert unused == []
    assert "--no-progress" in every["train"] and "--threads" in every["eval"] and "--threads" in every["serve"]

"""A user's mistake at the command line ends in one line that names the bad input, not in a stack trace."""

import pytest

from worldpilot.cli import main


@pytest.mark.parametrize("argv, names", [
    (["train", "--data", "{tmp}/no-dataset", "--out", "{tmp}/run", "--preset", "baseline", "--steps", "1"],
     "info.json"),
    (["serve", "--checkpoint", "{tmp}/no-checkpoint", "--port", "0"], "no-checkpoint"),
    (["eval", "--checkpoint", "{tmp}/no-checkpoint", "--out", "{tmp}/ev", "--episodes", "1"], "no-checkpoint"),
])
def test_bad_paths_print_one_error_line(tmp_path, capsys, monkeypatch, argv, names):
    monkeypatch.delenv("WORLDPILOT_TRACEBACK", raising=False)
    rc = main([a.format(tmp=tmp_path) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and f"worldpilot {argv[0]}: error:" in err and names in err, err
    assert len(err.strip().splitlines()) == 2, err  # the message, then how to get the traceback


def test_the_traceback_is_one_variable_away(tmp_path, monkeypatch):
    from worldpilot.data.reader import DatasetError

    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")
    with pytest.raises(DatasetError, match="info.json"):
        main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--preset", "baseline"])


def test_the_library_raises_user_errors_and_never_exits():
    """Every boundary's error class is a `UserError` (the CLI catches the family by type, not by name), and no
    module outside cli.py raises SystemExit: a library call that meets bad input raises, it never ends the process."""
    import ast
    from pathlib import Path

    from worldpilot.data.keymap import KeyMapError
    from worldpilot.data.normalize import NormalizationError
    from worldpilot.data.reader import DatasetError
    from worldpilot.errors import UserError
    from worldpilot.model.checkpoint import CheckpointError
    from worldpilot.runtime.policy import ObservationError
    from worldpilot.sim.collect import CollectError
    from worldpilot.sim.grounding import GroundingError
    from worldpilot.wam.cache import PriorCacheError
    from worldpilot.wam.common import WamCheckpointError

    family = (CheckpointError, DatasetError, KeyMapError, NormalizationError, ObservationError, CollectError,
              GroundingError, PriorCacheError, WamCheckpointError)
    assert all(issubclass(e, UserError) for e in family)
    assert issubclass(KeyMapError, ValueError) and issubclass(CheckpointError, RuntimeError)  # the old bases kept
    root = Path(__file__).resolve().parents[1] / "worldpilot"
    exits = [f"{p.relative_to(root)}:{n.lineno}" for p in sorted(root.rglob("*.py")) if p.name != "cli.py"
             for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.Raise) and n.exc is not None
             and "SystemExit" in ast.unparse(n.exc)]
    assert exits == []


def test_a_library_user_error_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("WORLDPILOT_TRACEBACK", raising=False)
    rc = main(["study", "--grid", "smoke", "--out", str(tmp_path / "s"), "--seeds", "one"])
    err = capsys.readouterr().err
    assert rc == 2 and "worldpilot study: error: study: --seeds expects comma-separated integers, found 'one'" in err

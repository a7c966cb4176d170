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
    from worldpilot.data.dataset import DatasetError

    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")
    with pytest.raises(DatasetError, match="info.json"):
        main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--preset", "baseline"])

"""`worldpilot demo --preset smoke`: the whole chain end to end, then a re-run that skips every stage."""

import json
import time

from worldpilot.cli import main


def test_demo_smoke_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    t0 = time.time()
    assert main(["demo", "--preset", "smoke", "--out", str(out)]) == 0
    first = time.time() - t0
    for name in ("baseline", "full"):
        res = json.loads((out / "eval" / name / "results.json").read_text())
        assert set(res["groups"]) == {"id", "camera", "robot", "language", "light", "background", "noise", "layout"}
        assert res["total"]["episodes"] == sum(g["episodes"] for k, g in res["groups"].items() if k != "id")
        assert (out / "runs" / name / "checkpoint" / "config.json").is_file()
    summary = (out / "summary.md").read_text()
    assert "| baseline |" in summary and "| full |" in summary and "encoder+wam" in summary
    assert "full − baseline" in summary and "| wam-only |" in summary  # paired difference, per-task table
    assert json.loads((out / "encoder" / "encoder.json").read_text())["metrics"]["held_out_scenes"] > 0
    assert (out / "priors").is_dir() and (out / "wam").is_dir()
    capsys.readouterr()
    t0 = time.time()
    assert main(["demo", "--preset", "smoke", "--out", str(out)]) == 0  # everything is skipped now
    # collect x2, grounding set, encoder+wam+priors, train (+ baseline's eval), wam-only, eval full and wam-only
    assert capsys.readouterr().out.count("skipped") == 8
    assert time.time() - t0 < first / 3

"""`worldpilot study --grid smoke`: shared stages, two cells trained and evaluated, the report; a re-run skips all."""

import json

from worldpilot.cli import main


def test_study_smoke_grid_end_to_end_then_resume(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["study", "--grid", "smoke", "--out", str(out)]) == 0
    data = json.loads((out / "study.json").read_text())
    assert sorted(data["cells"]) == ["baseline", "full"] and data["seeds"] == [0]
    for name, sm in data["cells"].items():
        res = json.loads((out / "cells" / f"{name}_s0" / "eval" / "results.json").read_text())
        assert sm["id"]["episodes"] == res["groups"]["id"]["episodes"] == 5
        assert sm["total"]["episodes"] == res["total"]["episodes"] == 35
        assert sm["total"]["successes"] == res["total"]["successes"]
        cfg = json.loads((out / "cells" / f"{name}_s0" / "run" / "checkpoint" / "config.json").read_text())
        assert cfg["model"]["preset"] == name and cfg["step"] == 20
    md = (out / "study.md").read_text()
    assert "## Table 2: the two pathways" in md and "| full |" in md and "84.7" in md  # the paper's number beside
    assert "Total − baseline, paired" in md
    capsys.readouterr()
    assert main(["study", "--grid", "smoke", "--out", str(out)]) == 0  # every stage and cell is skipped now
    printed = capsys.readouterr().out
    assert printed.count("skipped") == 2 and "2 of 2 cells done earlier; running 0" in printed

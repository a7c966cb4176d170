"""`worldpilot demo --suite metaworld | libero`: the other suites' chains and presets (their own file, so that the
parallel test run can put them beside the tabletop's demo)."""

import json

from worldpilot.cli import main
from worldpilot.errors import UserError


def test_demo_smoke_on_metaworld_from_its_shipped_encoder_reports_mt10(tmp_path, capsys):
    """`demo --suite metaworld --preset smoke --encoder pretrained`: every stage on Metaworld from the shipped
    Metaworld encoder (pretraining one on MT10 scenes: tests/test_metaworld_grounding.py; the demo's own pretraining
    stages: the tabletop's smoke demo)."""
    from worldpilot.sim.metaworld import MT10

    out = tmp_path / "demo-mw"
    assert main(["demo", "--suite", "metaworld", "--preset", "smoke", "--encoder", "pretrained",
                 "--out", str(out)]) == 0
    assert not (out / "encoder").exists()
    for name in ("baseline", "full"):
        res = json.loads((out / "eval" / name / "results.json").read_text())
        assert set(res["tasks"]) == set(MT10) and res["groups"]["id"]["episodes"] > 0
        cfg = json.loads((out / "runs" / name / "checkpoint" / "config.json").read_text())
        assert cfg["model"]["action_dim"] == 4 and cfg["model"]["backbone"]["freeze_encoder"]
        assert cfg["model"]["backbone"]["hand_state_dim"] == 4
    summary = (out / "summary.md").read_text()
    assert "| baseline |" in summary and "| full |" in summary and "pick-place-v3" in summary
    assert "Pretrained encoder (shipped)" in summary


def test_libero_presets_fit_its_envs_and_refuse_a_shipped_encoder(tmp_path, capsys, monkeypatch):
    """`demo --suite libero`: its own sizes (an env holds ~0.9 GB, so few in lockstep; its encoder trained in the
    demo), and `--encoder pretrained` names the missing encoder before anything runs."""
    import pytest

    from worldpilot.experiments.demo import LIBERO_EVAL_MAX_STEPS, preset_for

    for name in ("smoke", "default", "long"):
        pr = preset_for("libero", name)
        assert pr.encoder == "train" and pr.eval_envs <= 4 and pr.curve_points == 0
    assert preset_for("libero", "default").demos < preset_for("libero", "long").demos
    assert LIBERO_EVAL_MAX_STEPS <= 280  # LIBERO-Object's own limit
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="no encoder ships for suite 'libero'"):
        main(["demo", "--suite", "libero", "--preset", "smoke", "--encoder", "pretrained",
              "--out", str(tmp_path / "d")])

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
    # the learning curve: 2 snapshots per policy (steps 15, 30), each evaluated unperturbed, plotted
    curve = json.loads((out / "curve.json").read_text())
    assert sorted(curve) == ["baseline", "full"]
    for name, pts in curve.items():
        assert [p["step"] for p in pts] == [15, 30]
        assert pts[0]["train_seconds"] < pts[1]["train_seconds"] and all(p["episodes"] > 0 for p in pts)
        cfg = json.loads((out / "runs" / name / "checkpoint" / "config.json").read_text())
        assert cfg["model"]["head"]["lead_weight"] == 8.0 and cfg["model"]["head"]["lead_steps"] == 2
    assert (out / "curve.png").stat().st_size > 0 and "training min" in summary
    capsys.readouterr()
    t0 = time.time()
    assert main(["demo", "--preset", "smoke", "--out", str(out)]) == 0  # everything is skipped now
    # collect x2, grounding set, encoder+wam+priors, train (+ baseline's eval), wam-only, eval full and wam-only,
    # the learning curve
    assert capsys.readouterr().out.count("skipped") == 9
    assert time.time() - t0 < first / 3


def test_demo_smoke_on_metaworld_pretrains_a_metaworld_encoder_and_reports_mt10(tmp_path, capsys):
    """`demo --suite metaworld --preset smoke`: every stage on Metaworld, its encoder trained on MT10 scenes."""
    from worldpilot.sim.metaworld import MT10

    out = tmp_path / "demo-mw"
    assert main(["demo", "--suite", "metaworld", "--preset", "smoke", "--out", str(out)]) == 0
    enc = json.loads((out / "encoder" / "encoder.json").read_text())
    assert enc["settings"]["suite"] == "metaworld" and enc["backbone"]["hand_state_dim"] == 4
    for name in ("baseline", "full"):
        res = json.loads((out / "eval" / name / "results.json").read_text())
        assert set(res["tasks"]) == set(MT10) and res["groups"]["id"]["episodes"] > 0
        cfg = json.loads((out / "runs" / name / "checkpoint" / "config.json").read_text())
        assert cfg["model"]["action_dim"] == 4 and cfg["model"]["backbone"]["freeze_encoder"]
    summary = (out / "summary.md").read_text()
    assert "| baseline |" in summary and "| full |" in summary and "pick-place-v3" in summary
    assert "trained in this demo" in summary


def test_libero_presets_fit_its_envs_and_refuse_a_shipped_encoder(tmp_path, capsys):
    """`demo --suite libero`: its own sizes (an env holds ~0.9 GB, so few in lockstep; its encoder trained in the
    demo), and `--encoder pretrained` names the missing encoder before anything runs."""
    import pytest

    from worldpilot.demo import LIBERO_EVAL_MAX_STEPS, preset_for

    for name in ("smoke", "default", "long"):
        pr = preset_for("libero", name)
        assert pr.encoder == "train" and pr.eval_envs <= 4 and pr.curve_points == 0
    assert preset_for("libero", "default").demos < preset_for("libero", "long").demos
    assert LIBERO_EVAL_MAX_STEPS <= 280  # LIBERO-Object's own limit
    with pytest.raises(SystemExit, match="no encoder ships for suite 'libero'"):
        main(["demo", "--suite", "libero", "--preset", "smoke", "--encoder", "pretrained",
              "--out", str(tmp_path / "d")])

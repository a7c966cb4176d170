"""`worldpilot demo --suite metaworld | libero`: the other suites' chains and presets (their own file, so that the
parallel test run can put them beside the tabletop's demo)."""

import json

import pytest

from worldpilot.cli import main
from worldpilot.errors import UserError


@pytest.mark.slow
def test_demo_smoke_on_metaworld_from_its_shipped_encoder_reports_mt10(tmp_path, capsys):
    """`demo --suite metaworld --recipe smoke --encoder-source pretrained`: every stage on Metaworld from the shipped
    Metaworld encoder (pretraining one on MT10 scenes: tests/test_metaworld_grounding.py; the demo's own pretraining
    stages: the tabletop's smoke demo)."""
    from worldpilot.sim.metaworld import MT10

    out = tmp_path / "demo-mw"
    assert main(["demo", "--suite", "metaworld", "--recipe", "smoke", "--encoder-source", "pretrained",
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


def test_the_metaworld_chain_with_its_own_vae_wam_from_the_shipped_encoder(tmp_path, capsys):
    """What the Metaworld demo (`make test-slow`, above) runs, each command once at toy sizes: Metaworld
    demonstrations, the VAE WAM trained on them (no WAM ships for Metaworld), its prior cache, a `full` policy on the
    shipped Metaworld encoder, and `eval --suite metaworld` with that WAM online; the demo's Metaworld commands and
    sizes from the same builders."""
    from worldpilot.experiments.demo import _eval_cmd, preset_for
    from worldpilot.experiments.recipe import METAWORLD_EVAL_MAX_STEPS, PRETRAINED_ENCODERS

    d, wam, priors, run, ev = (tmp_path / n for n in ("demos", "wam", "priors", "run", "eval"))
    assert main(["collect", "--suite", "metaworld", "--tasks", "reach-v3,push-v3", "--episodes", "2", "--workers", "1",
                 "--out", str(d), "--no-progress"]) == 0
    assert main(["train-wam", "--kind", "vae", "--data", str(d), "--out", str(wam), "--steps", "6", "--threads", "1",
                 "--no-progress"]) == 0
    assert main(["precompute", "--wam", str(wam), "--data", str(d), "--out", str(priors), "--threads", "1",
                 "--no-progress"]) == 0
    manifest = json.loads((priors / "manifest.json").read_text())
    assert manifest["wam"] == str(wam) and manifest["complete"] and "wam_kind" not in manifest  # the VAE WAM's
    assert main(["train", "--data", str(d), "--priors", str(priors), "--wam", str(wam), "--preset", "full", "--out",
                 str(run), "--steps", "2", "--batch-size", "4", "--threads", "1", "--no-progress", "--encoder",
                 str(PRETRAINED_ENCODERS["metaworld"])]) == 0
    cfg = json.loads((run / "checkpoint" / "config.json").read_text())
    assert cfg["model"]["action_dim"] == 4 and cfg["model"]["backbone"]["freeze_encoder"]
    assert cfg["model"]["backbone"]["hand_state_dim"] == 4
    assert main(["eval", "--checkpoint", str(run), "--suite", "metaworld", "--tasks", "reach-v3", "--episodes", "1",
                 "--axes", "camera", "--levels", "1", "--max-steps", "4", "--workers", "1", "--envs-per-worker", "2",
                 "--videos", "0", "--out", str(ev), "--no-progress"]) == 0
    res = json.loads((ev / "results.json").read_text())
    assert res["suite"] == "metaworld" and {g: r["episodes"] for g, r in res["groups"].items()} == {"id": 1, "camera": 1}
    assert res["timing"]["wam_calls_per_episode"] > 0  # the VAE WAM ran online
    cmd = _eval_cmd(tmp_path, "full", preset_for("metaworld", "smoke"), wam, 2, [], "metaworld")
    assert cmd[cmd.index("--suite") + 1] == "metaworld" and cmd[cmd.index("--wam") + 1] == str(wam)
    assert cmd[cmd.index("--max-steps") + 1] == str(preset_for("metaworld", "smoke").eval_max_steps)
    assert preset_for("metaworld", "default").wam_source == "train" and METAWORLD_EVAL_MAX_STEPS == 250


def test_libero_presets_fit_its_envs_and_refuse_a_shipped_encoder(tmp_path, capsys, monkeypatch):
    """`demo --suite libero`: its own sizes (an env holds ~0.9 GB, so few in lockstep; its encoder trained in the
    demo), and `--encoder-source pretrained` names the missing encoder before anything runs."""
    from worldpilot.experiments.demo import preset_for
    from worldpilot.experiments.recipe import LIBERO_EVAL_MAX_STEPS

    for name in ("smoke", "default", "long"):
        pr = preset_for("libero", name)
        assert pr.encoder_source == "train" and pr.eval_envs <= 4 and pr.curve_points == 0
    assert preset_for("libero", "default").demos < preset_for("libero", "long").demos
    assert LIBERO_EVAL_MAX_STEPS <= 280  # LIBERO-Object's own limit
    monkeypatch.setenv("WORLDPILOT_TRACEBACK", "1")  # the library's UserError, not the CLI's exit 2
    with pytest.raises(UserError, match="no encoder ships for suite 'libero'"):
        main(["demo", "--suite", "libero", "--recipe", "smoke", "--encoder-source", "pretrained",
              "--out", str(tmp_path / "d")])

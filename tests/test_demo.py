"""`worldpilot demo --recipe smoke`: the whole chain end to end, its results pinned, then a re-run that skips every
stage."""

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from worldpilot.cli import main

PIN = Path(__file__).parent / "data" / "smoke_pin.json"


def _tree_sha256(d: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(x for x in d.rglob("*") if x.is_file()):
        h.update(str(f.relative_to(d)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _probe_actions(out: Path) -> dict:
    """Each trained policy's chunks on two fixed fresh scenes, from fixed noise (the policy's whole inference path,
    the WAM online for `full`)."""
    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.suites import get_suite

    suite = get_suite("tabletop")
    obs = [suite.make_env(task, image_size=64).reset(seed=1234 + i)[0]
           for i, task in enumerate(["pick_place", "open_drawer"])]
    res = {}
    for arm in ("baseline", "full"):
        pol = Policy.from_checkpoint(out / "runs" / arm / "checkpoint")
        cfg = pol.model.cfg
        noise = np.random.default_rng(0).standard_normal((len(obs), cfg.action_horizon, cfg.action_dim))
        res[arm] = np.asarray([r["actions"] for r in pol.infer_batch(obs, noise=noise.astype(np.float32))])
    return res


def assert_smoke_run_as_pinned(out: Path) -> None:
    """The seeded smoke run gives what tests/data/smoke_pin.json recorded at 3a0b3cd, before the refactors of issue
    46 (one rollout loop, settings that write their own argv) and issue 47's inference fast path: byte-identical
    demonstrations, every evaluation episode's scene seed, success and length, the training losses (float32
    arithmetic: to 1e-4 relative, which a machine whose kernels sum in another order stays well inside) and the
    policies' chunks on fixed scenes and noise (to 1e-4). Measured identical, bit for bit, at 80ccc4c."""
    pin = json.loads(PIN.read_text())
    assert _tree_sha256(out / "data" / "demos") == pin["demos_sha256"], "the smoke run's demonstrations changed"
    for arm, want in pin["episodes"].items():
        eps = [json.loads(ln) for ln in (out / "eval" / arm / "episodes.jsonl").read_text().splitlines() if ln]
        got = sorted([e["key"], e.get("seed"), bool(e["success"]), e.get("steps")] for e in eps)
        assert got == want, f"{arm}: the smoke evaluation's episodes changed"
    for arm, want in pin["losses"].items():
        rows = [json.loads(ln) for ln in (out / "runs" / arm / "log.jsonl").read_text().splitlines() if ln]
        np.testing.assert_allclose([r["loss"] for r in rows if "loss" in r], want, rtol=1e-4, err_msg=arm)
    for arm, chunks in _probe_actions(out).items():
        np.testing.assert_allclose(chunks, pin["probe_actions"][arm], atol=1e-4, err_msg=arm)


def test_demo_smoke_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    t0 = time.time()
    assert main(["demo", "--recipe", "smoke", "--out", str(out)]) == 0
    first = time.time() - t0
    assert_smoke_run_as_pinned(out)
    for name in ("baseline", "full"):
        res = json.loads((out / "eval" / name / "results.json").read_text())
        assert set(res["groups"]) == {"id", "camera", "robot", "language", "light", "background", "noise", "layout"}
        assert res["total"]["episodes"] == sum(g["episodes"] for k, g in res["groups"].items() if k != "id")
        assert (out / "runs" / name / "checkpoint" / "config.json").is_file()
    summary = (out / "summary.md").read_text()
    assert "| baseline |" in summary and "| full |" in summary and "encoder+wam" in summary
    assert "full − baseline" in summary and "| wam-only |" in summary  # paired difference, per-task table
    assert json.loads((out / "encoder" / "encoder.json").read_text())["metrics"]["held_out_scenes"] > 0
    # the shipped feature WAM steers (no WAM trained, no corpus collected in the demo); its priors cached here
    assert (out / "priors").is_dir() and not (out / "wam").exists() and not (out / "data" / "corpus").exists()
    manifest = json.loads((out / "priors" / "manifest.json").read_text())
    assert manifest["wam_kind"] == "feature" and manifest["wam"].endswith("pretrained/tabletop_wam_v4")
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
    assert main(["demo", "--recipe", "smoke", "--out", str(out)]) == 0  # everything is skipped now
    # collect (the demonstrations), grounding set, encoder+wam+priors, train (+ baseline's eval), wam-only, eval full
    # and wam-only, the learning curve
    assert capsys.readouterr().out.count("skipped") == 8
    assert time.time() - t0 < first / 3


def test_a_steered_evaluation_is_split_in_halves_except_on_heavy_envs(tmp_path):
    """The tabletop: the steered lane evaluates shard 0/2 of `full` once trained, and eval-full runs shard 1/2 and
    merges; LIBERO (~0.9 GB an env): the whole evaluation stays in the lane, on one worker."""
    from worldpilot.experiments import demo

    pr = demo.preset_for("tabletop", "smoke")
    train = lambda name: ["train", "--preset", name]  # noqa: E731
    steered, free = demo._lanes(tmp_path, pr, "tabletop", tmp_path / "wam", [["precompute"]], train, ["full"],
                                ["baseline"], [])
    assert steered[:2] == [["precompute"], ["train", "--preset", "full"]]
    ev = steered[2]
    assert ev[ev.index("--shard") + 1] == "0/2" and ev[ev.index("--workers") + 1] == "1"
    assert ev[ev.index("--out") + 1] == str(tmp_path / "eval" / "shards" / "full" / "0")
    assert "--shard" not in free[1] and free[1][free[1].index("--out") + 1] == str(tmp_path / "eval" / "baseline")
    merge = demo._merge_cmd(tmp_path, "full")
    assert merge[:2] == ["eval", "--merge"] and merge[-1] == str(tmp_path / "eval" / "full")
    assert merge[2:4] == [str(tmp_path / "eval" / "shards" / "full" / i) for i in ("0", "1")]
    lib = demo._lanes(tmp_path, demo.preset_for("libero", "smoke"), "libero", tmp_path / "wam", [], train, ["full"],
                      [], [])[0]
    assert "--shard" not in lib[-1] and lib[-1][lib[-1].index("--out") + 1] == str(tmp_path / "eval" / "full")

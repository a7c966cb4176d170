"""The shipped feature WAMs (v4, `worldpilot/pretrained/tabletop_wam_v4`, the one the demo steers by, `make
pretrained-wam`; and v3, `tabletop_wam`, the earlier figures'): each loads from the package
alone (its encoder from the shipped WAM encoder, hash-checked), stays small, and on fresh demonstrations (a seed
neither its post-training nor the demo uses) its trajectory and its future world tokens beat the trivial
predictions by a clear margin. A change to the tabletop that it no longer reads fails here: rebuild it."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from worldpilot.train.feature_wam import trajectory_errors
from worldpilot.wam import load_wam
from worldpilot.wam.feature_wam import FeatureWAM

PRETRAINED = Path(__file__).resolve().parents[1] / "worldpilot" / "pretrained"
SHIPPED_WAMS = [PRETRAINED / "tabletop_wam_v4", PRETRAINED / "tabletop_wam"]


@pytest.fixture(params=SHIPPED_WAMS, ids=lambda p: p.name)
def shipped(request):
    return request.param


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    from worldpilot.cli import main

    out = tmp_path_factory.mktemp("fresh") / "demos"
    assert main(["collect", "--episodes", "7", "--out", str(out), "--seed", "4242", "--kick", "0.5",
                 "--no-progress"]) == 0
    from worldpilot.data.reader import LeRobotDataset

    return LeRobotDataset(out, action_horizon=10)


def test_the_demo_steers_by_v4():
    from worldpilot.experiments.recipe import PRETRAINED_WAMS

    assert PRETRAINED_WAMS["tabletop"] == SHIPPED_WAMS[0]
    assert json.loads((SHIPPED_WAMS[0] / "wam.json").read_text())["config"]["trajectory"] == "inverse"
    assert (SHIPPED_WAMS[0] / "cross_fit.json").is_file()  # its fold WAMs, for the demo's cross-fitted priors


def test_ships_small_and_loads_from_the_package(shipped):
    meta = json.loads((shipped / "wam.json").read_text())
    assert meta["kind"] == "feature" and meta["stored_dtype"] == "float16"
    assert meta["encoder_ref"]["dir"] == "tabletop_wam_encoder"
    assert (shipped / "model.safetensors").stat().st_size <= 5 * 2**20
    wam = load_wam(shipped)
    assert isinstance(wam, FeatureWAM) and wam.hash == meta["hash"]
    held = meta["extra"]["report"]["trajectory_held_out"]  # recorded at build time, on the demo's own frames
    assert held["traj_mse"] < 0.5 * held["traj_mse_mean_chunk"]


def test_fresh_demonstrations_held_out_accuracy(fresh, shipped):
    from worldpilot.wam.feature_wam import world_tokens
    from worldpilot.wam.source import samples_to_observation

    wam = load_wam(shipped)
    err = trajectory_errors(wam, fresh, max_frames=256)
    assert err["traj_mse"] < 0.5 * err["traj_mse_mean_chunk"], err
    pos = np.arange(0, len(fresh), 3)
    fut = fresh.future_frame_index(pos, wam.cfg.future_offset)
    with torch.no_grad():
        now = samples_to_observation([fresh[int(i)] for i in pos])
        e, z_now, _ = wam.encode(now)
        pred = wam.predict_world(e, z_now, wam.normalize_state(now.state))
        e_f, z_f, _ = wam.encode(samples_to_observation([fresh[int(i)] for i in fut]))
    assert world_tokens(e, wam.cfg.pool).shape[1] == wam.cfg.num_tokens
    mse, copy = float((pred - z_f).pow(2).mean()), float((z_now - z_f).pow(2).mean())
    assert mse < 0.9 * copy, (mse, copy)

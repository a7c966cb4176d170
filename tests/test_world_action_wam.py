"""The world-action WAM (train-wam --trajectory inverse): one model whose trajectory comes from inverse dynamics on
its own predicted future, trained jointly with the world predictor on demonstrations (with actions) and an
action-free corpus. Trained tiny on real collected data; the trajectory must read the predicted future."""

import json

import numpy as np
import pytest
import torch

from worldpilot.cli import main
from worldpilot.wam import load_wam
from worldpilot.wam.feature_wam import FeatureWAM, pooled_text
from worldpilot.wam.source import samples_to_observation

ENCODER = "worldpilot/pretrained/tabletop_encoder"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("wa")
    data, free = root / "demos", root / "corpus"
    assert main(["collect", "--suite", "tabletop", "--episodes", "4", "--out", str(data), "--seed", "3",
                 "--no-progress"]) == 0
    assert main(["collect", "--suite", "tabletop", "--episodes", "2", "--out", str(free), "--seed", "4",
                 "--randomize", "visual", "--no-progress"]) == 0
    assert main(["train-wam", "--data", str(data), "--pretrain-data", str(free), "--trajectory", "inverse",
                 "--out", str(root / "wam"), "--encoder", ENCODER, "--world-steps", "40", "--world-batch", "32", "--inverse-steps", "150",
                 "--threads", "1", "--no-progress"]) == 0
    return root


def test_the_trajectory_comes_from_the_world_model(trained):
    from worldpilot.data.reader import LeRobotDataset

    wam = load_wam(trained / "wam")
    assert isinstance(wam, FeatureWAM) and wam.cfg.trajectory == "inverse"
    report = json.loads((trained / "wam" / "report.json").read_text())
    world = report["world_held_out"]
    assert world["datasets"] == 2 and world["with_actions"] == 1  # the corpus trained the world loss only
    assert world["latent_mse"] < world["latent_mse_copy_current"]  # it learned something of the future
    fit = report["trajectory_in_sample"]  # ... and of the actions (4 episodes: in sample is what it can learn)
    assert fit["traj_mse"] < 0.8 * fit["traj_mse_mean_chunk"]
    ds = LeRobotDataset(trained / "demos")
    samples = [ds[i] for i in (0, len(ds) // 2, len(ds) - 1)]
    obs = samples_to_observation(samples)
    prior = wam.predict(obs)
    assert prior.trajectory.shape == (3, 10, ds.action_dim)
    torch.testing.assert_close(prior.trajectory, wam.predict(obs).trajectory)  # deterministic
    # the chunk is a function of the predicted future: another future gives another chunk
    e, z_now, state = wam.encode(obs)
    other = wam.trajectory(obs, e, state, z_now, z_now.flip(0))
    assert (other - prior.trajectory).abs().max() > 1e-3
    same = wam.trajectory(obs, e, state, z_now, wam.predict_world(e, z_now, state))
    torch.testing.assert_close(same, prior.trajectory)
    assert pooled_text(e).shape[0] == 3


def test_an_action_free_corpus_needs_the_inverse_trajectory(tmp_path, capsys):
    assert main(["train-wam", "--data", str(tmp_path), "--pretrain-data", str(tmp_path),
                 "--out", str(tmp_path / "w")]) == 2
    assert "--pretrain-data (an action-free corpus for the world predictor) needs --trajectory inverse" in \
        capsys.readouterr().err


def test_the_corpus_actions_are_never_read(trained):
    """The action-free corpus's frames reach the world loss only: its recorded actions are not in the action
    targets (the frames with actions are --data's alone)."""
    from worldpilot.data.reader import LeRobotDataset
    from worldpilot.train.feature_wam import chunk_targets

    ds = LeRobotDataset(trained / "demos")
    chunks = chunk_targets(ds, np.arange(len(ds)), 10)
    assert chunks.shape == (len(ds), 10, ds.action_dim)
    last = ds._ep_end[0]  # past an episode's end the last action repeats
    np.testing.assert_array_equal(chunks[last, -1], np.asarray(ds._actions[last]))

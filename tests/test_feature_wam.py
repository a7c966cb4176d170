"""The feature-space WAM end to end on a real (tiny) dataset: train-wam --kind feature -> load_wam -> predict,
precompute and the online prior agree, the null-information control, the float16 export that reads its encoder
from the shipped encoder directory; and the joint condition dropout and `--drop-prior` of the policy side."""

import json

import numpy as np
import pytest
import torch

from worldpilot.cli import main
from worldpilot.train.feature_wam import export_wam
from worldpilot.wam import OnlineWam, PriorCache, load_wam
from worldpilot.wam.feature_wam import FeatureWAM
from worldpilot.wam.source import samples_to_observation

ENCODER = "worldpilot/pretrained/tabletop_encoder"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("fw")
    data = root / "demos"
    assert main(["collect", "--suite", "tabletop", "--episodes", "4", "--out", str(data), "--seed", "3",
                 "--no-progress"]) == 0
    rand = root / "demos-rand"  # the action model's extra, visually randomized demonstrations (the shipped WAM's)
    assert main(["collect", "--suite", "tabletop", "--episodes", "2", "--out", str(rand), "--seed", "4",
                 "--randomize", "visual", "--no-progress"]) == 0
    assert main(["train-wam", "--data", str(data), "--extra-data", str(rand), "--out", str(root / "wam"),
                 "--encoder", ENCODER,
                 "--action-steps", "20", "--world-steps", "40", "--batch-size", "16", "--threads", "1",
                 "--eval-data", str(data), "--no-progress"]) == 0
    return root


def test_trains_loads_and_predicts_deterministically(trained):
    from worldpilot.data.reader import LeRobotDataset

    ds = LeRobotDataset(trained / "demos")
    wam = load_wam(trained / "wam")
    assert isinstance(wam, FeatureWAM) and not any(p.requires_grad for p in wam.parameters())
    report = json.loads((trained / "wam" / "report.json").read_text())
    action_run = json.loads((trained / "wam" / "action" / "train_config.json").read_text())
    assert action_run["extra_data"] == [str(trained / "demos-rand")]  # the action model trained on both
    world = report["world_held_out"]
    assert world["train_frames"] + world["held_out_frames"] == len(ds)  # the world predictor: --data only
    assert world["held_out_frames"] > 0 and world["latent_mse"] < world["latent_mse_copy_current"]
    assert report["trajectory_held_out"]["frames"] > 0 and "traj_mse_mean_chunk" in report["trajectory_in_sample"]
    samples = [ds[i] for i in (0, len(ds) // 2, len(ds) - 1)]
    obs = samples_to_observation(samples)
    a = wam.predict(obs, noise=torch.randn(3, wam.noise_dim()))
    b = wam.predict(obs, noise=torch.randn(3, wam.noise_dim()))
    assert a.latent.shape == (3, wam.cfg.num_tokens, 64) and a.trajectory.shape == (3, 10, ds.action_dim)
    torch.testing.assert_close(a.latent, b.latent)  # deterministic: the noise is not used
    torch.testing.assert_close(a.trajectory, b.trajectory)
    # each frame's prior is its own: another batch gives the same rows
    alone = wam.predict(samples_to_observation(samples[1:2]))
    torch.testing.assert_close(alone.trajectory[0], a.trajectory[1], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="decoder"):
        wam.predict(obs, decode=True)


def test_cache_matches_online_and_train_full_reads_it(trained, tmp_path):
    from worldpilot.data.reader import LeRobotDataset

    ds = LeRobotDataset(trained / "demos")
    wam = load_wam(trained / "wam")
    priors = tmp_path / "priors"
    assert main(["precompute", "--wam", str(trained / "wam"), "--data", str(trained / "demos"), "--out", str(priors),
                 "--no-progress"]) == 0
    cache = PriorCache(priors, expect={"wam_hash": wam.hash, "dataset_fingerprint": ds.fingerprint})
    assert cache.manifest["wam_kind"] == "feature" and cache.shape("latent") == (wam.cfg.num_tokens, 64)
    idx = [1, len(ds) - 2]
    online = OnlineWam(wam, 1, 1).priors([ds[i] for i in idx])
    torch.testing.assert_close(cache.get(idx).trajectory, online.trajectory, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cache.get(idx).latent, online.latent, atol=1e-5, rtol=1e-5)
    run = tmp_path / "full"
    assert main(["train", "--data", str(trained / "demos"), "--priors", str(priors), "--preset", "full", "--out",
                 str(run), "--steps", "2", "--batch-size", "4", "--encoder", ENCODER, "--threads", "1",
                 "--dropout-mode", "joint", "--no-progress"]) == 0
    cfg = json.loads((run / "checkpoint" / "config.json").read_text())["model"]
    assert cfg["steering"]["latent_dim"] == 64 and cfg["steering"]["dropout_mode"] == "joint"


def test_null_control_carries_no_information(trained, tmp_path):
    from worldpilot.data.reader import LeRobotDataset

    ds = LeRobotDataset(trained / "demos")
    wam = load_wam(trained / "wam")
    assert main(["wam-control", "--control", "null", "--from-wam", str(trained / "wam"), "--out", str(tmp_path / "null")]) == 0
    null = load_wam(tmp_path / "null")
    assert null.hash != wam.hash and null.cfg.null_information
    obs = samples_to_observation([ds[i] for i in (0, len(ds) // 3, len(ds) - 1)])
    p = null.predict(obs)
    _, z_now, _ = wam.encode(obs)
    torch.testing.assert_close(p.latent, z_now)  # the current frame, not a prediction
    assert torch.equal(p.trajectory[0], p.trajectory[1]) and torch.equal(p.trajectory[1], p.trajectory[2])
    recorded = np.stack([ds[i]["actions"] for i in range(len(ds))]).mean(0)
    np.testing.assert_allclose(p.trajectory[0].numpy(), recorded, atol=1e-4)


def test_float16_export_reads_its_encoder_from_the_shipped_directory(trained, tmp_path):
    from worldpilot.data.reader import LeRobotDataset

    # the test WAM was trained on the shipped tabletop encoder, so that directory can stand as its encoder_ref
    export_wam(trained / "wam", tmp_path / "shipped", encoder_ref="tabletop_encoder")
    meta = json.loads((tmp_path / "shipped" / "wam.json").read_text())
    assert meta["encoder_ref"]["dir"] == "tabletop_encoder" and meta["stored_dtype"] == "float16"
    size = (tmp_path / "shipped" / "model.safetensors").stat().st_size
    assert size < (trained / "wam" / "model.safetensors").stat().st_size / 3  # no second copy of the encoder
    ds = LeRobotDataset(trained / "demos")
    obs = samples_to_observation([ds[i] for i in (0, 5)])
    full, small = load_wam(trained / "wam").predict(obs), load_wam(tmp_path / "shipped").predict(obs)
    torch.testing.assert_close(small.trajectory, full.trajectory, atol=2e-2, rtol=0)
    meta["encoder_ref"]["sha256"] = "0" * 64
    (tmp_path / "shipped" / "wam.json").write_text(json.dumps(meta))
    from worldpilot.wam import WamCheckpointError

    with pytest.raises(WamCheckpointError, match="encoder_ref"):
        load_wam(tmp_path / "shipped")


def test_joint_dropout_drops_both_priors_together():
    from worldpilot.config import make_config
    from worldpilot.model.world_pilot import WorldPilot

    torch.manual_seed(0)
    joint = WorldPilot(make_config("full", steering=dict(dropout_mode="joint"))).train()
    lat, act = joint._drop_masks(20000, "cpu")
    assert torch.equal(lat, act) and abs((~lat).float().mean().item() - 0.7) < 0.02  # both present in 70 %
    apart = WorldPilot(make_config("full")).train()
    lat, act = apart._drop_masks(20000, "cpu")
    both = (~lat & ~act).float().mean().item()
    assert abs(both - 0.49) < 0.02  # independent draws: both present in 0.7^2
    assert WorldPilot(make_config("full")).eval()._drop_masks(4, "cpu") == (None, None)  # never at test time
    with pytest.raises(ValueError, match="dropout_mode"):
        make_config("full", steering=dict(dropout_mode="sometimes"))


def test_joint_dropout_reaches_flow_init():
    """`flow-init` takes its trajectory in through the flow's start: under joint dropout a sample whose latent is
    dropped starts from the noise alone, and one whose latent is kept starts from the blend."""
    from worldpilot.config import make_config
    from worldpilot.model.world_pilot import WorldPilot
    from worldpilot.types import WamPrior

    torch.manual_seed(0)
    m = WorldPilot(make_config("flow-init", steering=dict(dropout_mode="joint"))).train()
    cfg = m.cfg
    lat, act = m._drop_masks(400, "cpu")
    assert act is lat and 0 < int(lat.sum()) < 400
    traj = torch.randn(400, cfg.action_horizon, cfg.action_dim)
    eps = torch.randn(400, cfg.action_horizon, cfg.action_dim)
    src = m.flow_source(eps, WamPrior(trajectory=traj), act)
    same = (src - eps).abs().amax(dim=(1, 2)) < 1e-7
    assert torch.equal(same, lat)
    # apart (the default), flow-init draws its own mask: it is not the latent's
    apart = WorldPilot(make_config("flow-init")).train()
    assert apart._drop_masks(400, "cpu")[1] is None


def test_drop_prior_puts_the_null_in_place(tmp_path):
    from helpers import write_full_run

    from worldpilot.runtime.policy import Policy
    from worldpilot.runtime.prior_plan import PriorPlan
    from worldpilot.types import WamPrior

    root = write_full_run(tmp_path)
    rng = np.random.default_rng(0)
    obs = {"agentview": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "state": np.zeros(8, np.float32),
           "instruction": "open the drawer"}
    noise = rng.standard_normal((10, 5)).astype(np.float32)
    keep = Policy.from_checkpoint(root / "run")
    drop = Policy.from_checkpoint(root / "run", plan=PriorPlan(drop=("trajectory",)))
    assert not np.allclose(keep.infer(obs, noise=noise)["actions"], drop.infer(obs, noise=noise)["actions"])
    # the dropped policy acts exactly as the model given the same prior with no trajectory
    p_obs, wam_obs = drop.to_observations([obs])
    seed = [__import__("zlib").crc32(noise.tobytes())]
    prior = keep.prior_for(wam_obs, seed)
    want = keep.model.sample_actions(p_obs, WamPrior(latent=prior.latent), noise=torch.from_numpy(noise)[None])
    want = keep.normalizer.unnormalize("action", want.numpy())[0]
    np.testing.assert_allclose(drop.infer(obs, noise=noise)["actions"], want, atol=1e-5)
    with pytest.raises(ValueError, match="drop_prior"):
        Policy.from_checkpoint(root / "run", plan=PriorPlan(drop=("image",)))

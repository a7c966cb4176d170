"""The online prior equals the cached one on a real rendered and stored frame.

Chain under test: `worldpilot collect` (real simulator, --storage image, the default) -> `precompute` with a tiny WAM
-> the prior cache, read through the training loader's path (CachedPriors + collate); against a policy
checkpoint written the way `worldpilot train` writes it (extra from the cache's manifest) and opened the way
evaluation opens it (Policy.from_checkpoint), whose online WAM (Policy.prior_for) runs on the frames as
stored in the dataset with precompute's per-frame noise seed, noise_seed(seed, index). (Evaluation itself
seeds the WAM from its flow noise, so its priors are draws from the same distribution, not these values.)

Tolerance: atol = rtol = 1e-5. Both sides are the same float32 CPU computation on the same pixels, state,
text and noise; the only legitimate difference is the batch (precompute's batches of 16 vs other batches
here), which may change kernel reduction order at the ULP level (measured: bit-identical here). A wrong
seed, frame, step count, latent step, unit conversion or a lossy frame moves the prior by >= 1e-2 (measured:
the adjacent frame moves Z by ~1.4, the trajectory by ~0.1); test_a_different_frame_or_seed_moves_the_prior
keeps that margin honest. Runs in ~6 s.
"""

import argparse

import numpy as np
import pytest
import torch
from fixtures.synthetic_wam import random_wam

from worldpilot.config import make_config
from worldpilot.data.normalize import ACTION_KEY, STATE_KEY, Normalizer
from worldpilot.data.reader import LeRobotDataset
from worldpilot.model.checkpoint import save_policy
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.runtime.policy import Policy
from worldpilot.sim import collect
from worldpilot.train.loader import collate
from worldpilot.train.priors import open_prior_source
from worldpilot.wam.precompute import precompute
from worldpilot.wam.tiny_wam import load_wam, noise_seed, save_wam

TASKS = "push,close_drawer"  # the two shortest tasks (~25-35 steps): 2 episodes, ~60 frames
SEED, STEPS, LATENT_STEP = 7, 5, 3  # latent_step != steps, so the checkpoint must carry both to match
TOL = {"atol": 1e-5, "rtol": 1e-5}


def _args(out) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    collect.add_arguments(p)
    # --keep-failures: episode k is exactly rollout(episode_seed(0, k, 0)), so it can be re-rendered below
    return p.parse_args(["--out", str(out), "--tasks", TASKS, "--episodes", "2", "--no-progress", "--storage", "image",
                         "--flush-every", "1", "--keep-failures"])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("parity")
    assert collect.run(_args(root / "ds")) == 0
    ds = LeRobotDataset(root / "ds")
    wam = random_wam(None, seed=1, state_dim=ds.state_dim, action_dim=ds.action_dim)
    st = ds.stats
    wam.set_stats(st[STATE_KEY]["mean"], st[STATE_KEY]["std"], st[ACTION_KEY]["mean"], st[ACTION_KEY]["std"])
    save_wam(root / "wam", wam)
    wam = load_wam(root / "wam")  # precompute needs the hash
    res = precompute(wam, ds, root / "priors", steps=STEPS, latent_step=LATENT_STEP, seed=SEED, batch_size=16,
                     shard_size=32, progress=False, wam_ref=root / "wam")
    assert res["complete"]
    # what `worldpilot train` does with a cache: open it, build the model and the checkpoint's extra from it
    source, info = open_prior_source(ds, priors=str(root / "priors"), wam=None, online=False, need_image=False)
    cfg = make_config("full", action_dim=ds.action_dim, state_dim=ds.state_dim,
                      steering=dict(latent_dim=info["latent_dim"], trajectory_rate=info["trajectory_rate"]))
    normalizer = Normalizer.from_dataset_stats(ds.stats, {ACTION_KEY: "mean_std", STATE_KEY: "mean_std"})
    save_policy(root / "run" / "checkpoint", WorldPilot(cfg), 0, normalizer,
                extra={"camera_names": ["agentview", "wrist"], "image_size": 64, "wam": info["wam"],
                       "wam_steps": info["steps"], "latent_step": info["latent_step"]})
    policy = Policy.from_checkpoint(root / "run")  # evaluation's loader: finds the WAM through the checkpoint
    return {"ds": ds, "source": source, "policy": policy, "normalizer": normalizer, "cfg": cfg}


def _obs(images, sample) -> dict:
    return {"agentview": images[0], "wrist": images[1], "state": sample["state"], "instruction": sample["instruction"]}


def cached_prior(world, idx):
    """The prior a training batch gets for these frames (normalized policy units)."""
    samples = [world["ds"][i] for i in idx]
    cfg = world["cfg"]
    return collate(samples, world["normalizer"], world["source"].priors(samples), cfg.action_dim,
                   cfg.state_dim).prior


def online_prior(world, idx, images=None, seed_idx=None):
    """The prior Policy computes at inference (normalized policy units), from the stored frames (or `images`),
    with precompute's per-frame noise seed of `seed_idx` (default: the frames' own indices)."""
    ds, policy = world["ds"], world["policy"]
    samples = [ds[i] for i in idx]
    images = [s["images"] for s in samples] if images is None else images
    _, wam_obs = policy.to_observations([_obs(im, s) for im, s in zip(images, samples)])
    seeds = [noise_seed(SEED, ds[i]["index"]) for i in (seed_idx or idx)]
    return policy.prior_for(wam_obs, seeds)


def test_checkpoint_carries_the_cache_settings(world):
    p = world["policy"]
    assert p.wam is not None and (p.wam_steps, p.latent_step) == (STEPS, LATENT_STEP)
    assert p.wam.hash == world["source"].cache.manifest["wam_hash"]


def test_online_prior_equals_cached_on_stored_frames(world):
    # frames of both episodes and both cache shards (shard_size 32), out of order, first and last included
    pick = [40, 0, 17, len(world["ds"]) - 1, 33, 5]
    cached, online = cached_prior(world, pick), online_prior(world, pick)
    assert online.latent.shape == cached.latent.shape and online.trajectory.shape == cached.trajectory.shape
    torch.testing.assert_close(online.latent, cached.latent, **TOL)
    torch.testing.assert_close(online.trajectory, cached.trajectory, **TOL)
    for j, i in enumerate(pick[:2]):  # a batch of one gives the same prior as the mixed batch
        alone = online_prior(world, [i])
        torch.testing.assert_close(alone.latent, cached.latent[j:j + 1], **TOL)
        torch.testing.assert_close(alone.trajectory, cached.trajectory[j:j + 1], **TOL)


def test_a_different_frame_or_seed_moves_the_prior(world):
    i = 17
    cached = cached_prior(world, [i])
    ok = online_prior(world, [i])
    # the adjacent frame (the most similar scene there is), keeping frame i's text and noise seed
    nxt = online_prior(world, [i], images=[world["ds"][i + 1]["images"]], seed_idx=[i])
    other_seed = online_prior(world, [i], seed_idx=[i + 1])
    torch.testing.assert_close(ok.latent, cached.latent, **TOL)
    for what, moved in (("adjacent frame", nxt), ("other seed", other_seed)):
        d_lat = (moved.latent - cached.latent).abs().max().item()
        d_traj = (moved.trajectory - cached.trajectory).abs().max().item()
        assert d_lat > 1e-2 and d_traj > 1e-2, f"{what}: max |d| latent {d_lat:.1e}, trajectory {d_traj:.1e}"


def test_rendered_frames_are_the_stored_ones(world):
    """Evaluation feeds the WAM the rendered frame, training read the stored one: lossless storage makes them
    the same pixels, so the online prior at evaluation is the cached prior (not only close to it)."""
    ds = world["ds"]
    assert ds.features["observation.images.agentview"]["dtype"] == "image"  # lossless PNG frames
    ep = ds.episodes[1]
    ref = collect.rollout(TASKS.split(",")[1], collect.episode_seed(0, 1, 0), 64, None, 0.2)
    assert ep["length"] == len(ref["action"])
    rendered = np.stack([ref["agentview"], ref["wrist"]], axis=1)  # (T, V, H, W, 3)
    stored = np.stack([ds.frame_images(i) for i in range(ep["from"], ep["to"])])
    np.testing.assert_array_equal(stored, rendered)
    idx = [ep["from"], ep["from"] + 9]
    online = online_prior(world, idx, images=[rendered[0], rendered[9]])
    cached = cached_prior(world, idx)
    torch.testing.assert_close(online.latent, cached.latent, **TOL)
    torch.testing.assert_close(online.trajectory, cached.trajectory, **TOL)


def test_the_uncertainty_gate_input_is_the_same_cached_and_online(world, tmp_path):
    """An uncertainty-gated policy reads the WAM's spread over noise draws: the cache (`precompute
    --uncertainty-draws`, read as training reads it) and the online Policy compute it identically per frame."""
    ds = world["ds"]
    wam_ref = world["source"].cache.manifest["wam"]
    res = precompute(load_wam(wam_ref), ds, tmp_path / "priors", steps=STEPS, latent_step=LATENT_STEP, seed=SEED,
                     batch_size=16, shard_size=32, progress=False, wam_ref=wam_ref, uncertainty_draws=3)
    assert res["complete"]
    source, info = open_prior_source(ds, priors=str(tmp_path / "priors"), wam=None, online=False, need_image=False,
                                     need_uncertainty=True)
    assert info["uncertainty_draws"] == 3
    cfg = make_config("full", action_dim=ds.action_dim, state_dim=ds.state_dim,
                      steering=dict(latent_dim=info["latent_dim"], trajectory_rate=info["trajectory_rate"],
                                    uncertainty_gate=True))
    save_policy(tmp_path / "run" / "checkpoint", WorldPilot(cfg), 0, world["normalizer"],
                extra={"camera_names": ["agentview", "wrist"], "image_size": 64, "wam": info["wam"],
                       "wam_steps": info["steps"], "latent_step": info["latent_step"], "uncertainty_draws": 3})
    policy = Policy.from_checkpoint(tmp_path / "run")
    pick = [40, 0, 17, len(ds) - 1]
    samples = [ds[i] for i in pick]
    cached = collate(samples, world["normalizer"], source.priors(samples), cfg.action_dim, cfg.state_dim).prior
    _, wam_obs = policy.to_observations([_obs(s["images"], s) for s in samples])
    online = policy.prior_for(wam_obs, [noise_seed(SEED, s["index"]) for s in samples])
    assert cached.uncertainty.shape == (4, 2) and (cached.uncertainty > 0).all()
    torch.testing.assert_close(online.uncertainty, cached.uncertainty, **TOL)
    torch.testing.assert_close(online.latent, cached.latent, **TOL)  # the prior itself as without the gate
    _, one = policy.to_observations([_obs(samples[1]["images"], samples[1])])
    alone = policy.prior_for(one, [noise_seed(SEED, samples[1]["index"])])
    torch.testing.assert_close(alone.uncertainty, cached.uncertainty[1:2], **TOL)  # whatever shares the batch
    with pytest.raises(Exception, match="uncertainty-draws"):  # a cache without it is refused, naming the fix
        open_prior_source(ds, priors=str(world["source"].cache.root), wam=None, online=False, need_image=False,
                          need_uncertainty=True)

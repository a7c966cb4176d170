"""The tiny WAM: VAE reconstruction after a short training, DiT shapes, predict's determinism and latent
steps, the action-free mode, freezing, the checkpoint round trip, and train-wam's exact resume."""

import dataclasses

import numpy as np
import pytest
import torch
from fixtures.synthetic_wam import SyntheticDataset, random_wam

from worldpilot.types import Observation
from worldpilot.wam import TinyWAM, WamCheckpointError, load_wam, make_wam_config, save_wam
from worldpilot.wam.dit import LatentDiT
from worldpilot.wam.source import samples_to_observation
from worldpilot.wam.vae import ConvVAE


@pytest.fixture(scope="module")
def ds():
    return SyntheticDataset(num_episodes=3, episode_len=16, seed=3)


def obs_of(ds, idx):
    return samples_to_observation([ds[i] for i in idx])


def test_vae_reconstructs_held_out_frames_after_short_training():
    def prep(a):
        return torch.from_numpy(a).flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1

    train = prep(SyntheticDataset(num_episodes=6, episode_len=20, seed=0).images)
    held = prep(SyntheticDataset(num_episodes=3, episode_len=20, seed=9).images)  # other colours, positions
    torch.manual_seed(0)
    vae = ConvVAE((16, 32, 64), 4)
    opt = torch.optim.Adam(vae.parameters(), 2e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(150):
        loss, _ = vae.loss(train[torch.randint(len(train), (16,), generator=g)], 1e-3, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        mu, _ = vae.encode(held)
        assert mu.shape == (len(held), 4, 8, 8)  # the 8 x 8 x 4 latent grid
        mse = ((vae.decode(mu).clamp(-1, 1) - held) / 2).pow(2).mean().item()  # on the [0, 1] pixel scale
    mean_image = ((held - train.mean(0, keepdim=True)) / 2).pow(2).mean().item()
    assert mse < 0.006, f"held-out reconstruction mse {mse:.4f} (PSNR {-10 * np.log10(mse):.1f} dB)"
    assert mse < 0.4 * mean_image


def test_dit_shapes_with_and_without_actions():
    cfg = make_wam_config(action_dim=7, state_dim=8)
    assert (cfg.num_tokens, cfg.token_dim) == (32, 16)
    dit = LatentDiT(cfg)
    b = 3
    z = torch.randn(b, 32, 16)
    text = torch.randint(0, cfg.text_vocab, (b, cfg.text_len))
    zp, ap = dit(z, text, torch.randn(b, 8), torch.randn(b, 32, 16), torch.rand(b), torch.randn(b, 16, 7))
    assert zp.shape == (b, 32, 16) and ap.shape == (b, 16, 7)
    zp, ap = dit(z, text, None, torch.randn(b, 32, 16), torch.rand(b))
    assert zp.shape == (b, 32, 16) and ap is None
    torch.testing.assert_close(zp, z)  # zero-initialized outputs: an untrained DiT copies the current latent


def test_predict_shapes_units_and_determinism(ds):
    wam = random_wam(ds)
    obs = obs_of(ds, [0, 5, 20])
    p1 = wam.predict(obs, generator=torch.Generator().manual_seed(7))
    p2 = wam.predict(obs, generator=torch.Generator().manual_seed(7))
    p3 = wam.predict(obs, generator=torch.Generator().manual_seed(8))
    assert p1.latent.shape == (3, 32, 16) and p1.trajectory.shape == (3, 16, ds.action_dim)
    assert torch.equal(p1.latent, p2.latent) and torch.equal(p1.trajectory, p2.trajectory)
    assert not torch.allclose(p1.latent, p3.latent)
    # raw action units: an output of exactly the mean action (zeroed action head) comes back as the dataset mean
    with torch.no_grad():
        wam.dit.final_a.out.weight.zero_()
        wam.dit.final_a.out.bias.zero_()
    traj = wam.predict(obs, generator=torch.Generator().manual_seed(7)).trajectory
    torch.testing.assert_close(traj, torch.from_numpy(ds.action.mean(0)).expand_as(traj))
    img = wam.decode(p1.latent)
    assert img.shape == (3, 2, 64, 64, 3) and img.dtype == torch.uint8
    assert wam.predict(obs, decode=True, generator=torch.Generator().manual_seed(7)).image.shape == img.shape


def test_latent_steps_differ_and_the_last_is_the_final_sample(ds):
    wam = random_wam(ds)
    obs = obs_of(ds, [1, 30])
    noise = torch.randn(2, wam.noise_dim(), generator=torch.Generator().manual_seed(0))
    lat = {k: wam.predict(obs, steps=5, latent_step=k, noise=noise).latent for k in (1, 3, 5)}
    assert not torch.allclose(lat[1], lat[3]) and not torch.allclose(lat[3], lat[5])
    # latent_step 5 of 5 is the Euler sample itself (FlowMatching.euler integrated independently here)
    z_now = wam.encode(obs.images)
    from worldpilot.wam.tiny_wam import tokenize

    text = tokenize(obs.instruction, wam.cfg.text_vocab, wam.cfg.text_len)
    state = wam.normalize_state(obs.state)
    x = wam.flow.euler(lambda x, t: wam._pack(*wam.dit(z_now, text, state, *_split(wam, x, t))), noise, 5)
    torch.testing.assert_close(lat[5], x[:, :32 * 16].reshape(2, 32, 16))
    with pytest.raises(ValueError, match="latent_step"):
        wam.predict(obs, steps=3, latent_step=5)


def _split(wam, x, tau):
    z, a = wam._split(x)
    return z, tau, a


def test_action_free_mode_has_latents_and_no_trajectory(ds):
    wam = random_wam(ds, action_free=True)
    assert wam.noise_dim() == 32 * 16
    p = wam.predict(obs_of(ds, [0, 1]), generator=torch.Generator().manual_seed(0))
    assert p.trajectory is None and p.latent.shape == (2, 32, 16) and torch.isfinite(p.latent).all()


def test_freezing_and_checkpoint_round_trip(ds, tmp_path):
    wam = random_wam(ds)
    wam.requires_grad_(False)
    assert not any(p.requires_grad for p in wam.parameters())
    digest = save_wam(tmp_path / "wam", wam, step=3)
    loaded = load_wam(tmp_path / "wam")
    assert loaded.hash == digest and not loaded.training
    assert not any(p.requires_grad for p in loaded.parameters())
    obs = obs_of(ds, [2, 3])
    a = wam.predict(obs, generator=torch.Generator().manual_seed(1))
    b = loaded.predict(obs, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.latent, b.latent) and torch.equal(a.trajectory, b.trajectory)
    torch.testing.assert_close(loaded.action_std, wam.action_std)  # statistics travel with the checkpoint
    raw = (tmp_path / "wam" / "model.safetensors").read_bytes()
    (tmp_path / "wam" / "model.safetensors").write_bytes(raw[:-4] + b"\x00\x00\x00\x01")
    with pytest.raises(WamCheckpointError, match="sha256"):
        load_wam(tmp_path / "wam")


def test_the_null_control_of_a_vae_wam_carries_no_information(ds, tmp_path):
    """`wam-control --control null` on a VAE WAM (the suites without a feature WAM: Metaworld's, LIBERO's): Z is its
    encoding of the current frame, Ã the data's mean chunk for every scene; same shapes, a hash of its own."""
    from worldpilot.cli import main

    wam = random_wam(ds)
    save_wam(tmp_path / "wam", wam, step=3)
    assert main(["wam-control", "--control", "null", "--from-wam", str(tmp_path / "wam"), "--out", str(tmp_path / "null")]) == 0
    null = load_wam(tmp_path / "null")
    assert null.cfg.null_information and null.hash != load_wam(tmp_path / "wam").hash
    obs = obs_of(ds, [0, 7, 20])
    p, real = null.predict(obs), wam.predict(obs, generator=torch.Generator().manual_seed(0))
    assert p.latent.shape == real.latent.shape and p.trajectory.shape == real.trajectory.shape
    torch.testing.assert_close(p.latent, wam.encode(obs.images))  # the present, not a prediction
    assert torch.equal(p.trajectory[0], p.trajectory[1]) and torch.equal(p.trajectory[1], p.trajectory[2])
    torch.testing.assert_close(p.trajectory[0], wam.action_mean.expand_as(p.trajectory[0]))


def test_bad_observation_is_rejected(ds):
    wam = random_wam(ds)
    obs = Observation(torch.zeros(1, 1, 64, 64, 3, dtype=torch.uint8), ["x"], None)  # one view, WAM expects two
    with pytest.raises(ValueError, match="images expected"):
        wam.predict(obs)


def test_train_wam_resumes_exactly_after_a_kill(tmp_path, monkeypatch):
    from worldpilot.train import vae_wam as T

    demos = SyntheticDataset(num_episodes=4, episode_len=14, seed=1)
    corpus = SyntheticDataset(num_episodes=2, episode_len=14, seed=2, randomize=True)
    opts = T.TrainOptions(vae_steps=3, pretrain_steps=4, posttrain_steps=3, vae_batch=4, batch=8, save_every=2,
                          eval_frames=16, future_offset=3)
    full = T.train_wam(demos, tmp_path / "a", corpus, opts, progress=False)
    assert set(full["held_out"]) == {"pretrain", "posttrain"}
    post = full["held_out"]["posttrain"]
    assert {"latent_mse_step5", "latent_mse_copy_current", "traj_mse", "vae_recon_mse"} <= set(post)

    real_step = T.dit_step

    def killed(wam, table, latents, text, o, phase, step, with_actions):
        if phase == "pretrain" and step == 3:
            raise KeyboardInterrupt
        return real_step(wam, table, latents, text, o, phase, step, with_actions)

    monkeypatch.setattr(T, "dit_step", killed)
    with pytest.raises(KeyboardInterrupt):
        T.train_wam(demos, tmp_path / "b", corpus, opts, progress=False)
    monkeypatch.setattr(T, "dit_step", real_step)
    with pytest.raises(WamCheckpointError, match="--resume"):
        T.train_wam(demos, tmp_path / "b", corpus, opts, progress=False)
    with pytest.raises(WamCheckpointError, match="posttrain_steps was 3, now 5"):
        T.train_wam(demos, tmp_path / "b", corpus, dataclasses.replace(opts, posttrain_steps=5), resume=True,
                    progress=False)
    resumed = T.train_wam(demos, tmp_path / "b", corpus, opts, resume=True, progress=False)
    assert resumed["wam_hash"] == full["wam_hash"]  # bit-identical weights
    wam = load_wam(tmp_path / "b")
    assert isinstance(wam, TinyWAM) and wam.cfg == dataclasses.replace(wam.cfg, future_offset=3)

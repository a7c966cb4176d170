"""World Pilot's pathways, dropout, presets and a tiny overfit."""

import dataclasses

import pytest
import torch
from helpers import synthetic_batch

from worldpilot.config import PRESETS, make_config
from worldpilot.model.action_steering import align_k
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.types import Observation, ShapeError, WamPrior


def model(preset, **kw):
    torch.manual_seed(0)
    return WorldPilot(make_config(preset, **kw))


def randomize_steering_output(m):
    """initialize_weights zero-inits the Latent Steering output (H̄ = H at init); undo that to probe it."""
    torch.nn.init.normal_(m.latent_steering.cross_attn.out_proj.weight, std=0.2)


def make_head_live(m):
    """The zero-initialised head predicts 0 whatever its input; give it weights so inputs matter."""
    torch.nn.init.normal_(m.head.out.weight, std=0.1)
    for blk in m.head.blocks:
        torch.nn.init.normal_(blk.ada[-1].weight, std=0.05)
    return m


def test_latent_steering_off_is_the_identity():
    b = synthetic_batch()
    for preset in ("baseline", "action"):
        m = model(preset).eval()
        h, _ = m.backbone.encode(b.obs)
        assert m.steer_latents(h, b.obs, b.prior) is h  # exactly H, not a copy that could drift


def test_latent_steering_keeps_shape_and_order_and_depends_on_z():
    b = synthetic_batch()
    m = model("full").eval()
    randomize_steering_output(m)
    h, _ = m.backbone.encode(b.obs)
    h1 = m.steer_latents(h, b.obs, b.prior)
    assert h1.shape == h.shape
    other = WamPrior(b.prior.latent + 1.0, b.prior.trajectory)
    h2 = m.steer_latents(h, b.obs, other)
    assert not torch.allclose(h1, h2)
    # token order is kept: permuting H's tokens permutes H̄'s the same way (attention is per query)
    perm = torch.randperm(h.shape[1])
    torch.testing.assert_close(m.steer_latents(h[:, perm], b.obs, b.prior), h1[:, perm], rtol=1e-4, atol=1e-5)


def test_action_steering_adds_exactly_one_token_outside_the_chunk():
    b = synthetic_batch()
    with_token, without = model("full").eval(), model("latent").eval()
    _, _, p1 = with_token.context(b.obs, b.prior)
    _, _, p0 = without.context(b.obs, b.prior)
    assert p1.shape[1] == p0.shape[1] + 1
    out = with_token.sample_actions(b.obs, b.prior, noise=torch.zeros(8, 10, 5))
    assert out.shape == (8, 10, 5)  # the prior token is a prefix, never denoised or returned
    make_head_live(with_token)
    x = torch.zeros(8, 10, 5)
    a1 = with_token.sample_actions(b.obs, b.prior, noise=x)
    a2 = with_token.sample_actions(b.obs, WamPrior(b.prior.latent, b.prior.trajectory * 3 + 1), noise=x)
    assert not torch.allclose(a1, a2)


def test_per_step_and_raw_make_k_tokens():
    b = synthetic_batch()
    base = model("latent").context(b.obs, b.prior)[2].shape[1]
    for preset in ("per-step", "raw-prior"):
        assert model(preset).eval().context(b.obs, b.prior)[2].shape[1] == base + 10


def test_align_k_resamples_time_and_pads_or_crops_dims():
    line = torch.linspace(0, 1, 4).view(1, 4, 1).repeat(1, 1, 3)  # Tw=4 < K=10, Aw=3 < A=5
    out, mask = align_k(line, 10, 5)
    assert out.shape == mask.shape == (1, 10, 5)
    torch.testing.assert_close(out[0, :, 0], torch.linspace(0, 1, 10))  # linear interpolation is exact on a line
    assert mask[..., :3].all() and not mask[..., 3:].any() and (out[..., 3:] == 0).all()
    long = torch.linspace(0, 1, 16).view(1, 16, 1).repeat(2, 1, 7)  # Tw=16 > K, Aw=7 > A
    out, mask = align_k(long, 10, 5)
    assert out.shape == (2, 10, 5) and mask.all()
    torch.testing.assert_close(out[0, :, 4], torch.linspace(0, 1, 10))
    # same control rate: crop in time, pad past the end and mark it invalid
    out, mask = align_k(long[:, :6], 10, 5, rate=1.0)
    torch.testing.assert_close(out[0, :6, 0], long[0, :6, 0])
    assert mask[:, :6].all() and not mask[:, 6:].any()
    # a trajectory mask shortens the valid prefix
    tm = torch.tensor([[True] * 8 + [False] * 8] * 2)
    out, _ = align_k(long, 10, 5, tm)
    torch.testing.assert_close(out[0, -1, 0], long[0, 7, 0])


def test_condition_dropout_only_in_training():
    b = synthetic_batch()
    m = model("full", steering=dict(dropout=1.0))
    randomize_steering_output(m)
    h, _ = m.backbone.encode(b.obs)
    shifted = WamPrior(b.prior.latent + 5, b.prior.trajectory + 5)
    m.train()  # p = 1: every prior dropped, replaced by the null embedding
    torch.testing.assert_close(m.steer_latents(h, b.obs, b.prior), m.steer_latents(h, b.obs, shifted))
    torch.testing.assert_close(m.prior_tokens(b.prior, 8), m.prior_tokens(shifted, 8))
    torch.testing.assert_close(m.prior_tokens(b.prior, 8), m.action_steering.null.expand(8, 1, -1))
    m.eval()  # eval: never dropped
    assert not torch.allclose(m.steer_latents(h, b.obs, b.prior), m.steer_latents(h, b.obs, shifted))
    m0 = model("full", steering=dict(dropout=0.0)).train()
    assert not torch.allclose(m0.prior_tokens(b.prior, 8), m0.prior_tokens(shifted, 8))
    mp = model("full", steering=dict(dropout=0.3)).train()
    torch.manual_seed(1)
    drops = torch.stack([mp._drop_mask(1000, "cpu") for _ in range(5)]).float().mean()
    assert abs(drops.item() - 0.3) < 0.03


def test_every_preset_runs_loss_and_sampling():
    b = synthetic_batch()
    for preset in PRESETS:
        m = model(preset)
        if preset != "wam-only":
            loss, logs = m.compute_loss(b)
            loss.backward()
            assert torch.isfinite(loss) and logs["loss"] > 0
        out = m.eval().sample_actions(b.obs, b.prior, noise=torch.randn(8, 10, 5))
        assert out.shape == (8, 10, 5) and torch.isfinite(out).all()


def test_flow_init_starts_from_the_prior():
    b = synthetic_batch()
    m = make_head_live(model("flow-init").eval())
    x = torch.zeros(8, 10, 5)
    a1 = m.sample_actions(b.obs, b.prior, noise=x)
    a2 = m.sample_actions(b.obs, WamPrior(b.prior.latent, b.prior.trajectory + 1), noise=x)
    assert not torch.allclose(a1, a2)
    # with no trajectory it samples from the given noise at tau = 0, like the other presets
    m0 = model("flow-init").eval()  # zero-init head: predicts 0 from any start
    assert m0.sample_actions(b.obs, WamPrior(b.prior.latent), noise=torch.randn(8, 10, 5)).abs().max() < 1e-6


def test_flow_init_trains_on_the_path_it_samples():
    """flow-init's flow starts from b * Align_K(Ã) + (1 - b) * eps in training as in sampling (the paper's row
    trains with the WAM's trajectory as the source; a test-time-only injection would be another method)."""
    b = synthetic_batch()
    eps = torch.randn(8, 10, 5)
    aligned = align_k(b.prior.trajectory, 10, 5)[0]
    m = model("flow-init", steering=dict(dropout=0.0, flow_init_tau=0.5)).train()
    torch.testing.assert_close(m.flow_source(eps, b.prior), 0.5 * aligned + 0.5 * eps)
    torch.testing.assert_close(m.eval().flow_source(eps, b.prior), 0.5 * aligned + 0.5 * eps)
    torch.testing.assert_close(m.flow_source(eps, WamPrior(b.prior.latent)), eps)  # no trajectory: the noise
    dropped = model("flow-init", steering=dict(dropout=1.0)).train()  # every trajectory dropped: the noise
    torch.testing.assert_close(dropped.flow_source(eps, b.prior), eps)
    assert model("full").flow_source(eps, b.prior) is eps  # the other presets start from the noise
    # the training loss sees the trajectory: the same noise and tau, another Ã, another loss
    live = make_head_live(model("flow-init", steering=dict(dropout=0.0))).train()
    losses = []
    for traj in (b.prior.trajectory, b.prior.trajectory + 2):
        torch.manual_seed(0)
        losses.append(live.compute_loss(dataclasses.replace(b, prior=WamPrior(b.prior.latent, traj)))[0])
    assert not torch.isclose(losses[0], losses[1])


def test_wam_only_executes_the_aligned_trajectory():
    b = synthetic_batch()
    m = model("wam-only")
    torch.testing.assert_close(m.sample_actions(b.obs, b.prior), align_k(b.prior.trajectory, 10, 5)[0])
    with pytest.raises(RuntimeError, match="wam-only"):
        m.compute_loss(b)


def test_missing_prior_uses_the_null_embedding():
    b = synthetic_batch()
    m = model("full").eval()
    out = m.sample_actions(b.obs, WamPrior(), noise=torch.zeros(8, 10, 5))
    assert out.shape == (8, 10, 5)


def test_boundary_errors_name_the_field():
    with pytest.raises(ShapeError, match=r"Observation.images.*\(B, V, H, W, 3\)"):
        Observation(torch.zeros(2, 64, 64, 3, dtype=torch.uint8), ["a", "b"])
    with pytest.raises(ShapeError, match="Observation.instruction"):
        Observation(torch.zeros(2, 1, 64, 64, 3, dtype=torch.uint8), ["a"])
    with pytest.raises(ShapeError, match="WamPrior.trajectory"):
        WamPrior(torch.zeros(2, 4, 16), torch.zeros(3, 16, 5))
    with pytest.raises(ValueError, match="preset"):
        make_config("nonsense")
    with pytest.raises(ValueError, match="SteeringConfig.dropout"):
        make_config("full", steering=dict(dropout=1.5))


def test_instruction_changes_the_hidden_states():
    b = synthetic_batch()
    m = model("baseline").eval()
    h1, _ = m.backbone.encode(b.obs)
    other = Observation(b.obs.images, ["open the drawer"] * 8, b.obs.state)
    h2, _ = m.backbone.encode(other)
    n_img = 2 * 64
    assert not torch.allclose(h1[:, :n_img], h2[:, :n_img])  # FiLM: the image tokens themselves change


def test_overfit_full_model_on_a_fixed_batch():
    """The `full` model fits 8 fixed samples: sampled chunks reach MSE < 0.05 (from ~1.3) within 150 steps (measured
    0.015 at 150 steps, 23 s on the loaded 2-core machine; the time is not asserted)."""
    torch.manual_seed(0)
    b = synthetic_batch(seed=3, image_size=32)
    m = WorldPilot(make_config("full", steering=dict(dropout=0.0), backbone=dict(image_size=32)))
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    steps = 150
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    noise = torch.randn(8, 10, 5, generator=torch.Generator().manual_seed(0))
    initial = (m.eval().sample_actions(b.obs, b.prior, noise=noise) - b.actions).pow(2).mean().item()
    m.train()
    for _ in range(steps):
        loss, _ = m.compute_loss(b)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)  # w(tau) reaches 400: clipping keeps Adam stable
        opt.step()
        sched.step()
    final = (m.eval().sample_actions(b.obs, b.prior, noise=noise) - b.actions).pow(2).mean().item()
    assert initial > 0.5
    assert final < 0.05, (initial, final)


def test_the_wam_stays_outside_the_policy_network_frozen():
    """Policy holds the WAM and computes the prior; the model takes the prior only, so its parameters, its state
    dict and train() never touch W_phi."""
    import numpy as np

    from worldpilot.data.normalize import Normalizer
    from worldpilot.runtime.policy import Policy, PolicyOptions
    from worldpilot.wam.config import WamConfig
    from worldpilot.wam.tiny_wam import TinyWAM

    torch.manual_seed(0)
    b = synthetic_batch(b=4)
    wam = TinyWAM(WamConfig(width=32, depth=1, heads=2, traj_len=16, action_dim=5))
    m = WorldPilot(make_config("full", steering=dict(latent_dim=wam.cfg.token_dim)))
    stats = {"action": {"mean": np.zeros(5), "std": np.ones(5)},
             "observation.state": {"mean": np.zeros(8), "std": np.ones(8)}}
    policy = Policy(m, Normalizer(stats), wam, PolicyOptions(wam_steps=2, latent_step=2))
    before = {k: v.clone() for k, v in wam.state_dict().items()}
    assert policy.wam is wam and not hasattr(m, "wam")
    assert not any(k.startswith("wam.") for k in m.state_dict())  # never saved with the policy
    assert not any(p is q for p in m.parameters() for q in wam.parameters())
    m.train()
    assert not wam.training and not any(p.requires_grad for p in wam.parameters())
    raw = Observation(b.obs.images, b.obs.instruction, b.obs.state)
    prior = policy.prior_for(raw)
    assert not prior.latent.requires_grad and prior.trajectory.shape == (4, 16, 5)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2)
    loss, _ = m.compute_loss(type(b)(b.obs, b.actions, b.action_mask, prior))
    loss.backward()
    assert all(p.grad is None for p in wam.parameters())
    opt.step()
    for k, v in wam.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_cond_token_feeds_the_first_token_of_h_into_adaln():
    """With cond_token the first token of H̄ (the geometry token) conditions every block; without it, a head whose
    cross-attention is switched off cannot see H at all."""
    b = synthetic_batch()
    x = torch.randn(8, 10, b.actions.shape[-1])
    tau = torch.full((8,), 0.5)
    outs = {}
    for cond in (False, True):
        m = make_head_live(model("baseline", head=dict(cond_token=cond))).eval()
        for blk in m.head.blocks:
            torch.nn.init.zeros_(blk.cross.out_proj.weight)  # no cross-attention: H reaches the head only via adaLN
            torch.nn.init.zeros_(blk.cross.out_proj.bias)
        assert (m.head.cond_proj is not None) == cond
        with torch.no_grad():
            h, mask, prefix = m.context(b.obs, WamPrior())
            first = m.head(x, tau, prefix, h, mask)
            h2 = h.clone()
            h2[:, 0] += 1.0  # move only the geometry token
            moved = m.head(x, tau, prefix, h2, mask)
            h3 = h.clone()
            h3[:, 1:] += 1.0  # every other token
            others = m.head(x, tau, prefix, h3, mask)
        outs[cond] = ((moved - first).abs().max().item(), (others - first).abs().max().item())
    assert outs[False] == (0.0, 0.0), outs
    assert outs[True][0] > 1e-3 and outs[True][1] == 0.0, outs


def test_lead_weight_weighs_the_executed_actions_of_the_chunk():
    b = synthetic_batch()
    losses = {}
    for lw in (1.0, 4.0):
        m = make_head_live(model("baseline", head=dict(lead_weight=lw, lead_steps=2)))
        w = m._lead_weights(b.actions)
        if lw == 1.0:
            assert w is None  # the paper's uniform loss
        else:
            assert torch.allclose(w.mean(), torch.tensor(1.0)) and w[0] == w[1] == 4 * w[2]
        torch.manual_seed(1)
        losses[lw] = m.compute_loss(b)[0].item()
    assert losses[1.0] != losses[4.0]  # same weights and draws, another weighting of the same errors
    with pytest.raises(ValueError, match="lead_weight"):
        make_config("baseline", head=dict(lead_weight=0.0))
    with pytest.raises(ValueError, match="lead_steps"):
        make_config("baseline", head=dict(lead_steps=0))


def test_a_time_reversed_trajectory_changes_every_trajectory_preset():
    """The order of Ã matters to every preset that reads it (raw-prior's K tokens once carried no step position,
    so the head's attention saw them as a set and a reversed trajectory gave the same actions)."""
    b = synthetic_batch()
    rev = WamPrior(b.prior.latent, b.prior.trajectory.flip(1), image=b.prior.image)
    readers = [p for p in PRESETS if make_config(p).steering.action != "off" or make_config(p).wam_only]
    assert {"action", "full", "per-step", "flow-init", "raw-prior", "wam-only"} <= set(readers)
    for preset in readers:
        m = model(preset).eval()
        if preset != "wam-only":
            make_head_live(m)
        noise = torch.randn(8, 10, 5, generator=torch.Generator().manual_seed(0))
        a1, a2 = m.sample_actions(b.obs, b.prior, noise=noise), m.sample_actions(b.obs, rev, noise=noise)
        change = (a1 - a2).abs().mean() / a1.abs().mean()
        assert change > 1e-3, (preset, change.item())


def test_decoded_image_steering_works_with_an_encoder_that_reads_the_hand():
    """The decoded future image goes through the live view's encoder; one pretrained to read the hand's pose needs
    a proprio state there too (it once got None and every decoded-image training step failed)."""
    b = synthetic_batch()
    b.obs.proprio = b.obs.state.clone()
    m = model("decoded-image", backbone=dict(hand_state_dim=8)).eval()
    randomize_steering_output(m)
    h, _ = m.backbone.encode(b.obs)
    other = WamPrior(b.prior.latent, b.prior.trajectory, image=b.prior.image.flip(0))
    out1, out2 = m.steer_latents(h, b.obs, b.prior), m.steer_latents(h, b.obs, other)
    assert (out1 - out2).abs().mean() > 1e-4  # the future image steers H
    assert torch.isfinite(m.train().compute_loss(b)[0])


def test_a_policy_trained_on_stale_priors_reads_the_age():
    """max_prior_age > 0: the prior's age (WamPrior.age, decisions since the WAM ran) reaches the actions; a prior
    without an age reads as fresh (age 0); at init the embedding is zero, so a fresh prior is read as the paper's."""
    from dataclasses import replace

    b = synthetic_batch()
    m = make_head_live(model("full", steering=dict(max_prior_age=4))).eval()
    randomize_steering_output(m)
    noise = torch.randn(8, 10, 5, generator=torch.Generator().manual_seed(0))
    aged = replace(b.prior, age=torch.full((8,), 2, dtype=torch.long))
    torch.testing.assert_close(m.sample_actions(b.obs, aged, noise=noise), m.sample_actions(b.obs, b.prior, noise=noise))
    for emb in (m.age_dyn, m.age_act):
        torch.nn.init.normal_(emb.weight, std=0.5)
    fresh = replace(b.prior, age=torch.zeros(8, dtype=torch.long))
    a0, a2 = m.sample_actions(b.obs, fresh, noise=noise), m.sample_actions(b.obs, aged, noise=noise)
    torch.testing.assert_close(m.sample_actions(b.obs, b.prior, noise=noise), a0)
    assert (a0 - a2).abs().mean() > 1e-3 * a0.abs().mean()
    assert model("full").age_dyn is None  # the paper's policy has no age input


def test_the_uncertainty_gate_scales_the_steering():
    """uncertainty_gate: a closed gate (g = 0) leaves H unsteered and puts the null in place of s; a prior without
    an uncertainty passes ungated; a fresh gate is open (g = sigmoid(4)) and does not read the uncertainty yet."""
    from dataclasses import replace

    b = synthetic_batch()
    m = make_head_live(model("full", steering=dict(uncertainty_gate=True))).eval()
    randomize_steering_output(m)
    unsure = replace(b.prior, uncertainty=torch.rand(8, 2) + 0.1)
    h, _ = m.backbone.encode(b.obs)
    g = m.gates(unsure)
    assert g.shape == (8, 2) and torch.allclose(g, torch.full_like(g, torch.sigmoid(torch.tensor(4.0)).item()))
    assert m.gates(b.prior) is None  # no uncertainty: nothing to gate by
    torch.nn.init.constant_(m.gate[-1].bias, -30.0)  # closed
    torch.testing.assert_close(m.steer_latents(h, b.obs, unsure), h)
    null = m.action_steering.null.expand(8, 1, -1)
    torch.testing.assert_close(m.prior_tokens(unsure, 8), null)
    assert (m.steer_latents(h, b.obs, b.prior) - h).abs().mean() > 1e-4  # ungated without an uncertainty
    torch.nn.init.normal_(m.gate[-1].weight, std=1.0)
    torch.nn.init.zeros_(m.gate[-1].bias)
    other = replace(b.prior, uncertainty=torch.rand(8, 2) * 5)
    assert (m.gates(unsure) - m.gates(other)).abs().max() > 1e-3  # a trained gate reads the uncertainty

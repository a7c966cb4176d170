"""The authors' release's choices as named options (SteeringConfig latent_proj / latent_positions / latent_residual /
trajectory_steps / dropout_mode "per-batch", HeadConfig block_layout, FlowConfig tau_draws) and the `full@release`
variant: each option changes what it should, and the defaults leave every preset as it was."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import synthetic_batch

from worldpilot.config import PRESETS, VARIANTS, FlowConfig, HeadConfig, ModelConfig, SteeringConfig, make_config
from worldpilot.model.action_head import AlternatingBlock, DiTBlock
from worldpilot.model.action_steering import align_k
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.types import Batch, Observation, WamPrior

torch.set_num_threads(1)

NEW_FIELDS = {"steering": {"latent_proj", "latent_positions", "latent_residual", "trajectory_steps"},
              "head": {"block_layout"}, "flow": {"tau_draws"}}


def model(preset="full", **kw):
    torch.manual_seed(0)
    return WorldPilot(make_config(preset, action_dim=5, state_dim=8, **kw))


def live(m):
    """Every weight nudged off its (often zero) init, so every path reaches the output."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return m


def test_defaults_are_the_paper_and_every_preset_keeps_its_config():
    assert (SteeringConfig().latent_proj, SteeringConfig().latent_positions, SteeringConfig().latent_residual,
            SteeringConfig().trajectory_steps, SteeringConfig().dropout_mode) == ("mlp", True, "pre-norm", 0,
                                                                                 "independent")
    assert HeadConfig().block_layout == "self+cross" and FlowConfig().tau_draws == 1
    for p in PRESETS:  # a saved config without the new keys loads as the same config
        d = make_config(p).to_dict()
        old = {k: ({f: x for f, x in v.items() if f not in NEW_FIELDS.get(k, ())} if isinstance(v, dict) else v)
               for k, v in d.items()}
        assert ModelConfig.from_dict(old) == make_config(p)


def test_post_norm_fuser_and_linear_projector():
    m = model(steering=dict(latent_proj="linear", latent_positions=False, latent_residual="post-norm"))
    ls = m.latent_steering
    assert len(ls.f_dyn) == 1 and ls.norm_q is None and ls.norm_kv is None and ls.norm_out is not None
    ref = model().latent_steering
    n = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    d = ref.width
    assert n(ref) - n(ls) == (d * d + d) + 2 * (2 * d) - 2 * d  # the 2nd Linear and 2 pre-norms, plus 1 post-norm
    b = synthetic_batch()
    live(m).eval()
    h, _ = m.backbone.encode(b.obs)
    out = m.steer_latents(h, b.obs, b.prior)
    zero = torch.nn.functional.layer_norm(h, (d,), ls.norm_out.weight, ls.norm_out.bias)
    assert out.shape == h.shape and not torch.allclose(out, zero)
    # post-norm: H̄ = LN(H + CrossAttn(H, D)) exactly, no positions on D
    dd = ls.f_dyn(b.prior.latent) + ls.rho_fut
    att = ls.cross_attn(h, dd, dd, need_weights=False)[0]
    torch.testing.assert_close(out, ls.norm_out(h + att))
    # without positions, D is a set: permuting the latent tokens leaves H̄ unchanged
    perm = WamPrior(b.prior.latent.flip(1), b.prior.trajectory)
    torch.testing.assert_close(out, m.steer_latents(h, b.obs, perm))
    m_pos = live(model(steering=dict(latent_residual="post-norm"))).eval()
    assert not torch.allclose(m_pos.steer_latents(h, b.obs, b.prior), m_pos.steer_latents(h, b.obs, perm))


def test_a_truncated_trajectory_ignores_steps_beyond_n():
    b = synthetic_batch()  # Tw = 16, K = 10
    changed = b.prior.trajectory.clone()
    changed[:, 10:] += 7.0
    a1, m1 = align_k(b.prior.trajectory, 10, 5, steps=10)
    a2, m2 = align_k(changed, 10, 5, steps=10)
    torch.testing.assert_close(a1, a2)
    torch.testing.assert_close(a1, b.prior.trajectory[:, :10])  # N = K: the first K steps themselves
    assert not torch.allclose(align_k(b.prior.trajectory, 10, 5)[0], align_k(changed, 10, 5)[0])  # default: all
    mask = torch.ones(8, 16, dtype=torch.bool)
    mask[:, 6:] = False
    torch.testing.assert_close(align_k(b.prior.trajectory, 10, 5, mask, steps=10)[1],
                               align_k(b.prior.trajectory[:, :10], 10, 5, mask[:, :10])[1])
    for preset in ("full", "wam-only", "flow-init"):
        m = live(model(preset, steering=dict(trajectory_steps=10))).eval()
        noise = torch.randn(8, 10, 5, generator=torch.Generator().manual_seed(0))
        x1 = m.sample_actions(b.obs, b.prior, noise=noise)
        x2 = m.sample_actions(b.obs, WamPrior(b.prior.latent, changed), noise=noise)
        torch.testing.assert_close(x1, x2)
        shorter = b.prior.trajectory.clone()
        shorter[:, 3] += 7.0
        assert not torch.allclose(x1, m.sample_actions(b.obs, WamPrior(b.prior.latent, shorter), noise=noise))


def test_per_batch_dropout_drops_every_sample_together_and_removes_the_tokens():
    m = live(model(steering=dict(dropout=0.5, dropout_mode="per-batch"))).train()
    torch.manual_seed(0)
    draws = [m._drop_masks(8, "cpu") for _ in range(400)]
    for lat, act in draws:
        assert lat is act and (lat.all() or not lat.any())  # one draw for the batch and both pathways
    rate = sum(bool(lat[0]) for lat, _ in draws) / len(draws)
    assert abs(rate - 0.5) < 0.1
    b = synthetic_batch()
    h, _ = m.backbone.encode(b.obs)
    every, none = torch.ones(8, dtype=torch.bool), torch.zeros(8, dtype=torch.bool)
    assert m.steer_latents(h, b.obs, b.prior, every) is h  # removed: H̄ = H, not a null token
    assert m.prior_tokens(b.prior, 8, every) is None  # removed: no token s
    assert m.prior_tokens(b.prior, 8, none).shape == (8, 1, m.cfg.head.width)
    assert not torch.allclose(m.steer_latents(h, b.obs, b.prior, none), h)
    _, _, p_drop = m.context(b.obs, b.prior, drops=(every, every))
    _, _, p_keep = m.context(b.obs, b.prior, drops=(none, none))
    assert p_keep.shape[1] == p_drop.shape[1] + 1
    m.eval()  # a missing prior at inference is removed the same way
    assert m.steer_latents(h, b.obs, WamPrior()) is h and m.prior_tokens(WamPrior(), 8) is None
    loss, _ = m.train().compute_loss(b)
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="dropout_mode"):
        SteeringConfig(dropout_mode="per-sample")


def test_alternating_head_blocks_and_query_count():
    m = model(head=dict(block_layout="alternating", depth=4, num_queries=32))
    blocks = m.head.blocks
    assert all(isinstance(x, AlternatingBlock) for x in blocks)
    assert [x.cross for x in blocks] == [True, False, True, False]
    assert m.head.queries.shape == (1, 32, m.cfg.head.width)
    ref = model(head=dict(depth=4))
    assert all(isinstance(x, DiTBlock) for x in ref.head.blocks)
    d = m.cfg.head.width
    n = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    # a self+cross block has two attentions and a 9d adaLN; an alternating one, one attention and a 2d adaLN
    assert n(ref.head.blocks[0]) - n(blocks[0]) == (4 * d * d + 4 * d) + 7 * (d * d + d)
    b = synthetic_batch()
    live(m)
    loss, _ = m.train().compute_loss(b)
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in m.head.blocks.parameters())
    out = m.eval().sample_actions(b.obs, b.prior, noise=torch.randn(8, 10, 5))
    assert out.shape == (8, 10, 5)
    h, mask, prefix = m.context(b.obs, b.prior)  # the even (cross) blocks read H̄, the odd ones do not
    x, tau = torch.randn(8, 10, 5), torch.full((8,), 0.3)
    base = m.head(x, tau, prefix, h, mask)
    assert not torch.allclose(base, m.head(x, tau, prefix, h + 1.0, mask))
    with pytest.raises(ValueError, match="block_layout"):
        HeadConfig(block_layout="cross-only")


def test_tau_draws_repeat_the_head_over_one_backbone_pass():
    b = synthetic_batch()
    m = live(model(flow=dict(tau_draws=4)))
    calls, rows = [], []
    m.backbone.register_forward_hook(lambda mod, i, o: calls.append(1))
    m.head.register_forward_hook(lambda mod, i, o: rows.append(i[0].shape[0]))
    orig = m.flow.sample_tau
    taus = []
    m.flow.sample_tau = lambda n, device=None: taus.append(orig(n, device)) or taus[-1]
    loss, _ = m.train().compute_loss(b)
    assert rows == [32] and len(taus[0]) == 32 and len(calls) <= 1 and torch.isfinite(loss)
    # with the same draws, the loss is the single-draw loss of the batch repeated 4 times (each sample's 4 draws
    # weigh as 4 samples)
    nodrop = lambda c: dataclasses.replace(c, steering=dataclasses.replace(c.steering, dropout=0.0))  # noqa: E731
    m.cfg = nodrop(m.cfg)
    m1 = WorldPilot(nodrop(dataclasses.replace(m.cfg, flow=FlowConfig(tau_draws=1))))
    m1.load_state_dict(m.state_dict())
    m1.train()
    rep = lambda t: t.repeat(4, *([1] * (t.ndim - 1)))  # noqa: E731
    obs4 = Observation(rep(b.obs.images), list(b.obs.instruction) * 4, rep(b.obs.state))
    b4 = Batch(obs4, rep(b.actions), rep(b.action_mask), WamPrior(rep(b.prior.latent), rep(b.prior.trajectory)))
    torch.manual_seed(6)
    l4, _ = m.compute_loss(b)
    torch.manual_seed(6)
    l1, _ = m1.compute_loss(b4)
    torch.testing.assert_close(l4, l1)
    with pytest.raises(ValueError, match="tau_draws"):
        FlowConfig(tau_draws=0)


def test_full_at_release_is_the_release_model():
    assert "full@release" in VARIANTS and "full@release" not in PRESETS  # the paper's presets keep their list
    cfg = make_config("full@release")
    st, hd = cfg.steering, cfg.head
    assert (cfg.preset, st.latent, st.action) == ("full@release", "latent", "token")
    assert (st.latent_dim, st.heads, st.dropout, st.dropout_mode) == (12544, 8, 0.2, "per-batch")
    assert (st.latent_proj, st.latent_positions, st.latent_residual, st.trajectory_steps) == ("linear", False,
                                                                                            "post-norm", 10)
    assert (hd.width, hd.depth, hd.heads, hd.num_queries, hd.block_layout, hd.use_state) == (768, 16, 12, 32,
                                                                                            "alternating", False)
    assert cfg.flow.tau_draws == 4 and cfg.action_dim == 7
    assert make_config("full@release", action_dim=14).action_dim == 14  # the caller's overrides win
    assert make_config("full@release", steering=dict(dropout=0.0)).steering.dropout == 0.0
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="full@release"):
        make_config("full@nothing")


def test_full_at_release_trains_and_samples_at_small_width():
    """The release's options together (head shrunk for the CPU): 2 camera tokens, truncation, per-batch removal,
    alternating blocks, 4 draws."""
    cfg = make_config("full@release", action_dim=5, state_dim=8, steering=dict(latent_dim=16),
                      head=dict(width=64, depth=2, heads=4, num_queries=4))
    torch.manual_seed(0)
    m = WorldPilot(cfg)
    b = synthetic_batch(nz=2)
    loss, _ = m.train().compute_loss(b)
    loss.backward()
    assert torch.isfinite(loss)
    out = m.eval().sample_actions(b.obs, b.prior, noise=torch.randn(8, 10, 5))
    assert out.shape == (8, 10, 5) and torch.isfinite(out).all()

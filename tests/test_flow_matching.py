"""The shared flow-matching maths, checked analytically."""

import torch

from worldpilot.config import FlowConfig
from worldpilot.model.flow_matching import FlowMatching


def test_euler_integrates_a_constant_velocity_exactly():
    fm = FlowMatching()
    x0 = torch.randn(4, 10, 5)
    c = torch.randn(4, 10, 5)
    for steps in (1, 4, 10):
        x1 = fm.euler_velocity(lambda x, tau: c, x0, steps)
        torch.testing.assert_close(x1, x0 + c, rtol=0, atol=1e-5)


def test_clean_action_loss_equals_velocity_mse():
    fm = FlowMatching()
    g = torch.Generator().manual_seed(0)
    a_star, eps, a_hat = (torch.randn(16, 10, 5, generator=g) for _ in range(3))
    tau = torch.rand(16, generator=g) * 0.9  # (1 - tau) >= 0.1: the clamp is not active
    x_tau = fm.interpolate(a_star, eps, tau)
    v_pred = fm.velocity(a_hat, x_tau, tau)
    v_target = a_star - eps
    velocity_mse = (v_pred - v_target).pow(2).mean()
    torch.testing.assert_close(fm.loss(a_hat, a_star, tau), velocity_mse, rtol=1e-5, atol=1e-6)


def test_weight_is_clamped_near_clean():
    fm = FlowMatching(FlowConfig(min_one_minus_tau=0.05))
    w = fm.weight(torch.tensor([0.0, 0.5, 0.99, 1.0]))
    torch.testing.assert_close(w, torch.tensor([1.0, 4.0, 400.0, 400.0]))


def test_sampler_returns_the_target_when_the_model_predicts_it():
    fm = FlowMatching()
    target = torch.randn(3, 10, 5)
    for steps in (1, 4, 7):
        out = fm.euler(lambda x, tau: target, torch.randn(3, 10, 5), steps)
        torch.testing.assert_close(out, target, rtol=0, atol=1e-5)
    # and from a later start (flow-init)
    out = fm.euler(lambda x, tau: target, torch.randn(3, 10, 5), 2, tau0=0.5)
    torch.testing.assert_close(out, target, rtol=0, atol=1e-5)


def test_masked_loss_ignores_padded_steps():
    fm = FlowMatching()
    a_star, a_hat = torch.zeros(2, 4, 3), torch.zeros(2, 4, 3)
    a_hat[:, 3] = 100.0  # error only on the padded step
    mask = torch.tensor([[True, True, True, False]] * 2)
    assert fm.loss(a_hat, a_star, torch.full((2,), 0.5), mask).item() == 0.0
    assert fm.loss(a_hat, a_star, torch.full((2,), 0.5)).item() > 0.0


def test_tau_follows_beta_1p5_1():
    g = torch.Generator().manual_seed(0)
    tau = FlowMatching().sample_tau(200_000, generator=g)  # default: the noise level 1 - tau ~ Beta(1.5, 1)
    assert 0 < tau.min() and tau.max() < 1
    assert abs(tau.mean().item() - 0.4) < 0.005  # mean of Beta(1.5, 1) = 1.5 / 2.5
    tau = FlowMatching(FlowConfig(beta_on="tau")).sample_tau(200_000, generator=g)
    assert abs(tau.mean().item() - 0.6) < 0.005


def test_step_weight_scales_each_position_of_the_chunk():
    fm = FlowMatching()
    a_star, a_hat, tau = torch.zeros(2, 4, 3), torch.zeros(2, 4, 3), torch.full((2,), 0.5)
    a_hat[:, 0] = 1.0  # error only on the first step
    plain = fm.loss(a_hat, a_star, tau).item()
    w = torch.tensor([3.0, 1.0, 1.0, 1.0])
    assert abs(fm.loss(a_hat, a_star, tau, step_weight=w).item() - 3 * plain) < 1e-6
    mask = torch.ones(2, 4, dtype=torch.bool)
    assert abs(fm.loss(a_hat, a_star, tau, mask, step_weight=w).item() - 3 * plain) < 1e-6
    a_hat[:, 0], a_hat[:, 2] = 0.0, 1.0  # an error on a later step keeps its weight 1
    assert abs(fm.loss(a_hat, a_star, tau, step_weight=w).item() - plain) < 1e-6

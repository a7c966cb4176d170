"""The one flow-matching module: interpolation, tau sampling, the clean-prediction loss and the Euler sampler.

Conventions (docs/design.md §2): tau = 1 is clean, X_tau = tau * A + (1 - tau) * eps. The network
predicts the clean sample Â; its velocity is v = (Â - X_tau) / (1 - tau). The loss w(tau) * ||Â - A||^2
with w = 1 / (1 - tau)^2 equals the velocity-space MSE ||v - (A - eps)||^2 exactly, since
A - eps = (A - X_tau) / (1 - tau). (1 - tau) is clamped at `min_one_minus_tau` in both places.
Used by the action head and by the WAM's latent DiT alike.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from worldpilot.config import FlowConfig


class FlowMatching:
    def __init__(self, cfg: FlowConfig | None = None):
        self.cfg = cfg or FlowConfig()

    def sample_tau(self, batch_size: int, device=None, generator: torch.Generator | None = None) -> torch.Tensor:
        """Flow times (B,) on (0, 1): 1 - tau ~ Beta(alpha, beta) (`beta_on="noise"`, default) or tau ~ Beta."""
        # Beta via two Gammas so a generator can be passed (torch.distributions takes none)
        a = torch._standard_gamma(torch.full((batch_size,), self.cfg.tau_alpha, device=device), generator=generator)
        b = torch._standard_gamma(torch.full((batch_size,), self.cfg.tau_beta, device=device), generator=generator)
        x = a / (a + b)
        return (1 - x if self.cfg.beta_on == "noise" else x).clamp(1e-4, 1 - 1e-4)

    @staticmethod
    def interpolate(clean: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """X_tau = tau * clean + (1 - tau) * noise; tau (B,) broadcasts over the trailing dims."""
        t = tau.view(-1, *([1] * (clean.ndim - 1)))
        return t * clean + (1 - t) * noise

    def one_minus_tau(self, tau: torch.Tensor, ndim: int) -> torch.Tensor:
        return (1 - tau).clamp_min(self.cfg.min_one_minus_tau).view(-1, *([1] * (ndim - 1)))

    def weight(self, tau: torch.Tensor) -> torch.Tensor:
        """w(tau) = 1 / (1 - tau)^2 with (1 - tau) clamped; shape (B,)."""
        return 1.0 / (1 - tau).clamp_min(self.cfg.min_one_minus_tau) ** 2

    def velocity(self, clean_pred: torch.Tensor, x_tau: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """v = (Â - X_tau) / (1 - tau)."""
        return (clean_pred - x_tau) / self.one_minus_tau(tau, x_tau.ndim)

    def loss(self, clean_pred: torch.Tensor, clean: torch.Tensor, tau: torch.Tensor,
             mask: torch.Tensor | None = None, step_weight: torch.Tensor | None = None) -> torch.Tensor:
        """Mean of w(tau) * (Â - A)^2 over the valid entries. clean (B, T, C); mask (B, T) bool or None;
        step_weight (T,) an extra weight per sequence position (None: uniform)."""
        err = (clean_pred - clean).pow(2) * self.weight(tau).view(-1, *([1] * (clean.ndim - 1)))
        if step_weight is not None:
            err = err * step_weight.to(err.dtype).view(1, -1, *([1] * (clean.ndim - 2)))
        if mask is None:
            return err.mean()
        m = mask.to(err.dtype).view(*mask.shape, *([1] * (err.ndim - mask.ndim)))
        return (err * m).sum() / (m.sum() * err[0, 0].numel()).clamp_min(1.0)

    def euler(self, predict_clean: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor,
              num_steps: int | None = None, tau0: float = 0.0,
              on_step: Callable[[int, torch.Tensor], None] | None = None,
              stop_after: int | None = None) -> torch.Tensor:
        """Integrate dX/dtau = v from tau0 (noise) to 1 (clean) in `num_steps` equal Euler steps.

        predict_clean(x, tau (B,)) -> Â. The last step lands exactly on Â, so a model that predicts
        the target returns it. on_step(i, clean_pred) lets a caller read intermediate predictions
        (the WAM takes its latent after step 1, 3 or 5). `stop_after` = k < num_steps: return the clean
        prediction of step k instead, without running the later steps (k = num_steps is the full integration).
        """
        n = num_steps or self.cfg.num_steps
        if stop_after is not None and not 1 <= stop_after <= n:
            raise ValueError(f"euler: stop_after must be in 1..{n} (the number of steps), found {stop_after}")
        x = x0
        taus = torch.linspace(tau0, 1.0, n + 1, device=x0.device, dtype=x0.dtype)
        for i in range(n):
            tau = taus[i].expand(x.shape[0])
            clean_pred = predict_clean(x, tau)
            if on_step is not None:
                on_step(i + 1, clean_pred)
            if stop_after is not None and i + 1 == stop_after < n:
                return clean_pred
            x = x + (taus[i + 1] - taus[i]) * self.velocity(clean_pred, x, tau)
        return x

    def euler_velocity(self, velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor,
                       num_steps: int | None = None, tau0: float = 0.0) -> torch.Tensor:
        """The same integrator for a velocity field v(x, tau); the clean-prediction form is derived from it."""
        return self.euler(lambda x, tau: x + self.one_minus_tau(tau, x.ndim) * velocity(x, tau), x0, num_steps, tau0)

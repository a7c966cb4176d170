"""The WAM's convolutional VAE: one 64x64 view <-> an 8x8x4 latent grid (reconstruction + KL).

Images enter as floats in [-1, 1], channels first. Each stride-2 stage halves the grid; the encoder
returns the posterior mean and log-variance, and the WAM uses the mean as its deterministic encoding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c), c)


class ConvVAE(nn.Module):
    def __init__(self, channels: tuple[int, ...] = (32, 64, 64), latent_channels: int = 4):
        super().__init__()
        enc, c_in = [], 3
        for c in channels:  # each stage: stride-2 4x4 conv, norm, SiLU
            enc += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), _norm(c), nn.SiLU()]
            c_in = c
        enc += [nn.Conv2d(c_in, c_in, 3, padding=1), _norm(c_in), nn.SiLU(), nn.Conv2d(c_in, 2 * latent_channels, 1)]
        self.encoder = nn.Sequential(*enc)
        dec = [nn.Conv2d(latent_channels, c_in, 3, padding=1), _norm(c_in), nn.SiLU()]
        for c in reversed(channels[:-1]):
            dec += [nn.ConvTranspose2d(c_in, c, 4, stride=2, padding=1), _norm(c), nn.SiLU()]
            c_in = c
        dec += [nn.ConvTranspose2d(c_in, c_in, 4, stride=2, padding=1), nn.SiLU(), nn.Conv2d(c_in, 3, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, 3, H, W) in [-1, 1] -> mean, logvar (N, C, H/2^s, W/2^s)."""
        mu, logvar = self.encoder(x).chunk(2, dim=1)
        return mu, logvar.clamp(-20.0, 10.0)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (N, C, h, w) -> (N, 3, H, W), nominally in [-1, 1] (not clamped)."""
        return self.decoder(z)

    def loss(self, x: torch.Tensor, kl_weight: float, generator: torch.Generator | None = None
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Per-pixel MSE (on the [-1, 1] scale) + kl_weight * KL per latent element."""
        mu, logvar = self.encode(x)
        z = mu + (0.5 * logvar).exp() * torch.randn(mu.shape, generator=generator, device=mu.device)
        recon = F.mse_loss(self.decode(z), x)
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).mean()
        return recon + kl_weight * kl, {"recon": recon.item(), "kl": kl.item()}

"""Latent Steering (paper section 3.2): D = f_dyn(Z) + rho_fut ;  H̄ = H + CrossAttn(q=H, kv=D).

The residual keeps H's length and order, so the action head downstream is unchanged. With the pathway
off the module is absent and H̄ is H exactly. A dropped (or missing) prior is replaced by learned null
tokens, so training and inference see the same shapes.

The authors' release (SteeringConfig's `latent_proj="linear"`, `latent_positions=False`,
`latent_residual="post-norm"`, the `full@release` variant) fuses D as its VGGT-style fuser does:
D = W Z + rho_fut (one Linear, no positions) and H̄ = LN(H + CrossAttn(q=H, kv=D)), no norm on q or kv.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from worldpilot.model.layers import sinusoidal


class LatentSteering(nn.Module):
    def __init__(self, latent_dim: int, width: int, heads: int, proj: str = "mlp", positions: bool = True,
                 residual: str = "pre-norm"):
        super().__init__()
        if proj not in ("mlp", "linear") or residual not in ("pre-norm", "post-norm"):
            raise ValueError(f"LatentSteering: proj must be 'mlp' or 'linear' and residual 'pre-norm' or 'post-norm', "
                             f"found {proj!r} and {residual!r}")
        self.width, self.positions, self.post_norm = width, positions, residual == "post-norm"
        if proj == "mlp":
            self.f_dyn = nn.Sequential(nn.Linear(latent_dim, width), nn.GELU(), nn.Linear(width, width))
        else:
            self.f_dyn = nn.Sequential(nn.Linear(latent_dim, width))
        self.rho_fut = nn.Parameter(torch.zeros(1, 1, width))  # marks D as future-scene tokens
        self.null = nn.Parameter(torch.zeros(1, 1, width))  # stands in for a dropped prior
        self.norm_q = self.norm_kv = self.norm_out = None
        if self.post_norm:
            self.cross_attn = nn.MultiheadAttention(width, heads, batch_first=True)
            self.norm_out = nn.LayerNorm(width)
        else:
            self.norm_q = nn.LayerNorm(width)
            self.norm_kv = nn.LayerNorm(width)
            self.cross_attn = nn.MultiheadAttention(width, heads, batch_first=True)

    def dynamics_tokens(self, z: torch.Tensor) -> torch.Tensor:
        """Z (B, Nz, Cz) -> D (B, Nz, d). Fixed sinusoidal positions keep the latent grid's layout (unless
        `positions` is off: the release's two camera tokens carry none)."""
        d = self.f_dyn(z)
        if self.positions:
            d = d + sinusoidal(z.shape[1], self.width, z.device)
        return d + self.rho_fut

    def forward(self, h: torch.Tensor, d: torch.Tensor, drop: torch.Tensor | None = None,
                kv_mask: torch.Tensor | None = None) -> torch.Tensor:
        """h (B, L, d), d (B, Nz, d) already through f_dyn; drop (B,) bool replaces D by the null token;
        kv_mask (B, Nz) bool, True = valid. Returns H̄ (B, L, d)."""
        if drop is not None:
            d = torch.where(drop[:, None, None], self.null.expand_as(d), d)  # (B, Nz, d)
            if kv_mask is not None:
                kv_mask = kv_mask | drop[:, None]
        pad = None if kv_mask is None else ~kv_mask
        if self.post_norm:  # the release's fuser: H̄ = LN(H + CrossAttn(H, D))
            out, _ = self.cross_attn(h, d, d, key_padding_mask=pad, need_weights=False)  # (B, L, d)
            return self.norm_out(h + out)
        out, _ = self.cross_attn(self.norm_q(h), self.norm_kv(d), self.norm_kv(d), key_padding_mask=pad,
                                 need_weights=False)  # (B, L, d)
        return h + out

    def null_tokens(self, batch: int, n: int = 1) -> torch.Tensor:
        """D for a sample with no prior at all: (B, n, d) null tokens."""
        return self.null.expand(batch, n, self.width)

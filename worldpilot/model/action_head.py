"""The flow-matching DiT action head g_theta (paper section 3.4).

Self-attention over [u ; s ; Q ; X_tau] (state token, prior token(s), learned future queries, the noisy
chunk), cross-attention to H̄, adaLN-Zero conditioning on the flow time tau (DiT) and, with `cond_token`, on
the first token of H̄ as well. It predicts the clean
chunk Â from the X_tau positions; the prior tokens condition it through self-attention without being denoised.

HeadConfig.block_layout "alternating" is the authors' release's DiT-B layout instead (`AlternatingBlock`): one
attention per block, cross-attention to H̄ in even blocks and self-attention in odd ones.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from worldpilot.config import HeadConfig
from worldpilot.model.layers import (
    cross_attend,
    cross_kv,
    memo_of,
    modulate,
    replica_matches,
    sinusoidal,
    timestep_embedding,
    weights_key,
)


class TimeEmbedding(nn.Module):
    """tau in [0, 1] -> (B, d) through a sinusoidal code and an MLP."""

    def __init__(self, width: int, freq_dim: int = 128):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_embedding(tau, self.freq_dim))


class DiTBlock(nn.Module):
    """adaLN-Zero self-attention, cross-attention to the condition, and MLP."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(approximate="tanh"), nn.Linear(4 * width, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))

    def ada_terms(self, c):
        return self.ada(c).chunk(9, dim=-1)  # (B, d) each

    def forward(self, x, c, ctx, ctx_pad, terms=None, kv=None):
        """`terms`: `ada_terms(c)` when the caller has them; `kv`: `cross_kv(self.cross, ctx, ctx_pad)` (the
        cross-attention's keys and values, the same at every Euler step) -- both the same values as computed here."""
        s1, g1, b1, s2, g2, b2, s3, g3, b3 = self.ada_terms(c) if terms is None else terms
        h = modulate(self.norm1(x), s1, b1)
        x = x + g1.unsqueeze(1) * self.attn(h, h, h, need_weights=False)[0]
        h = modulate(self.norm2(x), s2, b2)
        if kv is None:
            cross = self.cross(h, ctx, ctx, key_padding_mask=ctx_pad, need_weights=False)[0]
        else:
            cross = cross_attend(self.cross, h, kv)
        x = x + g2.unsqueeze(1) * cross
        h = modulate(self.norm3(x), s3, b3)
        return x + g3.unsqueeze(1) * self.mlp(h)

    def cross_module(self):
        return self.cross


class AlternatingBlock(nn.Module):
    """One attention, then an MLP: cross-attention to the condition (`cross`) or self-attention, after an adaLN
    (shift, scale from c); the MLP after a plain LayerNorm; both residuals ungated (the release's DiT-B block,
    GR00T's BasicTransformerBlock with ada_norm)."""

    def __init__(self, width: int, heads: int, cross: bool):
        super().__init__()
        self.cross = cross
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(approximate="tanh"), nn.Linear(4 * width, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def ada_terms(self, c):
        return self.ada(c).chunk(2, dim=-1)  # (B, d) each

    def forward(self, x, c, ctx, ctx_pad, terms=None, kv=None):
        shift, scale = self.ada_terms(c) if terms is None else terms
        h = modulate(self.norm1(x), shift, scale)
        if self.cross and kv is not None:
            x = x + cross_attend(self.attn, h, kv)
        elif self.cross:
            x = x + self.attn(h, ctx, ctx, key_padding_mask=ctx_pad, need_weights=False)[0]
        else:
            x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))

    def cross_module(self):
        return self.attn if self.cross else None


class ActionHead(nn.Module):
    def __init__(self, cfg: HeadConfig, action_dim: int, horizon: int, state_dim: int, cond_width: int):
        super().__init__()
        d = cfg.width
        self.cfg, self.horizon = cfg, horizon
        self.use_state = cfg.use_state and state_dim > 0
        self.state_proj = nn.Linear(state_dim, d) if self.use_state else None
        self.state_null = nn.Parameter(torch.zeros(1, d)) if self.use_state else None  # a dropped state token
        self.queries = nn.Parameter(torch.zeros(1, cfg.num_queries, d))
        self.action_in = nn.Linear(action_dim, d)
        self.register_buffer("action_pos", sinusoidal(horizon, d), persistent=False)
        self.ctx_proj = nn.Linear(cond_width, d) if cond_width != d else nn.Identity()
        self.time = TimeEmbedding(d)
        self.cond_proj = nn.Linear(cond_width, d) if cfg.cond_token else None
        if cfg.block_layout == "alternating":
            self.blocks = nn.ModuleList(AlternatingBlock(d, cfg.heads, cross=i % 2 == 0) for i in range(cfg.depth))
        else:
            self.blocks = nn.ModuleList(DiTBlock(d, cfg.heads) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.out = nn.Linear(d, action_dim)
        # the inference fast path's memo: the flow-time terms by flow time (layers.enable_fast_inference; None: off)
        self.inference_cache = None

    def prefix(self, state: torch.Tensor | None, prior_tokens: torch.Tensor | None, batch: int,
               drop_state: torch.Tensor | None = None) -> torch.Tensor:
        """[u ; s ; Q] (B, P, d): built once per decision step, reused at every Euler step.

        drop_state (B,) bool, training only: those samples get the learned null instead of u, so the head cannot
        lean on proprioception alone (it is one hop from the output; the image is many).
        """
        parts = []
        if self.use_state:
            u = self.state_proj(state)  # (B, d)
            if drop_state is not None:
                u = torch.where(drop_state[:, None], self.state_null.to(u.dtype).expand_as(u), u)
            parts.append(u.unsqueeze(1))  # (B, 1, d) u
        if prior_tokens is not None:
            parts.append(prior_tokens)  # (B, 1 or K, d) s
        parts.append(self.queries.expand(batch, -1, -1))  # (B, Nq, d) Q
        return torch.cat(parts, dim=1)

    def forward(self, x_tau: torch.Tensor, tau: torch.Tensor, prefix: torch.Tensor, ctx: torch.Tensor,
                ctx_mask: torch.Tensor, steps: dict | None = None) -> torch.Tensor:
        """x_tau (B, K, A), tau (B,), prefix (B, P, d), ctx H̄ (B, L, dc), ctx_mask (B, L) -> Â (B, K, A).
        `steps`: `step_context(...)`, what every Euler step of one sampling shares (the same values; None: computed
        here, as in training)."""
        x = self.action_in(x_tau) + self.action_pos  # (B, K, d)
        h = torch.cat([prefix, x], dim=1)  # (B, P + K, d)
        if self.cond_proj is not None:
            c = self.time(tau)  # (B, d)
            c = c + self.cond_proj(ctx[:, 0])  # the first token of H̄ (tiny: the geometry token)
            terms, final = [None] * len(self.blocks), None
        else:
            c, terms, final = self._time_terms(tau)
        if steps is None:
            ctx, pad, kvs = self.ctx_proj(ctx), ~ctx_mask, [None] * len(self.blocks)  # (B, L, d)
        else:
            ctx, pad, kvs = steps["ctx"], steps["pad"], steps["kv"]
        for block, t, kv in zip(self.blocks, terms, kvs):
            h = block(h, c, ctx, pad, t, kv)
        shift, scale = self.final_ada(c).chunk(2, dim=-1) if final is None else final
        h = modulate(self.final_norm(h[:, -self.horizon:]), shift, scale)  # only the chunk positions
        return self.out(h)  # (B, K, A) clean action chunk

    def _time_terms(self, tau: torch.Tensor):
        """(c, each block's adaLN terms, the final layer's) of the flow times `tau`; with the inference cache on,
        remembered by the times' values (every decision integrates over the same ones) and the weights."""
        memo = memo_of(self)
        if memo is None:
            return self.time(tau), [None] * len(self.blocks), None

        def make():
            c = self.time(tau)
            return c, [b.ada_terms(c) for b in self.blocks], self.final_ada(c).chunk(2, dim=-1)

        key = ("time", tuple(tau.tolist()), tau.dtype, str(tau.device),
               weights_key(self.time, self.final_ada, *(b.ada for b in self.blocks)))
        return memo.get(key, make)

    def step_context(self, ctx: torch.Tensor, ctx_mask: torch.Tensor, x_tau: torch.Tensor,
                     prefix: torch.Tensor) -> dict | None:
        """What every Euler step of one sampling shares (gradients off): H̄ projected, its padding mask and each
        cross-attention's keys and values; None where the head's cross-attention cannot be replicated here, or the
        replica does not give the module's output bit for bit on this torch (checked once per shape)."""
        if torch.is_grad_enabled() or self.cond_proj is not None:
            return None
        ctx = self.ctx_proj(ctx)
        pad = ~ctx_mask
        kvs = []
        for block in self.blocks:
            attn = block.cross_module()
            kv = None if attn is None else cross_kv(attn, ctx, pad)
            if attn is not None and kv is None:
                return None
            kvs.append(kv)
        probe = next(((b.cross_module(), kv) for b, kv in zip(self.blocks, kvs) if kv is not None), None)
        if probe is not None and not replica_matches(probe[0], prefix.shape[1] + x_tau.shape[1], ctx, pad, probe[1]):
            return None
        return {"ctx": ctx, "pad": pad, "kv": kvs}

"""The WAM's latent DiT: jointly denoises the future-scene latent and the action trajectory.

One bidirectional transformer over the token sequence

    [ text ; state ; (X_tau^Z | Z_now) (Nz) ; X_tau^A (Tw) ]

where each future-latent token carries its noisy value and, concatenated channel-wise, the current
latent of the same view and patch (the "concat" conditioning of video diffusion models; half the
sequence of separate Z_now tokens, which matters on a CPU). adaLN-Zero modulation by the flow time tau and the pooled instruction (DiT). It returns clean
predictions (docs/design.md §2): the future latent as Z_now + a predicted change (so an untrained
model starts at the copy-current baseline), the trajectory in normalized action units. Without the
action tokens (action-free WAM, or the action-free pretraining phase) the sequence simply ends at X_tau^Z.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from worldpilot.model.layers import modulate, timestep_embedding
from worldpilot.wam.config import WamConfig


class Attention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (B, h, n, dh)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, h, n, dh)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class DiTBlock(nn.Module):
    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(c).chunk(6, dim=-1)  # each (B, d)
        x = x + gate1.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift1, scale1))
        return x + gate2.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift2, scale2))


class FinalLayer(nn.Module):
    def __init__(self, width: int, out: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.out = nn.Linear(width, out)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.ada(c).chunk(2, dim=-1)
        return self.out(modulate(self.norm(x), shift, scale))


class LatentDiT(nn.Module):
    TEXT, STATE, FUTURE, ACTION = range(4)  # token-type ids

    def __init__(self, cfg: WamConfig):
        super().__init__()
        d, nz, cz = cfg.width, cfg.num_tokens, cfg.token_dim
        self.cfg = cfg
        self.text_embed = nn.EmbeddingBag(cfg.text_vocab, d, mode="mean", padding_idx=0)  # bag of words
        self.state_in = nn.Linear(cfg.state_dim, d) if cfg.state_dim else None
        self.null_state = nn.Parameter(torch.zeros(d))  # stands in for a missing state
        self.future_in = nn.Linear(2 * cz, d)  # [X_tau^Z, Z_now] per token
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.pos_z = nn.Parameter(torch.zeros(nz, d))  # view x patch position
        self.pos_a = nn.Parameter(torch.zeros(cfg.traj_len, d))
        self.type_embed = nn.Parameter(torch.zeros(4, d))
        self.t_embed = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.final_z = FinalLayer(d, cz)
        self.final_a = FinalLayer(d, cfg.action_dim)
        self.initialize_weights()

    def initialize_weights(self):
        # 1. Xavier for every linear layer, zero bias (DiT)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        # 2. small random position / type embeddings and word vectors
        for p in (self.pos_z, self.pos_a, self.type_embed):
            nn.init.normal_(p, std=0.02)
        nn.init.normal_(self.text_embed.weight, std=0.02)
        with torch.no_grad():
            self.text_embed.weight[0].zero_()
        # 3. adaLN-Zero: every block starts as the identity
        for block in self.blocks:
            nn.init.zeros_(block.ada[-1].weight)
            nn.init.zeros_(block.ada[-1].bias)
        # 4. zero outputs: the future latent starts at Z_now (copy baseline), the trajectory at the mean action
        for final in (self.final_z, self.final_a):
            for lin in (final.ada[-1], final.out):
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)

    def forward(self, z_now: torch.Tensor, text_ids: torch.Tensor, state: torch.Tensor | None, x_z: torch.Tensor,
                tau: torch.Tensor, x_a: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """z_now, x_z (B, Nz, Cz); text_ids (B, Lt) long, 0 = pad; state (B, S) normalized or None;
        tau (B,); x_a (B, Tw, Aw) normalized or None. Returns (future latent (B, Nz, Cz), trajectory or None)."""
        b, nz = z_now.shape[:2]
        te = self.type_embed
        text = self.text_embed(text_ids)  # (B, d), mean over the words
        if state is None or self.state_in is None:
            s = self.null_state.expand(b, -1)  # (B, d)
        else:
            s = self.state_in(state)  # (B, d)
        tokens = [
            (text + te[self.TEXT]).unsqueeze(1),  # (B, 1, d)
            (s + te[self.STATE]).unsqueeze(1),  # (B, 1, d)
            self.future_in(torch.cat([x_z, z_now], dim=-1)) + self.pos_z + te[self.FUTURE],  # (B, Nz, d)
        ]
        if x_a is not None:
            tokens.append(self.action_in(x_a) + self.pos_a[: x_a.shape[1]] + te[self.ACTION])  # (B, Tw, d)
        x = torch.cat(tokens, dim=1)  # (B, 2 + Nz [+ Tw], d)
        c = self.t_embed(timestep_embedding(tau, x.shape[-1])) + text  # (B, d)
        for block in self.blocks:
            x = block(x, c)
        z_pred = z_now + self.final_z(x[:, 2:2 + nz], c)  # (B, Nz, Cz)
        a_pred = None if x_a is None else self.final_a(x[:, 2 + nz:], c)  # (B, Tw, Aw)
        return z_pred, a_pred

"""VLA backbones: `encode(obs) -> (H (B, L, d), mask (B, L) bool)`.

`tiny` is sized for 2 CPU cores: a FiLM-conditioned CoordConv CNN over each camera view (the instruction
shapes the image features from the first stage, since a policy that joins the task code late ignores it),
a hashed-word text encoder, and a fusion transformer with joint attention over image and text tokens.
`hf` wraps a transformers VLM (Qwen3-VL first) loaded from a local directory: see hf_backbone.py.
"""

from __future__ import annotations

import math
import re
import zlib

import torch
import torch.nn as nn
import torch.nn.functional as F

from worldpilot.config import BackboneConfig
from worldpilot.types import Observation

_WORD = re.compile(r"[a-z0-9]+")


def hash_tokens(texts: list[str], vocab: int, max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Words -> stable hashed ids in [1, vocab) (0 = padding); returns ids (B, T) and mask (B, T)."""
    ids = torch.zeros(len(texts), max_len, dtype=torch.long)
    for b, text in enumerate(texts):
        words = _WORD.findall(text.lower())[:max_len]
        for t, w in enumerate(words):
            ids[b, t] = 1 + zlib.crc32(w.encode()) % (vocab - 1)
    return ids, ids != 0


def sinusoidal(n: int, dim: int, device=None) -> torch.Tensor:
    """Fixed 1-D sinusoidal positions (n, dim)."""
    pos = torch.arange(n, device=device, dtype=torch.float32)[:, None]
    freq = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, device=device, dtype=torch.float32) / dim)
    out = torch.zeros(n, dim, device=device)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return out


class FiLMConvBlock(nn.Module):
    """3x3 stride-2 conv -> GroupNorm -> FiLM(instruction) -> SiLU."""

    def __init__(self, c_in: int, c_out: int, cond: int):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1)
        self.norm = nn.GroupNorm(8, c_out)
        self.film = nn.Linear(cond, 2 * c_out)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(c)[:, :, None, None].chunk(2, dim=1)  # (B, C, 1, 1) each
        return F.silu(self.norm(self.conv(x)) * (1 + gamma) + beta)


class TinyBackbone(nn.Module):
    """FiLM CNN per view + hashed-word text encoder + fusion transformer over [image tokens ; text tokens]."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        d = self.width = cfg.width
        self.word_emb = nn.Embedding(cfg.text_vocab, d, padding_idx=0)
        self.text_layer = nn.TransformerEncoderLayer(d, cfg.heads, 2 * d, dropout=0.0, batch_first=True,
                                                     norm_first=True)
        stages = int(math.log2(cfg.patch))
        chans = [5] + [min(d, 32 * 2**i) for i in range(stages - 1)] + [d]  # RGB + (x, y) coordinates
        self.stages = nn.ModuleList(FiLMConvBlock(chans[i], chans[i + 1], d) for i in range(stages))
        side = cfg.image_size // cfg.patch
        # learned and small: fixed unit-amplitude positions drowned the image content, and the policy ignored it
        self.img_pos = nn.Parameter(torch.zeros(side * side, d))
        self.img_proj = nn.Linear(d, d)
        self.view_emb = nn.Parameter(torch.zeros(cfg.num_views, d))
        self.text_type = nn.Parameter(torch.zeros(d))
        self.fusion = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, cfg.heads, 4 * d, dropout=0.0, batch_first=True, norm_first=True),
            cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        nn.init.normal_(self.view_emb, std=0.02)
        nn.init.normal_(self.img_pos, std=0.02)
        nn.init.normal_(self.text_type, std=0.02)

    def encode_text(self, instruction: list[str], device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ids, mask = hash_tokens(instruction, self.cfg.text_vocab, self.cfg.text_len)
        ids, mask = ids.to(device), mask.to(device)
        mask[:, 0] |= ~mask.any(1)  # an empty instruction keeps one (padding) token so attention is defined
        t = self.word_emb(ids) + sinusoidal(ids.shape[1], self.width, device)  # (B, T, d)
        t = self.text_layer(t, src_key_padding_mask=~mask)  # (B, T, d)
        m = mask.unsqueeze(-1).float()
        pooled = (t * m).sum(1) / m.sum(1).clamp_min(1.0)  # (B, d) the FiLM condition
        return t, mask, pooled

    def encode_images(self, images: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """images (B, V, H, W, 3) uint8, cond (B, d) -> image tokens (B, V * N, d)."""
        b, v = images.shape[:2]
        if v > self.cfg.num_views:
            raise ValueError(f"images: the backbone was built for {self.cfg.num_views} views, found {v}")
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1.0  # (B*V, 3, H, W)
        n, _, hh, ww = x.shape
        ys = torch.linspace(-1, 1, hh, device=x.device).view(1, 1, hh, 1).expand(n, 1, hh, ww)
        xs = torch.linspace(-1, 1, ww, device=x.device).view(1, 1, 1, ww).expand(n, 1, hh, ww)
        x = torch.cat([x, xs, ys], dim=1)  # CoordConv: where an object is, made explicit  (B*V, 5, H, W)
        c = cond.repeat_interleave(v, dim=0)  # (B*V, d)
        for stage in self.stages:
            x = stage(x, c)
        x = self.img_proj(x.flatten(2).transpose(1, 2))  # (B*V, N, d)
        if x.shape[1] != self.img_pos.shape[0]:
            raise ValueError(f"images: expected {self.cfg.image_size}x{self.cfg.image_size} frames "
                             f"(BackboneConfig.image_size), found {tuple(images.shape[2:4])}")
        x = x + self.img_pos
        x = x.view(b, v, -1, self.width) + self.view_emb[:v, None, :]  # (B, V, N, d)
        return x.flatten(1, 2)  # (B, V*N, d)

    def encode(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        text, text_mask, pooled = self.encode_text(obs.instruction, obs.images.device)  # (B, T, d)
        img = self.encode_images(obs.images, pooled)  # (B, V*N, d)
        h = torch.cat([img, text + self.text_type], dim=1)  # (B, L, d)
        mask = torch.cat([torch.ones(img.shape[:2], dtype=torch.bool, device=img.device), text_mask], dim=1)
        h = self.norm(self.fusion(h, src_key_padding_mask=~mask))  # (B, L, d)
        return h, mask


def build_backbone(cfg: BackboneConfig) -> nn.Module:
    if cfg.kind == "tiny":
        bb = TinyBackbone(cfg)
    else:
        from worldpilot.model.hf_backbone import HFBackbone  # transformers is imported only when asked for

        bb = HFBackbone(cfg)
    if cfg.freeze:
        bb.requires_grad_(False)
    return bb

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
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from worldpilot.config import BackboneConfig
from worldpilot.model.layers import add_nearest, memo_of, weights_key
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


FILM_RANGE = 0.9  # |(1 + gamma) - 1| < FILM_RANGE: FiLM can re-weight a channel but never switch the image off


class FiLMConvBlock(nn.Module):
    """conv -> GroupNorm -> bounded FiLM(instruction) -> SiLU.

    Scale 1 + FILM_RANGE * tanh(gamma) in (0.1, 1.9) and shift tanh(beta) in (-1, 1): with an unbounded 1 + gamma
    training can drive the scale to 0, and with an unbounded shift it can push SiLU into its flat negative tail;
    either makes the image features a function of the instruction alone.
    """

    def __init__(self, c_in: int, c_out: int, cond: int, kernel: int = 3, stride: int = 2):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=(kernel - 1) // 2 if kernel % 2 else 1)
        self.norm = nn.GroupNorm(8, c_out)
        self.film = nn.Linear(cond, 2 * c_out)

    def film_scale(self, c: torch.Tensor) -> torch.Tensor:
        """(B, C) the multiplicative FiLM factor per channel (for probes)."""
        return 1 + FILM_RANGE * torch.tanh(self.film(c)[:, : self.conv.out_channels])

    def film_terms(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(scale, shift) (B, C, 1, 1) of the condition c: what `forward` multiplies and adds."""
        gamma, beta = self.film(c)[:, :, None, None].chunk(2, dim=1)  # (B, C, 1, 1) each
        return 1 + FILM_RANGE * torch.tanh(gamma), torch.tanh(beta)

    def forward(self, x: torch.Tensor, c: torch.Tensor, terms: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> torch.Tensor:
        """`terms`: `film_terms(c)`, when the caller has them (the same values)."""
        scale, shift = self.film_terms(c) if terms is None else terms
        return F.silu(self.norm(self.conv(x)) * scale + shift)


@dataclass
class EncoderOutput:
    """What the grounded image-language encoder returns (and what the training feature cache stores).

    features: (B, V, C, G, G) instruction-conditioned image features on a G x G grid per view
    ground:   (B, V, 2, G*G + 1) logits over the grid cells for (target, goal), last entry = "not in view"
    geometry: (B, 14) target and goal offsets from the fingertips (dm), the target's grasp yaw (sin 4θ, cos 4θ), and
              target and goal positions in the world frame (dm); see `sim.grounding.geometry`
    text:     (B, T, dt) instruction token states;  text_mask (B, T) bool
    keypoints: (B, V, 2, 3) where the fine map puts (target, goal) per view: [x, y in [-1, 1], p(in view)]
    fine:     (B, V, 2, F*F + 1) logits of the fine map (F = image_size / 2), or None; not cached (only the
              pretraining loss reads it, the policy reads `keypoints`)
    """

    features: torch.Tensor
    ground: torch.Tensor
    geometry: torch.Tensor
    text: torch.Tensor
    text_mask: torch.Tensor
    keypoints: torch.Tensor
    fine: torch.Tensor | None = None

    def to(self, device=None, dtype=None) -> EncoderOutput:
        """Move to `device`; `dtype` (e.g. float16 for the cache) applies to the float fields, not the mask."""
        return EncoderOutput(*(getattr(self, k).to(device=device, dtype=dtype if k != "text_mask" else None)
                               for k in FIELDS_ENC))

    @staticmethod
    def cat(parts: list[EncoderOutput]) -> EncoderOutput:
        return EncoderOutput(*(torch.cat([getattr(p, k) for p in parts]) for k in FIELDS_ENC))

    def index(self, idx) -> EncoderOutput:
        return EncoderOutput(*(getattr(self, k)[idx] for k in FIELDS_ENC))


FIELDS_ENC = ("features", "ground", "geometry", "text", "text_mask", "keypoints")
GEOMETRY_DIM = 14  # = sim.grounding.GEOMETRY_DIM


def cell_views(features: torch.Tensor, ground: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """features (B, V, C, G, G), ground logits (B, V, 2, N + 1) -> per-cell features (B, V, N, C) and the target /
    goal probability of every cell (B, V, 2, N) (the "not in view" share left out)."""
    return features.float().flatten(3).transpose(2, 3), torch.softmax(ground.float(), dim=-1)[..., :-1]


def soft_argmax(weights: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """weights (..., N) >= 0 over N cells, xy (N, 2) cell centres -> (..., 3) = [x, y, total weight]: the weighted
    mean cell centre (a probability's soft arg-max, a pixel count's centroid), precise to a fraction of a cell."""
    mass = weights.sum(-1, keepdim=True)
    return torch.cat([(weights / mass.clamp_min(1e-6)) @ xy, mass], dim=-1)


def keypoints(logits: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """logits (..., N + 1) over N cells + "not in view" -> (..., 3) = [x, y, p(in view)]."""
    return soft_argmax(torch.softmax(logits.float(), dim=-1)[..., :-1], xy)


def ground_summary(feats: torch.Tensor, cells: torch.Tensor, cell_xy: torch.Tensor) -> torch.Tensor:
    """Where the encoder puts target and goal, per view: (B, V, 2, 3 + C) = [x, y, p(in view), features there].

    feats (B, V, N, C) and cells (B, V, 2, N) from `cell_views`, cell_xy (N, 2) cell centres in [-1, 1].
    """
    where = cells / cells.sum(-1, keepdim=True).clamp_min(1e-6)
    return torch.cat([soft_argmax(cells, cell_xy), where @ feats], dim=-1)


class GroundedEncoder(nn.Module):
    """Per-view FiLM CoordConv CNN + hashed-word text encoder, with a grounding head.

    The grounding head scores every grid cell of every view as the named target and as the goal; it is what
    `worldpilot pretrain-encoder` trains on a large set of labelled scenes (the embedded analogue of a
    pretrained VLM). Its probabilities also feed the policy as two extra channels per image token.
    """

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        dt = self.text_width = cfg.text_width
        self.word_emb = nn.Embedding(cfg.text_vocab, dt, padding_idx=0)
        self.text_pos = nn.Parameter(torch.zeros(cfg.text_len, dt))
        self.text_layer = nn.TransformerEncoderLayer(dt, 4, 2 * dt, dropout=0.0, batch_first=True, norm_first=True)
        c = [5, *cfg.channels]  # RGB + (x, y) coordinates (CoordConv: where an object is, made explicit)
        stages = int(math.log2(cfg.patch))
        if stages != len(cfg.channels):
            raise ValueError(f"BackboneConfig.channels: expected {stages} stages for patch {cfg.patch}, found "
                             f"{len(cfg.channels)}")

        def cnn() -> nn.ModuleList:
            blocks = [FiLMConvBlock(c[0], c[1], dt, kernel=4)]  # 4x4 stride 2: a cheap first stage
            blocks += [FiLMConvBlock(c[i], c[i + 1], dt) for i in range(1, stages)]
            blocks.append(FiLMConvBlock(c[-1], c[-1], dt, stride=1))  # mixes neighbouring cells at full grid
            return nn.ModuleList(blocks)

        self.cnns = nn.ModuleList(cnn() for _ in range(cfg.num_views))
        self.ground_heads = nn.ModuleList(nn.Conv2d(c[-1], 2, 1) for _ in range(cfg.num_views))
        self.not_in_view = nn.Linear(dt, 2 * cfg.num_views)
        self.grid = g = cfg.image_size // cfg.patch
        self.out_channels = c[-1]
        lin = torch.linspace(-1, 1, g)
        self.register_buffer("cell_xy", torch.stack([lin.repeat(g), lin.repeat_interleave(g)], -1), persistent=False)
        # the fine map: coarse-to-fine target / goal logits at the first stage's resolution (F = image_size / 2), from
        # every stage's features brought up to F x F; its soft arg-max (`keypoints`) is where the object is to a
        # fraction of a pixel, which an 8 x 8 grid cannot say (a cell is ~8 cm of table in the agent view)
        self.fine_grid = f = cfg.image_size // 2
        # a 1x1 projection of each level at its own resolution, then nearest up-sampling and a sum (the same as
        # projecting the up-sampled concatenation, at a fraction of the cost), SiLU, 3x3 conv -> 2 logits. ~40 % more
        # per encoder training step; a linear read-out (2 logits per level, no hidden layer) was less precise
        self.fine_proj = nn.ModuleList(nn.ModuleList(nn.Conv2d(ch, 16, 1, bias=j == 0) for j, ch in
                                                     enumerate([*c[1:1 + stages], c[-1]]))
                                       for _ in range(cfg.num_views))
        self.fine_heads = nn.ModuleList(nn.Conv2d(16, 2, 3, padding=1) for _ in range(cfg.num_views))
        lin = torch.linspace(-1, 1, f)
        self.register_buffer("fine_xy", torch.stack([lin.repeat(f), lin.repeat_interleave(f)], -1), persistent=False)
        # where exactly, relative to the hand: a small conv over each view's features and target/goal scores keeps
        # the layout (a soft arg-max over 8 x 8 cells alone was 3.5 cm off), then an MLP over both views + text
        self.geometry_convs = nn.ModuleList(nn.Conv2d(c[-1] + 2, 32, 3, padding=1) for _ in range(cfg.num_views))
        # with `hand_state_dim`, both heads also read the raw proprio state, standardized by statistics of the
        # pretraining set (buffers, saved with the weights): the wrist camera rides on the hand, so where an object
        # shows in the wrist view says where it is only together with the hand's pose (measured offline on the demo's
        # encoder: keypoints + state put the target 0.75 cm off, 0.86 cm from the hand; keypoints alone 1.1 / 3.7 cm)
        hs = self.hand_dim = cfg.hand_state_dim
        if hs:
            self.register_buffer("hand_mean", torch.zeros(hs))
            self.register_buffer("hand_std", torch.ones(hs))
        self.geometry_head = nn.Sequential(nn.Linear(cfg.num_views * (32 * g * g + 2 * (6 + c[-1])) + dt + hs, 256),
                                           nn.SiLU(), nn.Linear(256, 256), nn.SiLU(), nn.Linear(256, GEOMETRY_DIM))
        # ... plus a short path from the keypoints alone: a position is a smooth function of where the object is in
        # the fixed agent view (and, close up, in the wrist view), which the wide head above does not find in
        # 2,500 steps among its 8k inputs (measured: the fine keypoints 0.2 px right, its positions still ~2 cm off)
        self.keypoint_head = nn.Sequential(nn.Linear(cfg.num_views * 2 * 3 + dt + hs, 256), nn.SiLU(), nn.Linear(256, 256),
                                           nn.SiLU(), nn.Linear(256, GEOMETRY_DIM))
        nn.init.normal_(self.text_pos, std=0.02)
        # the inference fast path's memo (layers.enable_fast_inference; None: off, as in training)
        self.inference_cache = None

    def condition(self, instruction: list[str], device, views: int):
        """What the instruction alone decides: (text (B, T, dt), mask (B, T), pooled (B, dt), "not in view" logits
        (B, V, 2, 1), the FiLM terms of every stage of the first `views` views); on the inference fast path
        remembered by the batch's instructions (constant within an episode) and the weights."""
        def make():
            text, mask, pooled = self.encode_text(instruction, device)
            not_in_view = self.not_in_view(pooled).view(len(instruction), -1, 2, 1)  # (B, V, 2, 1)
            films = [[stage.film_terms(pooled) for stage in self.cnns[i]] for i in range(views)]
            return text, mask, pooled, not_in_view, films

        memo = memo_of(self)
        if memo is None:
            return make()
        key = ("condition", tuple(instruction), str(device), views,
               weights_key(self.word_emb, self.text_layer, self.not_in_view, *(
                   stage.film for cnn in self.cnns[:views] for stage in cnn)), self.text_pos._version,
               self.text_pos.data_ptr())
        return memo.get(key, make)

    def encode_text(self, instruction: list[str], device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ids, mask = hash_tokens(instruction, self.cfg.text_vocab, self.cfg.text_len)
        ids, mask = ids.to(device), mask.to(device)
        mask[:, 0] |= ~mask.any(1)  # an empty instruction keeps one (padding) token so attention is defined
        t = self.text_layer(self.word_emb(ids) + self.text_pos, src_key_padding_mask=~mask)  # (B, T, dt)
        m = mask.unsqueeze(-1).float()
        pooled = (t * m).sum(1) / m.sum(1).clamp_min(1.0)  # (B, dt) the FiLM condition
        return t, mask, pooled

    def _hand(self, images: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor:
        """The inputs checked against what the encoder was built for, and the normalized hand state (B, hand_dim)
        (B, 0 when it reads none)."""
        b, v, hh, ww = images.shape[:4]
        hand = images.new_zeros(b, 0, dtype=torch.float32)
        if self.hand_dim:
            if proprio is None or proprio.ndim != 2 or proprio.shape != (b, self.hand_dim):
                found = None if proprio is None else tuple(proprio.shape)
                raise ValueError(f"proprio: the grounded encoder was pretrained to read the hand's pose and needs the "
                                 f"raw proprio state of shape ({b}, {self.hand_dim}) (Observation.proprio), found {found}")
            hand = (proprio.float() - self.hand_mean) / self.hand_std
        if v > self.cfg.num_views:
            raise ValueError(f"images: the backbone was built for {self.cfg.num_views} views, found {v}")
        if (hh, ww) != (self.cfg.image_size, self.cfg.image_size):
            raise ValueError(f"images: expected {self.cfg.image_size}x{self.cfg.image_size} frames "
                             f"(BackboneConfig.image_size), found {hh}x{ww}")
        return hand

    def _fine_logit(self, i: int, levels: list[torch.Tensor], coarse: torch.Tensor, fast: bool) -> torch.Tensor:
        """View i's fine-map logits (B, 2, F, F): every CNN level projected and summed at the fine resolution, through
        the fine head, plus the coarse logits; on the fast path each coarse level is added onto the fine cells it
        covers (add_nearest), the same sums without up-sampling first."""
        f = self.fine_grid
        if not fast:
            up = sum(F.interpolate(proj(t), size=(f, f), mode="nearest") if t.shape[-1] != f else proj(t)
                     for proj, t in zip(self.fine_proj[i], levels))  # (B, 16, F, F)
            return self.fine_heads[i](F.silu(up)) + F.interpolate(coarse, size=(f, f), mode="nearest")
        up = 0
        for proj, t in zip(self.fine_proj[i], levels):
            up = add_nearest(up, proj(t), f)  # (B, 16, F, F)
        return add_nearest(self.fine_heads[i](F.silu(up)), coarse, f)

    def forward(self, images: torch.Tensor, instruction: list[str], proprio: torch.Tensor | None = None
                ) -> EncoderOutput:
        """images (B, V, H, W, 3) uint8 (+ the raw proprio state (B, hand_state_dim) if built for it) -> EncoderOutput."""
        b, v, hh, ww = images.shape[:4]
        hand = self._hand(images, proprio)
        # the inference fast path (`Policy`: layers.enable_fast_inference, gradients off): the instruction's part
        # remembered by the batch's instructions, the fine map's coarse levels added without up-sampling them first;
        # the same values either way
        fast = memo_of(self) is not None
        text, mask, pooled, not_in_view, films = self.condition(instruction, images.device, v)
        x = images.permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0  # (B, V, 3, H, W)
        ys = torch.linspace(-1, 1, hh, device=x.device).view(1, 1, hh, 1).expand(b, 1, hh, ww)
        xs = torch.linspace(-1, 1, ww, device=x.device).view(1, 1, 1, ww).expand(b, 1, hh, ww)
        feats, ground, fine = [], [], []
        f = self.fine_grid
        for i in range(v):
            h = torch.cat([x[:, i], xs, ys], dim=1)  # (B, 5, H, W)
            levels = []
            for j, stage in enumerate(self.cnns[i]):
                h = stage(h, pooled, films[i][j])
                levels.append(h)
            feats.append(h)  # (B, C, G, G)
            coarse = self.ground_heads[i](h)  # (B, 2, G, G)
            ground.append(torch.cat([coarse.flatten(2), not_in_view[:, i]], dim=-1))  # (B, 2, G*G+1)
            logit = self._fine_logit(i, levels, coarse, fast)  # (B, 2, F, F)
            # a coarse cell is (F / G)^2 fine cells: the same "not in view" odds need its log added
            fine.append(torch.cat([logit.flatten(2), not_in_view[:, i] + 2 * math.log(f / self.grid)], dim=-1))  # (B, 2, F*F + 1)
        feats, ground = torch.stack(feats, 1), torch.stack(ground, 1)  # (B, V, C, G, G), (B, V, 2, N + 1)
        fine = torch.stack(fine, 1)  # (B, V, 2, F*F + 1)
        kp = keypoints(fine, self.fine_xy)  # (B, V, 2, 3)
        summary = torch.cat([ground_summary(*cell_views(feats, ground), self.cell_xy), kp], -1)  # (B, V, 2, 6 + C)
        g = self.grid
        maps = [F.silu(self.geometry_convs[i](torch.cat([feats[:, i], ground[:, i, :, :-1].view(b, 2, g, g)], 1)))
                .flatten(1) for i in range(v)]  # V x (B, 32 * G * G)
        parts = [torch.cat(maps, 1), summary.flatten(1)]
        kp_flat = kp.flatten(1)
        if v < self.cfg.num_views:  # fewer views than built for: the missing ones read as zeros
            missing = self.cfg.num_views - v
            parts += [summary.new_zeros(b, missing * 32 * g * g), summary.new_zeros(b, missing * summary[0, 0].numel())]
            kp_flat = torch.cat([kp_flat, kp.new_zeros(b, missing * 2 * 3)], 1)
        geometry = (self.geometry_head(torch.cat([*parts, pooled, hand], dim=-1))
                    + self.keypoint_head(torch.cat([kp_flat, pooled, hand], dim=-1)))  # (B, 14)
        return EncoderOutput(feats, ground, geometry, text, mask, kp, fine)

    def film_scales(self, instruction: list[str]) -> list[torch.Tensor]:
        """Per stage (view 0), the FiLM factors 1 + 0.9 tanh(gamma), (B, C): printed by the image probe."""
        _, _, pooled = self.encode_text(instruction, self.word_emb.weight.device)
        return [stage.film_scale(pooled) for stage in self.cnns[0]]


class TinyBackbone(nn.Module):
    """GroundedEncoder -> a few tokens per view -> fusion with the instruction tokens -> H.

    One *geometry token* (the encoder's estimate of the target's and goal's offsets from the hand and the grasp
    yaw); per view, two *grounding tokens* (where the encoder puts the target and the goal: the expected cell
    coordinates, the in-view probability and the features averaged under that distribution) and `pool_tokens`
    attention-pooled summaries of all cells. Few tokens keep a training step cheap on a CPU (H is ~30 tokens,
    not 2 x 64 cells), while the grounding tokens hand the head the positions it must reach.
    """

    def __init__(self, cfg: BackboneConfig, state_dim: int = 0):
        super().__init__()
        self.cfg = cfg
        d = self.width = cfg.width
        self.encoder = GroundedEncoder(cfg)
        g, c = self.encoder.grid, self.encoder.out_channels
        # the geometry token: the encoder's positions and offsets, with the (normalized) proprio state beside them,
        # so that "target - hand" is one linear map away (the state is an affine image of the hand's position)
        self.state_dim = state_dim
        self.geometry_proj = nn.Sequential(nn.Linear(GEOMETRY_DIM + state_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.ground_proj = nn.Linear(c + 6, d)  # [x, y, p(in view), features under the distribution, fine x, y, p]
        self.ground_type = nn.Parameter(torch.zeros(cfg.num_views, 2, d))  # (view, target|goal)
        self.cell_proj = nn.Linear(c + 2, d)  # cell features + (target, goal) probabilities
        self.cell_pos = nn.Parameter(torch.zeros(cfg.num_views, g * g, d))
        self.pool_queries = nn.Parameter(torch.zeros(cfg.num_views, cfg.pool_tokens, d))
        self.text_proj = nn.Linear(cfg.text_width, d)
        self.text_type = nn.Parameter(torch.zeros(d))
        self.fusion = None  # depth 0: the head's cross-attention is the only fusion (cheapest)
        if cfg.depth:
            self.fusion = nn.TransformerEncoder(
                nn.TransformerEncoderLayer(d, cfg.heads, 2 * d, dropout=0.0, batch_first=True, norm_first=True),
                cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        for p in (self.ground_type, self.cell_pos, self.pool_queries, self.text_type):
            nn.init.normal_(p, std=0.02)
        if cfg.freeze_encoder:
            self.encoder.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.freeze_encoder:
            self.encoder.eval()
        return self

    def encode(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        e = obs.encoded
        if e is None:
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.freeze_encoder):
                e = self.encoder(obs.images, obs.instruction, obs.proprio)
        return self.tokens(e, obs.state)

    def tokens(self, e: EncoderOutput, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """EncoderOutput (+ the normalized state (B, S)) -> H (B, L, d), mask (B, L)."""
        b, v = e.features.shape[:2]
        feats, cells = cell_views(e.features, e.ground)  # (B, V, N, C), (B, V, 2, N)
        summary = ground_summary(feats, cells, self.encoder.cell_xy)  # (B, V, 2, 3 + C)
        summary = torch.cat([summary, e.keypoints.float()], -1)  # (B, V, 2, 6 + C)
        ground = self.ground_proj(summary) + self.ground_type[:v]  # (B, V, 2, d)
        cell_tok = self.cell_proj(torch.cat([feats, cells.transpose(2, 3)], dim=-1)) + self.cell_pos[:v]  # (B,V,N,d)
        # attention pooling without key/value projections: P learned queries read the cells (cheap at 2 x 64 cells)
        att = torch.softmax(torch.einsum("bvnd,vpd->bvpn", cell_tok, self.pool_queries[:v]) / self.width ** 0.5, -1)
        pooled = att @ cell_tok  # (B, V, P, d)
        geo_in = e.geometry.float()
        if self.state_dim:
            st = state.float() if state is not None else geo_in.new_zeros(b, self.state_dim)
            geo_in = torch.cat([geo_in, st], dim=-1)
        geo = self.geometry_proj(geo_in).unsqueeze(1)  # (B, 1, d)
        img = torch.cat([geo, torch.cat([ground, pooled], dim=2).flatten(1, 2)], dim=1)  # (B, 1 + V*(2+P), d)
        text = self.text_proj(e.text.float()) + self.text_type  # (B, T, d)
        h = torch.cat([img, text], dim=1)  # (B, L, d)
        mask = torch.cat([torch.ones(img.shape[:2], dtype=torch.bool, device=img.device), e.text_mask], dim=1)
        if self.fusion is not None:
            h = self.fusion(h, src_key_padding_mask=~mask)  # (B, L, d)
        return self.norm(h), mask


def build_backbone(cfg: BackboneConfig, state_dim: int = 0) -> nn.Module:
    if cfg.kind == "tiny":
        bb = TinyBackbone(cfg, state_dim)
    else:
        from worldpilot.model.hf_backbone import HFBackbone  # transformers is imported only when asked for

        bb = HFBackbone(cfg)
    if cfg.freeze:
        bb.requires_grad_(False)
    return bb

"""Building blocks shared by the policy's action head and the WAM's latent DiT: adaLN modulation and the fixed
sinusoidal codes (of the flow time, and of positions); and the inference fast path's parts (memos, the fine map's
sum without up-sampling, the cross-attention whose keys are computed once per decision)."""

from __future__ import annotations

import math
import threading

import torch
import torch.nn.functional as F


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN (DiT): x (B, L, d) scaled and shifted per sample by (B, d) conditions."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def timestep_embedding(tau: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of tau in [0, 1] (scaled by 1000 as DiT's integer timesteps), (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=tau.device) / half)
    args = 1000.0 * tau.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def sinusoidal(n: int, dim: int, device=None) -> torch.Tensor:
    """Fixed 1-D sinusoidal positions (n, dim)."""
    pos = torch.arange(n, device=device, dtype=torch.float32)[:, None]
    freq = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, device=device, dtype=torch.float32) / dim)
    out = torch.zeros(n, dim, device=device)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return out


# ---- the inference fast path (`Policy` turns it on; training never does) ----------------------------------------
# What a decision recomputes although it depends only on what the previous decision saw too: the instruction's
# encoding and FiLM terms (constant within an episode), the flow-time conditioning of the action head (the same Euler
# times at every decision) and, within one decision, the keys and values of the head's cross-attention to H̄ (the
# same at every Euler step); and the encoder's fine map, whose coarse levels are added onto the fine cells they cover
# without being up-sampled first. Each computes the same values by the same float ops, so the actions are the same
# bit for bit (tests/test_eval_fast_path.py). Modules holding an `inference_cache` attribute take part.


def weights_key(*modules: torch.nn.Module) -> tuple:
    """What a memo of these modules' outputs is valid for: every parameter's storage and version counter (an
    optimizer step or load_state_dict changes a version in place, .to() a storage), so changed weights miss. (A
    write through `p.data` bypasses the version counter: after one, call `clear_inference_caches`.)"""
    return tuple((p.data_ptr(), p._version) for m in modules for p in m.parameters())


class InferenceMemo:
    """A small least-recently-used memo (key -> value), held by a module that `enable_fast_inference` turned on
    (thread-safe: AsyncPriors' thread and a server's reset may reach the same one)."""

    def __init__(self, size: int = 8):
        self.size = int(size)
        self.entries: dict = {}
        self._lock = threading.Lock()

    def __deepcopy__(self, memo):  # a copied module (an EMA, a test's twin) starts with an empty memo of its own
        return InferenceMemo(self.size)

    def __reduce__(self):  # pickled (a spawned worker's module): empty, as above
        return InferenceMemo, (self.size,)

    def get(self, key, make):
        with self._lock:
            value = self.entries.pop(key, None)
        if value is None:
            value = make()
        with self._lock:
            self.entries[key] = value  # now the most recent
            while len(self.entries) > self.size:
                del self.entries[next(iter(self.entries))]
        return value

    def clear(self) -> None:
        with self._lock:
            self.entries.clear()


def enable_fast_inference(module: torch.nn.Module, on: bool = True) -> None:
    """Turn the inference fast path of every submodule that has one (an `inference_cache` attribute) on (a fresh
    memo) or off (None). It is taken only with gradients off, and its memo never appears in a state dict."""
    for m in module.modules():
        if hasattr(m, "inference_cache"):
            m.inference_cache = InferenceMemo() if on else None


def clear_inference_caches(module: torch.nn.Module) -> None:
    for m in module.modules():
        memo = getattr(m, "inference_cache", None)
        if memo is not None:
            memo.clear()


def memo_of(module: torch.nn.Module) -> InferenceMemo | None:
    """The module's memo when its fast path may be taken now: turned on, and gradients off (else None)."""
    memo = getattr(module, "inference_cache", None)
    return memo if memo is not None and not torch.is_grad_enabled() else None


def add_nearest(acc, t: torch.Tensor, size: int):
    """acc + F.interpolate(t, size=(size, size), mode="nearest") for t (B, C, n, n), bit for bit: when n divides
    `size` by a power of two r (output cell (y, x) is input cell (y // r, x // r), exactly), each input row repeated r
    times along x and added to its r output rows by broadcasting (5-8x faster on a CPU than torch's nearest
    up-sampling at the encoder's fine map); otherwise as written. `acc` may be the int 0 (a sum's start)."""
    n = t.shape[-1]
    if n == size:
        return acc + t
    r = size // n
    if (isinstance(acc, torch.Tensor) and t.ndim == 4 and t.shape[-2] == n and n * r == size and r & (r - 1) == 0
            and acc.shape == (*t.shape[:2], size, size) and acc.dtype == t.dtype and acc.is_contiguous()):
        b, c = t.shape[:2]
        rows = t.reshape(-1, 1).expand(-1, r).reshape(b * c * n, 1, size)  # (B C n, 1, size)
        return (acc.view(b * c * n, r, size) + rows).view(b, c, size, size)
    return acc + F.interpolate(t, size=(size, size), mode="nearest")


def _replica_applies(attn: torch.nn.MultiheadAttention) -> bool:
    return (attn.batch_first and attn._qkv_same_embed_dim and attn.in_proj_bias is not None
            and attn.bias_k is None and attn.bias_v is None and not attn.add_zero_attn
            and (attn.dropout == 0.0 or not attn.training))


def cross_kv(attn: torch.nn.MultiheadAttention, ctx: torch.Tensor, pad: torch.Tensor | None):
    """The key / value side of `attn(q, ctx, ctx, key_padding_mask=pad, need_weights=False)` (batch-first, q not
    ctx: the path nn.MultiheadAttention takes for cross-attention), computed by the ops torch uses there, so that
    `cross_attend` can reuse it for every query of the same context; None when `attn` is not built the way this
    replica assumes (then call the module)."""
    if not _replica_applies(attn):
        return None
    e, heads = attn.embed_dim, attn.num_heads
    hd = e // heads
    bsz, src = ctx.shape[:2]
    key = ctx.transpose(1, 0)  # (S, B, E), as the module hands it on
    _, w_kv = attn.in_proj_weight.split([e, e * 2])
    _, b_kv = attn.in_proj_bias.split([e, e * 2])
    kv = F.linear(key, w_kv, b_kv).unflatten(-1, (2, e)).unsqueeze(0).transpose(0, -2).squeeze(-2).contiguous()
    k = kv[0].view(src, bsz * heads, hd).transpose(0, 1).view(bsz, heads, src, hd)
    v = kv[1].view(src, bsz * heads, hd).transpose(0, 1).view(bsz, heads, src, hd)
    mask = None
    if pad is not None:
        mask = pad if torch.is_floating_point(pad) else \
            torch.zeros_like(pad, dtype=ctx.dtype).masked_fill_(pad, float("-inf"))
        mask = mask.view(bsz, 1, 1, src).expand(-1, heads, -1, -1).reshape(bsz * heads, 1, src)
        mask = mask.unsqueeze(0) if mask.size(0) == 1 else mask.view(bsz, heads, -1, src)
    return k, v, mask


def cross_attend(attn: torch.nn.MultiheadAttention, query: torch.Tensor, kv) -> torch.Tensor:
    """`attn(query, ctx, ctx, key_padding_mask=pad, need_weights=False)[0]` with the context's side `kv` from
    `cross_kv`: the query's projection, the attention and the output projection, by the module's own ops."""
    k, v, mask = kv
    e, heads = attn.embed_dim, attn.num_heads
    hd = e // heads
    bsz, tgt = query.shape[:2]
    w_q, _ = attn.in_proj_weight.split([e, e * 2])
    b_q, _ = attn.in_proj_bias.split([e, e * 2])
    q = F.linear(query.transpose(1, 0), w_q, b_q)  # (L, B, E)
    q = q.view(tgt, bsz * heads, hd).transpose(0, 1).view(bsz, heads, tgt, hd)
    dropout = attn.dropout if attn.training else 0.0
    out = F.scaled_dot_product_attention(q, k, v, mask, dropout, False)
    out = out.permute(2, 0, 1, 3).reshape(bsz * tgt, e)
    out = F.linear(out, attn.out_proj.weight, attn.out_proj.bias).view(tgt, bsz, e)
    return out.transpose(1, 0)


_REPLICA_CHECKED: dict = {}


def replica_matches(attn: torch.nn.MultiheadAttention, query_len: int, ctx: torch.Tensor,
                    pad: torch.Tensor | None, kv) -> bool:
    """Once per (torch version, shapes, dtype, device): whether `cross_attend` gives the module's own output bit for
    bit here, on a seeded random query of `query_len` tokens (a torch whose MultiheadAttention computes otherwise
    turns the replica off, not the results). After the first call for a shape it is a dictionary lookup."""
    key = (torch.__version__, query_len, tuple(ctx.shape), ctx.dtype, str(ctx.device), pad is None)
    ok = _REPLICA_CHECKED.get(key)
    if ok is None:
        query = ctx.new_zeros(ctx.shape[0], query_len, ctx.shape[-1])
        query.normal_(generator=torch.Generator(ctx.device).manual_seed(0))
        want = attn(query, ctx, ctx, key_padding_mask=pad, need_weights=False)[0]
        ok = _REPLICA_CHECKED[key] = bool(torch.equal(cross_attend(attn, query, kv), want))
    return ok

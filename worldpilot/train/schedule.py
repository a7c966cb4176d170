"""The learning-rate schedule shared by policy training, WAM training and encoder pretraining: linear warmup, then
cosine decay."""

from __future__ import annotations

import math


def warmup_cosine_lr(step: int, total: int, base: float, warmup: int, min_ratio: float = 0.1) -> float:
    """The learning rate at `step` (0-based) of `total`: rising linearly to `base` over the first `warmup` steps,
    then falling along a half cosine to `min_ratio * base` at `total` (and staying there past it)."""
    if step < warmup:
        return base * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))

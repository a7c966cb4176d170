"""Camera corruptions for the noise axis, as numpy image ops on (H, W, 3) uint8 frames.

Strengths are given for 64 x 64 frames and scale with the image size. Each op is deterministic given its
parameters; only `sensor_noise` draws per frame, from the generator it is handed.
"""

from __future__ import annotations

import numpy as np

KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "sensor_noise")


def _shift_sum(img: np.ndarray, offsets: list[tuple[int, int]], weights: np.ndarray) -> np.ndarray:
    """Weighted sum of copies of `img` shifted by integer (dy, dx) offsets, edges replicated."""
    r = max(max(abs(dy), abs(dx)) for dy, dx in offsets)
    h, w = img.shape[:2]
    pad = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    out = np.zeros(img.shape, np.float32)
    for (dy, dx), wt in zip(offsets, weights):
        out += wt * pad[r + dy : r + dy + h, r + dx : r + dx + w]
    return out


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    f = img.astype(np.float32)
    r = max(1, int(np.ceil(2.5 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    f = _shift_sum(f, [(i, 0) for i in range(-r, r + 1)], k)
    f = _shift_sum(f, [(0, i) for i in range(-r, r + 1)], k)
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def motion_blur(img: np.ndarray, length: float, angle: float) -> np.ndarray:
    """Average along a line of `length` px at `angle` rad (a camera shaking during the exposure)."""
    n = max(2, round(length))
    t = np.linspace(-0.5, 0.5, n) * length
    offsets = [(round(s * np.sin(angle)), round(s * np.cos(angle))) for s in t]
    f = _shift_sum(img.astype(np.float32), offsets, np.full(n, 1.0 / n))
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def zoom_blur(img: np.ndarray, max_zoom: float, steps: int = 6) -> np.ndarray:
    """Average of centre zooms up to `max_zoom` (nearest-neighbour resampling)."""
    h, w = img.shape[:2]
    acc = img.astype(np.float32)
    for z in np.linspace(1.0, max_zoom, steps)[1:]:
        ys = np.clip(((np.arange(h) - h / 2 + 0.5) / z + h / 2 - 0.5).round().astype(int), 0, h - 1)
        xs = np.clip(((np.arange(w) - w / 2 + 0.5) / z + w / 2 - 0.5).round().astype(int), 0, w - 1)
        acc += img[ys][:, xs]
    return np.clip(acc / steps + 0.5, 0, 255).astype(np.uint8)


def fog(img: np.ndarray, density: float, color: tuple[float, float, float] = (200.0, 200.0, 205.0)) -> np.ndarray:
    """Blend toward a haze colour, denser toward the top of the frame (farther from an overhead camera)."""
    h = img.shape[0]
    a = density * (0.55 + 0.45 * np.linspace(1.0, 0.0, h))[:, None, None]
    f = img.astype(np.float32) * (1 - a) + np.asarray(color, np.float32) * a
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def sensor_noise(img: np.ndarray, std: float, salt: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian read noise (std in 0..255 units) plus a fraction `salt` of dead / hot pixels."""
    f = img.astype(np.float32) + rng.normal(0.0, std, img.shape).astype(np.float32)
    if salt > 0:
        mask = rng.random(img.shape[:2]) < salt
        f[mask] = np.where(rng.random((int(mask.sum()), 1)) < 0.5, 0.0, 255.0)
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def corrupt(img: np.ndarray, kind: str, level: int, angle: float, rng: np.random.Generator) -> np.ndarray:
    """Apply corruption `kind` at `level` (1..5); `angle` orients the motion blur."""
    s = img.shape[0] / 64.0
    if kind == "motion_blur":
        return motion_blur(img, (1.5 + 1.5 * level) * s, angle)
    if kind == "gaussian_blur":
        return gaussian_blur(img, 0.35 * level * s)
    if kind == "zoom_blur":
        return zoom_blur(img, 1.0 + 0.035 * level)
    if kind == "fog":
        return fog(img, 0.13 * level)
    if kind == "sensor_noise":
        return sensor_noise(img, 5.0 * level, 0.004 * level, rng)
    raise ValueError(f"unknown noise kind {kind!r}; choose from {KINDS}")

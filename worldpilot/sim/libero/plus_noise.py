"""The sensor-noise kernels of LIBERO-Plus's released instances, written from their description (docs/libero.md).

An official noise instance is named `..._noise_N` (N = 1..50): the kernel family is (N - 1) // 10 (motion blur,
Gaussian blur, zoom blur, fog, glass blur) and the severity (N - 1) % 10 + 1. The benchmark applies the kernel to the
agentview only, on every observation, with its magnitudes in pixels of the frame it renders. Our frames are
usually smaller than the resolution LIBERO evaluations render at (openpi and OpenVLA-OFT: 256 px), so every
length below is given at `REFERENCE_PX` and scaled by `size / REFERENCE_PX`: a 64 px frame gets the blur a 256 px
frame gets, shrunk with it. Randomness (the motion blur's angle, the fog's fractal, the glass blur's pixel swaps)
comes from the generator handed in, so an episode repeats exactly.
"""

from __future__ import annotations

import numpy as np

from worldpilot.sim.image_noise import _shift_sum

REFERENCE_PX = 256
FAMILIES = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")

# per severity 1..10, at REFERENCE_PX: motion blur (radius, sigma) with a random angle in [-45, 45] degrees
MOTION = ((5, 2), (8, 3), (10, 4), (12, 5), (15, 6), (18, 8), (20, 10), (25, 12), (30, 15), (35, 20))
GAUSSIAN = tuple(float(s) for s in range(1, 11))  # sigma
# zoom blur: the frame averaged with centre zooms 1, 1 + step, ... up to the last factor
ZOOM = ((1.11, 0.01), (1.16, 0.01), (1.21, 0.02), (1.26, 0.02), (1.31, 0.03), (1.36, 0.01), (1.41, 0.01),
        (1.46, 0.02), (1.51, 0.02), (1.56, 0.03))
FOG = ((0.5, 3.0), (1.0, 2.8), (1.5, 2.5), (2.0, 2.2), (2.5, 2.0), (3.0, 1.8), (3.5, 1.6), (4.0, 1.5), (4.5, 1.4),
       (5.0, 1.3))  # (strength, the fractal's wibble decay)
GLASS = ((0.5, 1, 3), (0.7, 1, 3), (0.9, 2, 3), (1.0, 2, 2), (1.1, 3, 2), (1.3, 3, 2), (1.5, 4, 2), (1.8, 4, 2),
         (2.2, 5, 1), (2.5, 5, 1))  # (sigma, max pixel shift, iterations)


def family_severity(n: int) -> tuple[str, int]:
    """`_noise_N` -> (kernel family, severity 1..10)."""
    if not 1 <= int(n) <= 50:
        raise ValueError(f"noise: expected an instance's _noise_N with N in 1..50, found {n}")
    return FAMILIES[(int(n) - 1) // 10], (int(n) - 1) % 10 + 1


def _gaussian(f: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of a float image, truncated at 4 sigma, edges replicated."""
    if sigma <= 0:
        return f
    r = max(1, int(4.0 * sigma + 0.5))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    f = _shift_sum(f, [(i, 0) for i in range(-r, r + 1)], k)
    return _shift_sum(f, [(0, i) for i in range(-r, r + 1)], k)


def motion_blur(img: np.ndarray, radius: float, sigma: float, angle_deg: float) -> np.ndarray:
    """A one-sided motion blur: the pixels 0 .. 2 radius along `angle_deg`, weighted by a Gaussian of `sigma`."""
    n = 2 * max(1, round(radius)) + 1
    t = np.arange(n, dtype=np.float64)
    w = np.exp(-0.5 * (t / max(sigma, 1e-6)) ** 2)
    a = np.deg2rad(angle_deg)
    offsets = [(round(s * np.sin(a)), round(s * np.cos(a))) for s in t]
    return _shift_sum(img.astype(np.float32), offsets, w / w.sum())


def _bilinear_zoom(f: np.ndarray, z: float) -> np.ndarray:
    """The centre of `f` magnified by `z` back to its size (bilinear)."""
    h, w = f.shape[:2]
    ys = (np.arange(h) - h / 2 + 0.5) / z + h / 2 - 0.5
    xs = (np.arange(w) - w / 2 + 0.5) / z + w / 2 - 0.5
    y0, x0 = np.clip(np.floor(ys).astype(int), 0, h - 1), np.clip(np.floor(xs).astype(int), 0, w - 1)
    y1, x1 = np.clip(y0 + 1, 0, h - 1), np.clip(x0 + 1, 0, w - 1)
    wy, wx = (ys - np.floor(ys))[:, None, None], (xs - np.floor(xs))[None, :, None]
    top = f[y0][:, x0] * (1 - wx) + f[y0][:, x1] * wx
    bottom = f[y1][:, x0] * (1 - wx) + f[y1][:, x1] * wx
    return top * (1 - wy) + bottom * wy


def zoom_blur(img: np.ndarray, last: float, step: float) -> np.ndarray:
    f = img.astype(np.float32) / 255.0
    zooms = np.arange(1.0, last, step)
    acc = f + sum(_bilinear_zoom(f, float(z)) for z in zooms)
    return acc / (len(zooms) + 1) * 255.0


def plasma(rng: np.random.Generator, mapsize: int = REFERENCE_PX, decay: float = 3.0) -> np.ndarray:
    """A diamond-square height map in [0, 1] (`mapsize` a power of two)."""
    m = np.zeros((mapsize, mapsize))
    step, wibble = mapsize, 100.0
    while step >= 2:
        half = step // 2
        corners = m[0:mapsize:step, 0:mapsize:step]
        sq = corners + np.roll(corners, -1, axis=0)
        sq = sq + np.roll(sq, -1, axis=1)
        m[half:mapsize:step, half:mapsize:step] = sq / 4 + wibble * rng.uniform(-wibble, wibble, sq.shape)
        centres = m[half:mapsize:step, half:mapsize:step]
        left = centres + np.roll(centres, 1, axis=0) + corners + np.roll(corners, -1, axis=1)
        m[0:mapsize:step, half:mapsize:step] = left / 4 + wibble * rng.uniform(-wibble, wibble, left.shape)
        up = centres + np.roll(centres, 1, axis=1) + corners + np.roll(corners, -1, axis=0)
        m[half:mapsize:step, 0:mapsize:step] = up / 4 + wibble * rng.uniform(-wibble, wibble, up.shape)
        step //= 2
        wibble /= decay
    m -= m.min()
    return m / m.max()


def _resample(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """A 2-D map of REFERENCE_PX x REFERENCE_PX cut (larger frames) or averaged down (smaller) to h x w."""
    n = a.shape[0]
    if h >= n or w >= n:
        return np.pad(a, ((0, max(0, h - n)), (0, max(0, w - n))), mode="edge")[:h, :w]
    ys, xs = (np.arange(h + 1) * n) // h, (np.arange(w + 1) * n) // w
    c = np.cumsum(np.cumsum(np.pad(a, ((1, 0), (1, 0))), 0), 1)
    s = c[ys[1:]][:, xs[1:]] - c[ys[:-1]][:, xs[1:]] - c[ys[1:]][:, xs[:-1]] + c[ys[:-1]][:, xs[:-1]]
    return s / ((ys[1:] - ys[:-1])[:, None] * (xs[1:] - xs[:-1])[None, :])


def fog(img: np.ndarray, strength: float, decay: float, rng: np.random.Generator) -> np.ndarray:
    f = img.astype(np.float64) / 255.0
    top = f.max()
    f = f + strength * _resample(plasma(rng, REFERENCE_PX, decay), *f.shape[:2])[..., None]
    return np.clip(f * top / (top + strength), 0, 1) * 255.0


def glass_blur(img: np.ndarray, sigma: float, delta: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Blur, swap each pixel with a random one at most `delta` away (`iterations` sweeps), blur again."""
    x = np.clip(_gaussian(img.astype(np.float32), sigma) + 0.5, 0, 255).astype(np.uint8)
    h, w = x.shape[:2]
    rows, cols = np.arange(h - delta, delta, -1), np.arange(w - delta, delta, -1)
    for _ in range(iterations):
        d = rng.integers(-delta, delta, size=(len(rows), len(cols), 2)) if delta > 0 else None
        if d is None:
            break
        for i, r in enumerate(rows):
            for j, c in enumerate(cols):
                r2, c2 = r + d[i, j, 1], c + d[i, j, 0]
                tmp = x[r, c].copy()
                x[r, c] = x[r2, c2]
                x[r2, c2] = tmp
    return _gaussian(x.astype(np.float32), sigma)


def corrupt(img: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """The agentview frame `img` (H x W x 3 uint8) under the benchmark's noise `_noise_n`, scaled to its size."""
    family, sev = family_severity(n)
    s = img.shape[0] / REFERENCE_PX
    if family == "motion_blur":
        r, sg = MOTION[sev - 1]
        out = motion_blur(img, r * s, sg * s, float(rng.uniform(-45, 45)))
    elif family == "gaussian_blur":
        out = _gaussian(img.astype(np.float32), GAUSSIAN[sev - 1] * s)
    elif family == "zoom_blur":
        out = zoom_blur(img, *ZOOM[sev - 1])
    elif family == "fog":
        out = fog(img, *FOG[sev - 1], rng)
    else:
        sg, delta, it = GLASS[sev - 1]
        out = glass_blur(img, sg * s, max(1, round(delta * s)), it, rng)
    return np.clip(np.asarray(out) + 0.5, 0, 255).astype(np.uint8)

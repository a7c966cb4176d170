"""Feature statistics in LeRobot's `meta/stats.json` form.

One stats dict per feature: min, max, mean, std, count, q01, q10, q50, q90, q99. Vectors reduce over
frames (shape (n,)); images reduce over frames and pixels per channel and are reported on a 0-1
scale with shape (3, 1, 1), as LeRobot does. Per-episode dicts are combined with `aggregate_stats`
(exact for min/max/mean/std; quantiles as the count-weighted mean, LeRobot's approximation).
"""

from __future__ import annotations

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILES)


def sample_indices(n: int, min_samples: int = 100, max_samples: int = 10_000, power: float = 0.75) -> np.ndarray:
    """Evenly spaced frame indices for image stats (LeRobot's heuristic: all frames up to 100)."""
    k = n if n < min_samples else max(min_samples, min(int(n**power), max_samples))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def _image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """(N, H, W, 3) uint8 -> per-channel stats on 0-1, each (3, 1, 1); quantiles exact from histograms."""
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"image stats need (N, H, W, 3) uint8, got {images.shape} {images.dtype}")
    flat = images.reshape(-1, 3)  # (N*H*W, 3)
    hist = np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)])  # (3, 256)
    values = np.arange(256, dtype=np.float64)
    total = hist.sum(axis=1, keepdims=True)  # (3, 1)
    mean = (hist * values).sum(axis=1) / total[:, 0]
    var = (hist * (values[None] - mean[:, None]) ** 2).sum(axis=1) / total[:, 0]
    cdf = np.cumsum(hist, axis=1) / total  # (3, 256)
    present = hist > 0
    out = {
        "min": np.array([values[p].min() for p in present]),
        "max": np.array([values[p].max() for p in present]),
        "mean": mean,
        "std": np.sqrt(var),
    }
    for name, q in QUANTILES.items():
        out[name] = np.array([values[np.searchsorted(cdf[c], q)] for c in range(3)])
    out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([images.shape[0]], dtype=np.int64)
    return out


def compute_stats(x: np.ndarray, image: bool = False) -> dict[str, np.ndarray]:
    """Stats of one feature over an episode (or a whole dataset).

    x: (N, n) or (N,) numeric for vectors/scalars; (N, H, W, 3) uint8 for images (`image=True`).
    Scalars keep a trailing dimension of 1, as LeRobot's `keepdims` does for 1-D data.
    """
    x = np.asarray(x)
    if x.shape[0] == 0:
        raise ValueError("cannot compute stats of an empty array")
    if image:
        return _image_stats(x)
    if x.ndim == 1:
        x = x[:, None]  # (N, 1)
    xf = x.astype(np.float64)
    out = {
        "min": x.min(axis=0),  # integer features keep integer min/max, as in LeRobot's files
        "max": x.max(axis=0),
        "mean": xf.mean(axis=0),
        "std": xf.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(xf, list(QUANTILES.values()), axis=0)  # (5, n)
    out.update({name: qs[i] for i, name in enumerate(QUANTILES)})
    return out


def aggregate_stats(stats_list: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Combine per-episode stats of one feature (parallel variance formula; weighted quantiles)."""
    if not stats_list:
        raise ValueError("no stats to aggregate")
    counts = np.array([s["count"][0] for s in stats_list], dtype=np.float64)  # (E,)
    total = counts.sum()
    means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in stats_list])  # (E, ...)
    w = counts.reshape(-1, *([1] * (means.ndim - 1)))  # broadcastable to (E, ...)
    mean = (means * w).sum(axis=0) / total
    var = ((np.stack([np.asarray(s["std"], dtype=np.float64) for s in stats_list]) ** 2 + (means - mean) ** 2) * w)
    out = {
        "min": np.min(np.stack([s["min"] for s in stats_list]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats_list]), axis=0),
        "mean": mean,
        "std": np.sqrt(var.sum(axis=0) / total),
        "count": np.array([int(total)], dtype=np.int64),
    }
    for name in QUANTILES:
        if all(name in s for s in stats_list):
            out[name] = (np.stack([np.asarray(s[name], dtype=np.float64) for s in stats_list]) * w).sum(axis=0) / total
    return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    """{feature: {stat: ndarray}} -> JSON-ready nested lists."""
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def stats_from_json(obj: dict) -> dict[str, dict[str, np.ndarray]]:
    """Nested lists -> numpy: float32 for values, int64 for count."""
    return {
        f: {k: np.asarray(v, dtype=np.int64 if k == "count" else np.float32) for k, v in s.items()}
        for f, s in obj.items()
        if isinstance(s, dict)
    }

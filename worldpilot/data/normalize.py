"""Normalization of actions and state: an artifact of the checkpoint, never silently skipped.

Two modes, per feature: `mean_std` (x - mean) / std and `quantile` mapping [q01, q99] to [-1, 1]
(openpi's choice for actions with outliers). Statistics come from the dataset's meta/stats.json and
are saved inside the policy checkpoint; asking for a feature that has no statistics raises.

Training (the batch loader) and inference (`Policy`) both bring data into the policy's units here, so neither
imports the other: the feature names the statistics are kept under, and `normalize_prior` for the WAM's prior.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np
import torch

from worldpilot.errors import UserError
from worldpilot.types import WamPrior

ACTION_KEY = "action"
STATE_KEY = "observation.state"
MODES = ("mean_std", "quantile")
_EPS = 1e-6


class NormalizationError(UserError, KeyError):
    def __str__(self):  # KeyError quotes its message; this one reads as a sentence
        return str(self.args[0])


class Normalizer:
    def __init__(self, stats: Mapping[str, Mapping[str, np.ndarray]], mode: str | Mapping[str, str] = "mean_std"):
        self.stats = {k: {s: np.asarray(v, dtype=np.float32).reshape(-1) for s, v in st.items()}
                      for k, st in stats.items()}
        self.modes = dict(mode) if isinstance(mode, Mapping) else {k: mode for k in self.stats}
        for key, m in self.modes.items():
            if m not in MODES:
                raise ValueError(f"Normalizer mode for {key!r}: expected one of {MODES}, found {m!r}")
            if key not in self.stats:
                raise NormalizationError(f"Normalizer: a mode is given for {key!r} but it has no statistics")
            need = ("mean", "std") if m == "mean_std" else ("q01", "q99")
            missing = [s for s in need if s not in self.stats[key]]
            if missing:
                raise NormalizationError(f"Normalizer: statistics of {key!r} lack {missing} needed by mode {m!r} "
                                         f"(have {sorted(self.stats[key])})")

    def _affine(self, key: str, like) -> tuple[np.ndarray, np.ndarray]:
        """x_norm = (x - shift) / scale for feature `key`."""
        if key not in self.modes:
            raise NormalizationError(f"Normalizer: no statistics for feature {key!r} (have {sorted(self.modes)}); "
                                     "recompute the dataset statistics or pass them to the checkpoint")
        st = self.stats[key]
        if self.modes[key] == "mean_std":
            shift, scale = st["mean"], st["std"]
        else:
            shift, scale = (st["q99"] + st["q01"]) / 2, (st["q99"] - st["q01"]) / 2
        scale = np.where(scale < _EPS, 1.0, scale)  # a constant dimension passes through unscaled
        width = like.shape[-1]
        if width != shift.shape[0]:
            raise NormalizationError(f"Normalizer: feature {key!r} has width {shift.shape[0]} in the statistics, "
                                     f"found data of width {width}")
        return shift, scale

    def normalize(self, key: str, x):
        shift, scale = self._affine(key, x)
        if isinstance(x, torch.Tensor):
            return (x - torch.as_tensor(shift, dtype=x.dtype, device=x.device)) / torch.as_tensor(
                scale, dtype=x.dtype, device=x.device)
        return ((np.asarray(x, dtype=np.float32) - shift) / scale).astype(np.float32)

    def unnormalize(self, key: str, x):
        shift, scale = self._affine(key, x)
        if isinstance(x, torch.Tensor):
            return x * torch.as_tensor(scale, dtype=x.dtype, device=x.device) + torch.as_tensor(
                shift, dtype=x.dtype, device=x.device)
        return (np.asarray(x, dtype=np.float32) * scale + shift).astype(np.float32)

    def __contains__(self, key: str) -> bool:
        return key in self.modes

    def to_dict(self) -> dict:
        return {"modes": self.modes, "stats": {k: {s: v.tolist() for s, v in st.items()} for k, st in self.stats.items()}}

    @staticmethod
    def from_dict(d: Mapping) -> Normalizer:
        for field in ("modes", "stats"):
            if field not in d:
                raise NormalizationError(f"Normalizer.from_dict: missing field {field!r} (found {sorted(d)})")
        return Normalizer(d["stats"], d["modes"])

    @staticmethod
    def from_dataset_stats(stats: Mapping[str, Mapping], keys: Mapping[str, str]) -> Normalizer:
        """keys: feature name -> mode, e.g. {"action": "mean_std", "observation.state": "mean_std"}."""
        missing = [k for k in keys if k not in stats]
        if missing:
            raise NormalizationError(f"dataset statistics have no {missing} (have {sorted(stats)}); "
                                     "is meta/stats.json complete?")
        return Normalizer({k: stats[k] for k in keys}, dict(keys))


def normalize_prior(prior: WamPrior, normalizer: Normalizer, action_dim: int, decode=None) -> WamPrior:
    """WAM units -> policy units: the trajectory is normalized with the policy's action statistics when its
    width matches; a trajectory of another width (an external WAM) passes through for Align_K to handle."""
    traj = prior.trajectory
    if traj is not None and traj.shape[-1] == action_dim:
        traj = normalizer.normalize(ACTION_KEY, traj)
    image = decode(prior.latent) if decode is not None and prior.latent is not None else prior.image
    return replace(prior, trajectory=traj, image=image)  # the rest (uncertainty, age) as it came

"""Normalization of actions and state: an artifact of the checkpoint, never silently skipped.

Two modes, per feature: `mean_std` (x - mean) / std and `quantile` mapping [q01, q99] to [-1, 1]
(openpi's choice for actions with outliers). Statistics come from the dataset's meta/stats.json and
are saved inside the policy checkpoint; asking for a feature that has no statistics raises.

Training (the batch loader) and inference (`Policy`) both bring data into the policy's units here, so neither
imports the other: the feature names the statistics are kept under, and `normalize_prior` for the WAM's prior.

A WAM trajectory arrives in one of two units, which a prior cache's manifest names (`trajectory_units`;
`trajectory_units(manifest)` reads them): "raw" (the robot's own action units: the embedded WAMs, the remote-WAM
protocol) is normalized with the policy's action statistics; "normalized" is in some normalized action space. With
no `trajectory_normalization` beside it, that is the policy's own (mean_std or quantile with the dataset's
statistics) and passes through; with one, e.g. the World Pilot release's Cosmos Policy chunk, min/max of Cosmos's
own statistics mapped to [-1, 1], it is mapped back to raw units with those statistics first and then normalized
with the policy's, so every preset sees the same Ã whatever units the WAM wrote it in.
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


TRAJECTORY_UNITS = ("raw", "normalized")
RAW_UNITS = {"units": "raw", "normalization": None}  # what a WAM run online sends (the remote protocol's contract)
# the normalizations a foreign trajectory may come in, with the statistics each needs: x_norm = (x - shift) / scale
SOURCE_MODES = {"min_max": ("min", "max"), "quantile": ("q01", "q99"), "mean_std": ("mean", "std")}


def source_normalization(stats: Mapping, where: str = "trajectory statistics") -> dict:
    """Statistics a WAM normalized its trajectory with -> {"mode": min_max | quantile | mean_std, the two arrays}.

    Accepted: Cosmos Policy's dataset statistics file (`actions_min`, `actions_max`: min/max to [-1, 1]), or `min` /
    `max`, `q01` / `q99` (both to [-1, 1]) or `mean` / `std`, at the top level or under `action` / `actions`
    (LeRobot's stats.json). `where` names the file in an error."""
    if not isinstance(stats, Mapping):
        raise NormalizationError(f"{where}: expected a JSON object of action statistics, found {type(stats).__name__}")
    if "actions_min" in stats or "actions_max" in stats:
        stats = {"min": stats.get("actions_min"), "max": stats.get("actions_max")}
    for key in ("action", "actions"):
        if isinstance(stats.get(key), Mapping):
            stats = stats[key]
            break
    for mode, (a, b) in SOURCE_MODES.items():
        if stats.get(a) is None or stats.get(b) is None:
            continue
        lo = np.asarray(stats[a], dtype=np.float64).reshape(-1)
        hi = np.asarray(stats[b], dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape or not lo.size or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise NormalizationError(f"{where}: '{a}' and '{b}' must be finite vectors of one width, found widths "
                                     f"{lo.size} and {hi.size}")
        return {"mode": mode, a: lo.tolist(), b: hi.tolist()}
    raise NormalizationError(f"{where}: expected action statistics as actions_min/actions_max (Cosmos Policy), "
                             f"min/max, q01/q99 or mean/std, found keys {sorted(stats)}")


def trajectory_units(manifest: Mapping | None) -> dict:
    """A prior cache's manifest (None: a WAM run online, raw by contract) -> {"units", "normalization"}, checked:
    units "raw" or "normalized"; normalization None or `source_normalization`'s dict."""
    m = manifest or {}
    units = m.get("trajectory_units", "raw")
    if units not in TRAJECTORY_UNITS:
        raise NormalizationError(f"prior cache manifest 'trajectory_units': expected one of {TRAJECTORY_UNITS}, "
                                 f"found {units!r}")
    spec = m.get("trajectory_normalization") if units == "normalized" else None  # a raw one needs none
    if spec is not None:
        mode = spec.get("mode") if isinstance(spec, Mapping) else None
        if mode not in SOURCE_MODES:
            raise NormalizationError(f"prior cache manifest 'trajectory_normalization.mode': expected one of "
                                     f"{sorted(SOURCE_MODES)}, found {mode!r}")
        spec = source_normalization({k: spec.get(k) for k in SOURCE_MODES[mode]},
                                    "prior cache manifest 'trajectory_normalization'")
    return {"units": units, "normalization": spec}


def _source_affine(spec: Mapping, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(shift, scale) of a foreign normalization: x_norm = (x - shift) / scale."""
    a, b = SOURCE_MODES[spec["mode"]]
    lo, hi = np.asarray(spec[a], np.float32), np.asarray(spec[b], np.float32)
    if lo.shape[0] != width:
        raise NormalizationError(f"trajectory_normalization: statistics of width {lo.shape[0]}, found a trajectory of "
                                 f"width {width}")
    if spec["mode"] == "mean_std":
        shift, scale = lo, hi
    else:  # [lo, hi] -> [-1, 1]
        shift, scale = (hi + lo) / 2, (hi - lo) / 2
    return shift, np.where(scale < _EPS, 1.0, scale).astype(np.float32)


def trajectory_to_raw(traj, spec: Mapping):
    """A trajectory (..., Aw) in a foreign normalization (`source_normalization`'s dict) -> raw action units."""
    shift, scale = _source_affine(spec, traj.shape[-1])
    if isinstance(traj, torch.Tensor):
        return traj * torch.as_tensor(scale, dtype=traj.dtype, device=traj.device) + torch.as_tensor(
            shift, dtype=traj.dtype, device=traj.device)
    return (np.asarray(traj, np.float32) * scale + shift).astype(np.float32)


def normalize_prior(prior: WamPrior, normalizer: Normalizer, action_dim: int, decode=None,
                    units: Mapping | None = None) -> WamPrior:
    """WAM units -> policy units. `units` (`trajectory_units`; None: raw) says what the trajectory is in: a raw one
    is normalized with the policy's action statistics when its width matches; one in the policy's normalized units
    passes through; one in a foreign normalization is mapped to raw units with its own statistics, then as a raw
    one. A trajectory of another width (an external WAM) passes through raw for Align_K to handle."""
    units = units or RAW_UNITS
    traj = prior.trajectory
    foreign = units.get("normalization")
    if traj is not None and (units["units"] == "raw" or foreign is not None):  # else: the policy's units already
        if foreign is not None:
            traj = trajectory_to_raw(traj, foreign)
        if traj.shape[-1] == action_dim:
            traj = normalizer.normalize(ACTION_KEY, traj)
    image = decode(prior.latent) if decode is not None and prior.latent is not None else prior.image
    return replace(prior, trajectory=traj, image=image)  # the rest (uncertainty, age) as it came

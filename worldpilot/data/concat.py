"""Several LeRobot datasets trained on as one (`worldpilot train --data A --extra-data B ...`).

`ConcatDataset` lays the datasets' frames end to end: positions 0 .. len(A) - 1 are A's frames, the next len(B)
are B's, and so on; a training batch draws its positions uniformly from the union. Each sample is read by its own
dataset, so an action chunk is padded at its own episode's end and never runs into the next dataset's frames;
`episode_start` and `future_frame_index` stay within the episode too. The datasets must agree on what the policy
reads (cameras, image shape, state and action widths, fps): `check_compatible` refuses the first that does not.

The normalization statistics are the frame-weighted merge of each dataset's own (`merge_stats`, the parallel
formula of `aggregate_stats`, each dataset weighted by its frames: exact for min, max, mean and std over the union;
quantiles as the frame-weighted mean).
"""

from __future__ import annotations

import hashlib

import numpy as np

from worldpilot.data.reader import DatasetError, EpisodeBounds
from worldpilot.data.stats import aggregate_stats


def _features(ds) -> dict:
    """What a policy trained on `ds` depends on, field by field."""
    return {"cameras": list(ds.camera_names), "image shape": tuple(int(x) for x in ds.image_shape),
            "observation.state width": int(ds.state_dim), "action width": int(ds.action_dim), "fps": int(ds.fps)}


def check_compatible(datasets: list, names: list[str]) -> None:
    """Raise DatasetError naming the first dataset after the first whose features differ from the first's: the
    field, what was expected (the first dataset's) and what was found."""
    want = _features(datasets[0])
    for ds, name in zip(datasets[1:], names[1:]):
        got = _features(ds)
        for field, value in want.items():
            if got[field] != value:
                raise DatasetError(f"--extra-data {name}: {field} expected {value!r} (as in --data {names[0]}), "
                                   f"found {got[field]!r}")


def merge_stats(stats: list[dict], frames: list[int]) -> dict:
    """Per feature present in every dataset, the merge of the datasets' statistics, each weighted by its number of
    frames (`frames`)."""
    out = {}
    common = [f for f in stats[0] if all(f in s for s in stats[1:])]
    for feat in common:
        parts = [{**s[feat], "count": np.array([n], np.int64)} for s, n in zip(stats, frames)]
        usable = all({"min", "max", "mean", "std"} <= set(p) for p in parts)
        if not usable or len({np.shape(p["mean"]) for p in parts}) > 1:
            continue  # a feature the policy does not read may lack statistics or differ in shape (those it reads
            # are checked by check_compatible, and the Normalizer names any it misses)
        merged = aggregate_stats(parts)
        out[feat] = {k: np.asarray(v, dtype=np.int64 if k == "count" else np.float32) for k, v in merged.items()}
    return out


class ConcatDataset(EpisodeBounds):
    """`datasets` (LeRobotDataset, the same action horizon) as one dataset of their frames end to end; `names`:
    how the command line named each (for errors). See the module docstring."""

    def __init__(self, datasets: list, names: list[str]):
        if len(datasets) < 2 or len(datasets) != len(names):
            raise ValueError(f"ConcatDataset: expected two or more datasets with a name each, found "
                             f"{len(datasets)} datasets and {len(names)} names")
        check_compatible(datasets, names)
        self.datasets, self.names = list(datasets), list(names)
        first = datasets[0]
        self.fps, self.action_horizon = first.fps, first.action_horizon
        self.camera_keys, self.camera_names = list(first.camera_keys), list(first.camera_names)
        self.state_dim, self.action_dim, self.image_shape = first.state_dim, first.action_dim, first.image_shape
        self.offsets = np.cumsum([0, *(len(d) for d in datasets)])  # dataset j holds positions offsets[j] ..
        self.num_frames = int(self.offsets[-1])
        self._ep_start = np.concatenate([d.episode_start(np.arange(len(d))) + o
                                         for d, o in zip(datasets, self.offsets)])
        self._ep_end = np.concatenate([d.future_frame_index(np.arange(len(d)), len(d)) + o
                                       for d, o in zip(datasets, self.offsets)])
        self.stats = merge_stats([d.stats for d in datasets], [len(d) for d in datasets])
        blob = "+".join(f"{d.fingerprint}:{len(d)}" for d in datasets)
        self.fingerprint = hashlib.sha256(blob.encode()).hexdigest()[:16]

    def __len__(self) -> int:
        return self.num_frames

    def locate(self, i: int) -> tuple[int, int]:
        """Position i -> (which dataset, the position in it)."""
        if not -self.num_frames <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range for {self.num_frames} frames")
        i = int(i) % self.num_frames
        j = int(np.searchsorted(self.offsets, i, side="right")) - 1
        return j, i - int(self.offsets[j])

    def __getitem__(self, i: int) -> dict:
        j, k = self.locate(i)
        return {**self.datasets[j][k], "dataset": j}

    def frame_images(self, i: int) -> np.ndarray:
        j, k = self.locate(i)
        return self.datasets[j].frame_images(k)

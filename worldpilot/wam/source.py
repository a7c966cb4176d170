"""Where a training batch's WAM priors come from: the on-disk cache, or the frozen WAM run online.

Both expose `priors(samples) -> WamPrior` for a list of dataset sample dicts (docs/INTERFACES.md), and
they agree: precompute runs exactly `OnlineWam.priors`, whose noise is drawn per sample from a
generator seeded by (seed, sample["index"]), so a frame's prior does not depend on its batch.
"""

from __future__ import annotations

import numpy as np
import torch

from worldpilot.types import Observation, WamPrior
from worldpilot.wam.cache import PriorCache
from worldpilot.wam.tiny_wam import TinyWAM
from worldpilot.wam.uncertainty import with_uncertainty


def samples_to_observation(samples: list[dict]) -> Observation:
    """Stack dataset samples into an Observation; state stays in raw dataset units (what TinyWAM expects)."""
    images = torch.from_numpy(np.stack([np.asarray(s["images"], np.uint8) for s in samples]))  # (B, V, H, W, 3)
    state = None
    if samples and samples[0].get("state") is not None:
        state = torch.from_numpy(np.stack([np.asarray(s["state"], np.float32).reshape(-1) for s in samples]))
    return Observation(images=images, instruction=[str(s["instruction"]) for s in samples], state=state)


class CachedPriors:
    """Priors read from a PriorCache by each sample's global frame index."""

    def __init__(self, cache: PriorCache, fields: tuple[str, ...] | None = None):
        self.cache, self.fields = cache, fields

    def priors(self, samples: list[dict]) -> WamPrior:
        return self.cache.get([int(s["index"]) for s in samples], self.fields)


class ConcatPriors:
    """The priors of a ConcatDataset's samples (`train --extra-data`): each read from its own dataset's cache (the
    sample's "dataset", its global frame index within that dataset). `cache` is the first dataset's, whose manifest
    (units, rate) every cache shares (train/priors.py checks it)."""

    def __init__(self, sources: list[CachedPriors]):
        self.sources, self.cache = list(sources), sources[0].cache

    def priors(self, samples: list[dict]) -> WamPrior:
        which = np.array([int(s.get("dataset", 0)) for s in samples])
        out: dict[str, np.ndarray] = {}
        for j in np.unique(which):
            sel = np.flatnonzero(which == j)
            src = self.sources[int(j)]
            for f, a in src.cache.get_numpy([int(samples[i]["index"]) for i in sel], src.fields).items():
                if f not in out:
                    out[f] = np.empty((len(samples), *a.shape[1:]), a.dtype)
                out[f][sel] = a
        return WamPrior(**{f: torch.from_numpy(a) for f, a in out.items()})


class OnlineWam:
    """Priors computed by the frozen WAM on the fly, deterministically per sample index."""

    def __init__(self, wam: TinyWAM, steps: int = 5, latent_step: int = 5, seed: int = 0, decode_images: bool = False,
                 uncertainty_draws: int = 0):
        if not 1 <= latent_step <= steps:
            raise ValueError(f"OnlineWam: latent_step must be in 1..steps ({steps}), found {latent_step}")
        self.wam, self.steps, self.latent_step, self.seed, self.decode_images = wam, steps, latent_step, seed, \
            decode_images
        wam.eval().requires_grad_(False)  # frozen (docs/design.md §2)
        self.uncertainty_draws = uncertainty_draws  # > 0: also the WAM's spread over that many more draws

    def priors(self, samples: list[dict]) -> WamPrior:
        obs = samples_to_observation(samples)
        noise = self.wam.indexed_noise([int(s["index"]) for s in samples], self.seed)
        prior = self.wam.predict(obs, self.steps, self.latent_step, noise=noise, decode=self.decode_images)
        return with_uncertainty(self.wam, obs, prior, noise, self.uncertainty_draws, self.steps, self.latent_step)

"""The world-action model W_phi: the embedded tiny WAM, its training, and the prior cache (docs/design.md §1, §4).

    TinyWAM / load_wam / save_wam     conv VAE + latent DiT; predict(obs) -> WamPrior, decode(latent) -> images
    WamConfig / make_wam_config       its configuration and size presets
    PriorCache / PriorCacheError      the on-disk prior cache (written by precompute and import-priors)
    CachedPriors / OnlineWam          prior sources for training: priors(samples) -> WamPrior
"""

from worldpilot.wam.cache import PriorCache, PriorCacheError
from worldpilot.wam.config import WamConfig, make_wam_config
from worldpilot.wam.source import CachedPriors, OnlineWam, samples_to_observation
from worldpilot.wam.tiny_wam import TinyWAM, WamCheckpointError, load_wam, save_wam

__all__ = ["CachedPriors", "OnlineWam", "PriorCache", "PriorCacheError", "TinyWAM", "WamCheckpointError", "WamConfig",
           "load_wam", "make_wam_config", "samples_to_observation", "save_wam"]

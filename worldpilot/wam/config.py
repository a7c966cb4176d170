"""Configuration of the tiny world-action model (WAM): VAE, latent DiT, trajectory, and its size presets.

Shapes it fixes (letters as in worldpilot/types.py):
  per-view latent grid   (latent_grid, latent_grid, latent_channels)      8 x 8 x 4 by default
  latent tokens          Nz = num_views * (latent_grid / patch)^2          2 * 4 * 4 = 32
  latent token width     Cz = patch^2 * latent_channels                    2 * 2 * 4 = 16
  trajectory             (Tw, Aw) = (traj_len, action_dim)                 16 x dataset action width
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from worldpilot.config import FlowConfig


@dataclass(frozen=True)
class WamConfig:
    # observation
    num_views: int = 2
    image_size: int = 64
    state_dim: int = 8  # S; 0 = no state token
    # conv VAE: one stride-2 stage per entry of vae_channels; 64 / 2^3 = 8
    vae_channels: tuple[int, ...] = (16, 32, 64)
    latent_channels: int = 4
    kl_weight: float = 1e-3  # beta of the KL term (per latent element, vs per-pixel MSE)
    # latent DiT
    patch: int = 2  # latent-grid patch flattened into one token
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    text_vocab: int = 2048  # hashed bag-of-words-and-trigrams vocabulary (id 0 = padding)
    text_len: int = 28  # words then trigrams: a 15-word instruction fills it
    # what it predicts
    future_offset: int = 10  # the future-scene latent is this many frames ahead
    traj_len: int = 16  # Tw (Cosmos Policy's LIBERO chunk)
    action_dim: int = 5  # Aw (= the dataset's action width)
    action_free: bool = False  # Cosmos-Predict analogue: future latent only, no trajectory
    action_weight: float = 1.0  # weight of the trajectory term in the joint flow loss
    # "clean": unit weight on the clean prediction (every noise level counts alike; the latent is read off
    # early steps); "velocity": FlowMatching.loss's w(tau) = 1/(1-tau)^2, the velocity-space MSE
    loss_weighting: str = "clean"
    num_steps: int = 5  # default denoising steps
    flow: FlowConfig = field(default_factory=lambda: FlowConfig(num_steps=5))
    # the null-information control (`wam-control --control null`): Z = the current frame's latent, Ã = the post-training
    # data's mean action chunk; the same weights, shapes and image path, none of the prediction
    null_information: bool = False

    def __post_init__(self):
        if isinstance(self.vae_channels, list):  # from JSON
            object.__setattr__(self, "vae_channels", tuple(self.vae_channels))
        if isinstance(self.flow, dict):
            object.__setattr__(self, "flow", FlowConfig(**self.flow))
        for name in ("num_views", "image_size", "latent_channels", "patch", "width", "depth", "heads", "text_vocab",
                     "text_len", "future_offset", "traj_len", "action_dim", "num_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"WamConfig.{name}: expected >= 1, found {getattr(self, name)}")
        if self.state_dim < 0:
            raise ValueError(f"WamConfig.state_dim: expected >= 0, found {self.state_dim}")
        if self.loss_weighting not in ("clean", "velocity"):
            raise ValueError(f"WamConfig.loss_weighting: expected 'clean' or 'velocity', found {self.loss_weighting!r}")
        if not self.vae_channels:
            raise ValueError("WamConfig.vae_channels: expected at least one stage")
        down = 2 ** len(self.vae_channels)
        if self.image_size % down:
            raise ValueError(f"WamConfig.image_size ({self.image_size}) must be divisible by 2^{len(self.vae_channels)}"
                             f" = {down} (one halving per vae_channels stage)")
        if self.latent_grid % self.patch:
            raise ValueError(f"WamConfig.patch ({self.patch}) must divide the latent grid ({self.latent_grid})")
        if self.width % self.heads:
            raise ValueError(f"WamConfig.width ({self.width}) must be divisible by heads ({self.heads})")

    @property
    def latent_grid(self) -> int:
        return self.image_size // 2 ** len(self.vae_channels)

    @property
    def tokens_per_view(self) -> int:
        return (self.latent_grid // self.patch) ** 2

    @property
    def num_tokens(self) -> int:  # Nz
        return self.num_views * self.tokens_per_view

    @property
    def token_dim(self) -> int:  # Cz
        return self.patch * self.patch * self.latent_channels

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> WamConfig:
        from worldpilot.wam.common import config_from_dict

        return config_from_dict(WamConfig, d)


# DiT_models-style size table: only the latent DiT and the VAE widths change
WAM_SIZES: dict[str, dict] = {
    "tiny": {"vae_channels": (16, 32, 64), "width": 128, "depth": 4, "heads": 4},
    "small": {"vae_channels": (64, 128, 128), "width": 256, "depth": 6, "heads": 8},
}


def make_wam_config(size: str = "tiny", **overrides) -> WamConfig:
    if size not in WAM_SIZES:
        raise ValueError(f"WAM size: expected one of {sorted(WAM_SIZES)}, found {size!r}")
    return WamConfig(**{**WAM_SIZES[size], **overrides})

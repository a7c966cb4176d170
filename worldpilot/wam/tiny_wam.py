"""TinyWAM: the embedded world-action model W_phi — conv VAE + latent DiT, and its checkpoint format.

Reads in data-flow order (paper section 3.2, docs/design.md §1):

    images (B, V, 64, 64, 3) -> VAE mean -> scaled latent grids -> tokens Z_now (B, Nz, Cz)
    instruction -> hashed bag of words and trigrams;  state -> normalized with the WAM's own statistics
    noise (B, Nz*Cz + Tw*Aw) --Euler, `steps` steps, shared FlowMatching--> (Z_future, Ã)
    Z = the clean prediction after denoising step `latent_step`;  Ã unnormalized to raw action units

`predict` takes raw (dataset-unit) state in `obs.state`; normalization statistics, the latent shift
and scale all live in the checkpoint as buffers, so the checkpoint hash covers them.

Checkpoint directory:  model.safetensors (weights + buffers)  wam.json {format, config, step, hash,
stats, latent_scale, extra}. `load_wam(dir)` rebuilds the model from the directory alone.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from worldpilot.fileio import atomic_write, read_format_json, sha256_file, write_json
from worldpilot.model.flow_matching import FlowMatching
from worldpilot.types import Observation, ShapeError, WamPrior
from worldpilot.wam.common import FORMAT, WamCheckpointError, is_remote, noise_seed  # noqa: F401 - re-exported
from worldpilot.wam.config import WamConfig
from worldpilot.wam.dit import LatentDiT
from worldpilot.wam.vae import ConvVAE

_STD_FLOOR = 1e-3  # a constant action/state dimension is passed through (std -> 1)


def tokenize(instructions: list[str], vocab: int, length: int) -> torch.Tensor:
    """Hashed bag of words and word trigrams -> crc32 % (vocab - 1) + 1, 0-padded, (B, length).

    Words alone make "stack the red block on the blue block" and its reverse the same bag; the trigrams
    ("red block on" against "blue block on") tell them apart at the cost of a few more ids.
    """
    ids = torch.zeros(len(instructions), length, dtype=torch.long)
    for b, text in enumerate(instructions):
        words = re.findall(r"[a-z0-9]+", text.lower())
        grams = words + [" ".join(words[i:i + 3]) for i in range(len(words) - 2)]
        for j, w in enumerate(grams[:length]):
            ids[b, j] = zlib.crc32(w.encode()) % (vocab - 1) + 1
    return ids


class TinyWAM(nn.Module):
    def __init__(self, cfg: WamConfig):
        super().__init__()
        self.cfg = cfg
        self.vae = ConvVAE(cfg.vae_channels, cfg.latent_channels)
        self.dit = LatentDiT(cfg)
        self.flow = FlowMatching(cfg.flow)
        s, a, c = max(cfg.state_dim, 1), cfg.action_dim, cfg.latent_channels
        self.register_buffer("state_mean", torch.zeros(s))
        self.register_buffer("state_std", torch.ones(s))
        self.register_buffer("action_mean", torch.zeros(a))
        self.register_buffer("action_std", torch.ones(a))
        self.register_buffer("latent_shift", torch.zeros(c))  # per-channel mean of the VAE means
        self.register_buffer("latent_scale", torch.ones(()))  # their std: scaled latents have ~unit variance
        self.hash: str | None = None  # sha256 of model.safetensors once saved or loaded

    # ---- normalization (statistics are checkpoint artifacts) ------------------------------------------------
    def set_stats(self, state_mean, state_std, action_mean, action_std):
        for name, v in (("state_mean", state_mean), ("state_std", state_std), ("action_mean", action_mean),
                        ("action_std", action_std)):
            buf = getattr(self, name)
            v = torch.as_tensor(v, dtype=torch.float32).reshape(-1)
            if name.startswith("state") and self.cfg.state_dim == 0:
                continue
            if v.shape != buf.shape:
                raise ShapeError(f"TinyWAM.set_stats: {name} expected shape {tuple(buf.shape)}, found {tuple(v.shape)}")
            if name.endswith("std"):
                v = torch.where(v < _STD_FLOOR, torch.ones_like(v), v)
            buf.copy_(v)

    def normalize_state(self, state: torch.Tensor | None) -> torch.Tensor | None:
        if state is None or self.cfg.state_dim == 0:
            return None
        if state.shape[-1] != self.cfg.state_dim:
            raise ShapeError(f"TinyWAM: state expected width {self.cfg.state_dim}, found {tuple(state.shape)}")
        return (state.float() - self.state_mean) / self.state_std

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_mean) / self.action_std

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    # ---- VAE side: images <-> latent tokens -----------------------------------------------------------------
    def _check_images(self, images: torch.Tensor):
        v, s = self.cfg.num_views, self.cfg.image_size
        if images.ndim != 5 or tuple(images.shape[1:]) != (v, s, s, 3) or images.dtype != torch.uint8:
            raise ShapeError(f"TinyWAM: images expected (B, {v}, {s}, {s}, 3) uint8, found {tuple(images.shape)} "
                             f"{images.dtype}")

    def encode_grid(self, images: torch.Tensor) -> torch.Tensor:
        """(B, V, H, W, 3) uint8 -> scaled latent grids (B, V, C, h, w), deterministic (posterior mean)."""
        b, v = images.shape[:2]
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1.0  # (B V, 3, H, W) in [-1, 1]
        mu, _ = self.vae.encode(x)  # (B V, C, h, w)
        mu = (mu - self.latent_shift.view(1, -1, 1, 1)) / self.latent_scale
        return mu.view(b, v, *mu.shape[1:])

    def grid_to_tokens(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, V, C, h, w) -> (B, V * (h/p)(w/p), p*p*C); tokens view-major, patches row-major, (py, px, c) inside."""
        b, v, c, h, w = grid.shape
        p = self.cfg.patch
        t = grid.view(b, v, c, h // p, p, w // p, p).permute(0, 1, 3, 5, 4, 6, 2)  # (B, V, h/p, w/p, p, p, C)
        return t.reshape(b, v * (h // p) * (w // p), p * p * c)

    def tokens_to_grid(self, tokens: torch.Tensor) -> torch.Tensor:
        """Inverse of grid_to_tokens: (B, Nz, Cz) -> (B, V, C, h, w)."""
        cfg, b = self.cfg, tokens.shape[0]
        p, g, c = cfg.patch, cfg.latent_grid, cfg.latent_channels
        if tokens.ndim != 3 or tuple(tokens.shape[1:]) != (cfg.num_tokens, cfg.token_dim):
            raise ShapeError(f"TinyWAM: latent expected (B, {cfg.num_tokens}, {cfg.token_dim}), "
                             f"found {tuple(tokens.shape)}")
        t = tokens.reshape(b, cfg.num_views, g // p, g // p, p, p, c).permute(0, 1, 6, 2, 4, 3, 5)
        return t.reshape(b, cfg.num_views, c, g, g)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(B, V, H, W, 3) uint8 -> latent tokens (B, Nz, Cz), the same space as WamPrior.latent."""
        self._check_images(images)
        return self.grid_to_tokens(self.encode_grid(images))

    @torch.no_grad()
    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Latent tokens (B, Nz, Cz) -> images (B, V, H, W, 3) uint8 (the `decoded-image` preset)."""
        grid = self.tokens_to_grid(latent.float())  # (B, V, C, h, w)
        b, v = grid.shape[:2]
        z = grid.flatten(0, 1) * self.latent_scale + self.latent_shift.view(1, -1, 1, 1)
        x = self.vae.decode(z)  # (B V, 3, H, W) in ~[-1, 1]
        img = ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1)
        return img.reshape(b, v, *img.shape[1:])

    # ---- DiT side: joint denoising --------------------------------------------------------------------------
    def noise_dim(self, with_actions: bool | None = None) -> int:
        """Width of the packed noise vector: future latent, then (with actions) the trajectory."""
        cfg = self.cfg
        with_actions = not cfg.action_free if with_actions is None else with_actions
        return cfg.num_tokens * cfg.token_dim + (cfg.traj_len * cfg.action_dim if with_actions else 0)

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        cfg, b = self.cfg, x.shape[0]
        n = cfg.num_tokens * cfg.token_dim
        z = x[:, :n].reshape(b, cfg.num_tokens, cfg.token_dim)
        a = x[:, n:].reshape(b, cfg.traj_len, cfg.action_dim) if x.shape[1] > n else None
        return z, a

    @staticmethod
    def _pack(z: torch.Tensor, a: torch.Tensor | None) -> torch.Tensor:
        return z.flatten(1) if a is None else torch.cat([z.flatten(1), a.flatten(1)], dim=1)

    def indexed_noise(self, indices, seed: int, with_actions: bool | None = None) -> torch.Tensor:
        """(B, noise_dim) noise, each row from its own generator seeded by (seed, frame index)."""
        n = self.noise_dim(with_actions)
        rows = [torch.randn(n, generator=torch.Generator().manual_seed(noise_seed(seed, i))) for i in indices]
        return torch.stack(rows).to(self.state_mean.device)

    @torch.no_grad()
    def sample(self, z_now: torch.Tensor, text: torch.Tensor, state: torch.Tensor | None, noise: torch.Tensor,
               steps: int, latent_step: int, stop_step: int | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Euler-integrate the joint flow from `noise` (B, noise_dim(with_actions)); the trajectory is
        denoised iff the noise has its columns. Returns (Z after step `latent_step`, normalized Ã | None).
        `stop_step` = k < steps: only k of the `steps` steps run; Ã is the clean prediction after step k and Z the
        one after step min(latent_step, k) (k = steps, or None: the whole schedule)."""
        if not 1 <= latent_step <= steps:
            raise ValueError(f"TinyWAM: latent_step must be in 1..steps ({steps}), found {latent_step}")
        stop = steps if stop_step is None else stop_step  # the range is checked by FlowMatching.euler
        latent_step = min(latent_step, stop)
        taken = {}

        def predict_clean(x, tau):
            x_z, x_a = self._split(x)
            return self._pack(*self.dit(z_now, text, state, x_z, tau, x_a))

        def on_step(i, clean):
            if i == latent_step:
                taken["z"] = self._split(clean)[0]

        x = self.flow.euler(predict_clean, noise, steps, on_step=on_step, stop_after=stop)
        z_final, a_final = self._split(x)  # (B, Nz, Cz), (B, Tw, Aw) | None
        return (z_final if latent_step == stop else taken["z"]), a_final

    @torch.no_grad()
    def predict(self, obs: Observation, steps: int = 5, latent_step: int = 5, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, decode: bool = False, stop_step: int | None = None) -> WamPrior:
        """The WAM prior for a batch of observations (obs.state in raw dataset units, or None).

        Z is the clean latent prediction after denoising step `latent_step` (1..steps; = steps: the final
        sample). `noise` (B, noise_dim()) overrides `generator` (precompute passes per-frame noise).
        `stop_step` = k: the WAM runs only its first k denoising steps (cheaper online priors, `sample`).
        """
        self._check_images(obs.images)
        dev, b, n = self.state_mean.device, obs.batch_size, self.noise_dim()
        z_now = self.encode(obs.images.to(dev))  # (B, Nz, Cz)
        text = tokenize(obs.instruction, self.cfg.text_vocab, self.cfg.text_len).to(dev)  # (B, Lt)
        state = self.normalize_state(None if obs.state is None else obs.state.to(dev))  # (B, S) | None
        if noise is None:
            noise = torch.randn(b, n, generator=generator)
        elif tuple(noise.shape) != (b, n):
            raise ShapeError(f"TinyWAM.predict: noise expected ({b}, {n}), found {tuple(noise.shape)}")
        if self.cfg.null_information:  # the control: the present as the future, the mean chunk as the trajectory
            traj = None if self.cfg.action_free else torch.zeros(b, self.cfg.traj_len, self.cfg.action_dim, device=dev)
            return WamPrior(latent=z_now.contiguous(),
                            trajectory=None if traj is None else self.unnormalize_action(traj).contiguous(),
                            image=self.decode(z_now) if decode else None)
        latent, traj = self.sample(z_now, text, state, noise.to(dev, torch.float32), steps, latent_step, stop_step)
        return WamPrior(latent=latent.contiguous(),
                        trajectory=None if traj is None else self.unnormalize_action(traj).contiguous(),
                        image=self.decode(latent) if decode else None)


# ---- checkpoint ---------------------------------------------------------------------------------------------


def save_wam(directory: str | Path, wam: TinyWAM, step: int = 0, extra: dict | None = None) -> str:
    """Write model.safetensors then wam.json (last, so a crash never leaves a loadable half); returns the hash."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in wam.state_dict().items()}
    # the null control's file says so: its hash (which caches and policies record) is not its source WAM's
    meta = {"format": FORMAT, **({"control": "null"} if wam.cfg.null_information else {})}
    atomic_write(directory / "model.safetensors", lambda tmp: save_file(tensors, str(tmp), metadata=meta))
    digest = sha256_file(directory / "model.safetensors")
    write_json(directory / "wam.json", {
        "format": FORMAT,
        "config": wam.cfg.to_dict(),
        "step": int(step),
        "hash": digest,
        "stats": {k: getattr(wam, k).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")},
        "latent_shift": wam.latent_shift.tolist(),
        "latent_scale": float(wam.latent_scale),
        "shapes": {"latent": [wam.cfg.num_tokens, wam.cfg.token_dim],
                   "trajectory": None if wam.cfg.action_free else [wam.cfg.traj_len, wam.cfg.action_dim]},
        "extra": extra or {},
    })
    wam.hash = digest
    return digest


def read_wam_json(directory: str | Path) -> dict:
    return read_format_json(Path(directory) / "wam.json", FORMAT, WamCheckpointError,
                            f"is {directory} a WAM directory? `worldpilot train-wam` writes one")


def load_wam(directory: str | Path, device: str | torch.device = "cpu", frozen: bool = True):
    """Rebuild a WAM from its directory (a TinyWAM, or a FeatureWAM when wam.json's 'kind' is 'feature'); verifies
    the weights' sha256. frozen: eval() + requires_grad False. A ws:// or wss:// address instead of a directory
    gives a `RemoteWam` (wam/remote.py): the WAM a `worldpilot serve-wam` process serves there; a cosmos-bridge://
    address a `CosmosBridgeWam` (wam/cosmos_bridge.py): the release's Cosmos server there."""
    if isinstance(directory, str) and directory.startswith("cosmos-bridge://"):
        from worldpilot.wam.cosmos_bridge import CosmosBridgeWam

        return CosmosBridgeWam(directory)
    if is_remote(directory):
        from worldpilot.wam.remote import RemoteWam

        return RemoteWam(directory)
    directory = Path(directory)
    meta = read_wam_json(directory)
    weights = directory / "model.safetensors"
    if not weights.is_file():
        raise WamCheckpointError(f"{weights}: not found")
    digest = sha256_file(weights)
    if digest != meta["hash"]:
        raise WamCheckpointError(f"{weights}: sha256 {digest[:12]}… does not match wam.json's {meta['hash'][:12]}… "
                                 "(file damaged or replaced)")
    state = load_file(str(weights))
    kind = meta.get("kind", "vae")
    if kind == "feature":  # the feature-space WAM (feature_wam.py): the default kind
        from worldpilot.wam.feature_wam import build_feature_wam

        wam = build_feature_wam(meta, state, directory)
        return _finish(wam, digest, device, frozen)
    if kind != "vae":
        raise WamCheckpointError(f"{directory / 'wam.json'}: field 'kind' is {kind!r}; expected 'vae' or 'feature'")
    wam = TinyWAM(WamConfig.from_dict(meta["config"]))
    expected = set(wam.state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise WamCheckpointError(f"{weights}: missing tensors {missing[:5]}, unexpected {unexpected[:5]}")
    wam.load_state_dict(state)
    return _finish(wam, digest, device, frozen)


def _finish(wam, digest: str, device, frozen: bool):
    wam.hash = digest
    wam.to(device)
    if frozen:
        wam.eval().requires_grad_(False)
    return wam

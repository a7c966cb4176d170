"""FeatureWAM: a world-action model that predicts in a pretrained encoder's feature space (the default kind).

Learned from DINO-WM (predict the future in a frozen pretrained feature space; never learn perception from
scratch) and from Cosmos Policy (a pretrained perception model post-trained with actions, sampled
deterministically, competent enough to act alone). Reads in data-flow order:

    images, instruction, proprio -> the grounded image-language encoder (frozen, pretrained under the corpus's
        camera / light / background randomization) -> EncoderOutput e
    e -> world tokens Z_now (B, Nz, Cz): per view the 8x8 feature grid average-pooled to 4x4 (16 tokens of C = 64),
        plus one geometry token (the encoder's 14 target / goal offsets, zero-padded to C); standardized per
        (token, channel) with statistics of the post-training frames (checkpoint buffers)
    Z = Z_now + Delta(Z_now, instruction, state): the predicted world tokens `future_offset` frames ahead
        (a small transformer, zero-initialized: untrained it is the copy-current baseline)
    Ã, trajectory "inverse" (v4, a world-action model): inverse dynamics on the world model's own prediction,
        Ã = InverseDynamics(Z_now, Z, instruction, state), trained on the predictor's predictions for the
        demonstrations (what it reads at run time); the predictor also learns from an action-free corpus
    Ã, trajectory "policy" (v3): a separate action model, a World Pilot `baseline` policy on the same frozen
        encoder trained with the policy's recipe (kicked demonstrations, lead weighting, EMA); sampled
        deterministically: "mean" is the head's clean prediction at tau = 0 from zero noise (one head call, the
        conditional mean E[A | o]); "euler" the whole flow from zero noise

The instruction reaches both parts through the encoder's own language path (its FiLM-conditioned CNN and text
tokens), not a bag of words. With `null_information` the same checkpoint stands for the null-information control
(`full@null-wam`): Z is the current frame's tokens and Ã the post-training data's mean action chunk.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from worldpilot.config import ModelConfig
from worldpilot.data.normalize import ACTION_KEY, STATE_KEY, Normalizer
from worldpilot.fileio import atomic_write, sha256_file, write_json
from worldpilot.types import Observation, ShapeError, WamPrior
from worldpilot.wam.common import FORMAT, WamCheckpointError, config_from_dict, noise_seed

KIND = "feature"
GEOMETRY_DIM = 14  # = model.backbone.GEOMETRY_DIM
TRAJ_SAMPLING = ("mean", "euler")
# where Ã comes from: "policy", a separate action model (a `baseline` policy on the same encoder, v3); "inverse",
# the world model itself (inverse dynamics on its own predicted future, trained on its predictions, v4)
TRAJECTORY_SOURCES = ("policy", "inverse")


@dataclass(frozen=True)
class FeatureWamConfig:
    num_views: int = 2
    image_size: int = 64
    state_dim: int = 8
    action_dim: int = 5  # Aw = the policy action model's A
    traj_len: int = 10  # Tw = the action model's horizon K, at the control rate
    future_offset: int = 10  # Z is the world tokens this many frames ahead
    grid: int = 8  # the encoder's feature grid per view
    pool: int = 2  # average-pooled by this factor: (grid / pool)^2 tokens per view
    feature_channels: int = 64  # C of the encoder's features = Cz
    width: int = 128  # the world predictor
    depth: int = 2
    heads: int = 4
    traj_sampling: str = "mean"
    euler_steps: int = 4
    num_steps: int = 1  # what caches record as the WAM's denoising steps (the trajectory is one head call)
    action_free: bool = False
    null_information: bool = False  # the control: Z = Z_now, Ã = the mean action chunk
    trajectory: str = "policy"  # TRAJECTORY_SOURCES
    inverse_width: int = 512  # the inverse-dynamics readout ("inverse" only): hidden width, layers,
    inverse_depth: int = 2  # and the channels each token is projected to
    inverse_channels: int = 16

    def __post_init__(self):
        if self.trajectory not in TRAJECTORY_SOURCES:
            raise ValueError(f"FeatureWamConfig.trajectory: expected one of {TRAJECTORY_SOURCES}, "
                             f"found {self.trajectory!r}")
        if self.traj_sampling not in TRAJ_SAMPLING:
            raise ValueError(f"FeatureWamConfig.traj_sampling: expected one of {TRAJ_SAMPLING}, "
                             f"found {self.traj_sampling!r}")
        if self.grid % self.pool:
            raise ValueError(f"FeatureWamConfig.pool ({self.pool}) must divide the encoder grid ({self.grid})")
        if self.feature_channels < GEOMETRY_DIM:
            raise ValueError(f"FeatureWamConfig.feature_channels: expected >= {GEOMETRY_DIM} (the geometry token), "
                             f"found {self.feature_channels}")
        if self.width % self.heads:
            raise ValueError(f"FeatureWamConfig.width ({self.width}) must be divisible by heads ({self.heads})")
        for name in ("future_offset", "traj_len", "action_dim", "depth", "euler_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"FeatureWamConfig.{name}: expected >= 1, found {getattr(self, name)}")

    @property
    def num_tokens(self) -> int:  # Nz
        return self.num_views * (self.grid // self.pool) ** 2 + 1

    @property
    def token_dim(self) -> int:  # Cz
        return self.feature_channels

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> FeatureWamConfig:
        return config_from_dict(FeatureWamConfig, d)


def world_tokens(e, pool: int) -> torch.Tensor:
    """EncoderOutput -> raw world tokens (B, V * (G / pool)^2 + 1, C): pooled feature cells view-major, row-major,
    then the geometry token (the 14 offsets, zero-padded to C)."""
    f = e.features.float()  # (B, V, C, G, G)
    b, v, c = f.shape[:3]
    cells = F.avg_pool2d(f.flatten(0, 1), pool).flatten(2).transpose(1, 2)  # (B V, g*g, C)
    geo = F.pad(e.geometry.float(), (0, c - e.geometry.shape[-1]))[:, None]  # (B, 1, C)
    return torch.cat([cells.reshape(b, -1, c), geo], dim=1)


class WorldPredictor(nn.Module):
    """Z_now (B, Nz, Cz) standardized + the instruction (pooled encoder text) + the state -> Z (B, Nz, Cz)."""

    def __init__(self, cfg: FeatureWamConfig, text_width: int):
        super().__init__()
        w, nz, cz = cfg.width, cfg.num_tokens, cfg.token_dim
        self.inp = nn.Linear(cz, w)
        self.pos = nn.Parameter(torch.randn(nz, w) * 0.02)
        self.cond = nn.Linear(text_width + max(cfg.state_dim, 0), w)
        layer = nn.TransformerEncoderLayer(w, cfg.heads, 2 * w, dropout=0.0, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, cz)
        nn.init.zeros_(self.out.weight)  # untrained: Z = Z_now, the copy-current baseline
        nn.init.zeros_(self.out.bias)

    def forward(self, z_now: torch.Tensor, text: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        cond = text if state is None else torch.cat([text, state], dim=-1)
        x = torch.cat([self.cond(cond)[:, None], self.inp(z_now) + self.pos], dim=1)  # (B, 1 + Nz, w)
        x = self.norm(self.blocks(x))[:, 1:]  # (B, Nz, w)
        return z_now + self.out(x)  # (B, Nz, Cz)


class InverseDynamics(nn.Module):
    """Ã from the world model: (Z_now, the predicted Z, instruction, state) -> the normalized action chunk (B, K, A)
    that takes the scene from Z_now toward Z. Every token of both sets is projected to a few channels (one linear
    map shared by the tokens), the two sets flattened with the condition into an MLP: an inverse-dynamics readout
    that costs a tenth of the world predictor, so that it trains on its cached predictions in minutes on a CPU."""

    def __init__(self, cfg: FeatureWamConfig, text_width: int):
        super().__init__()
        w, nz, c = cfg.inverse_width, cfg.num_tokens, cfg.inverse_channels
        self.squeeze = nn.Linear(cfg.token_dim, c)
        layers, width = [], 2 * nz * c + text_width + max(cfg.state_dim, 0)
        for _ in range(cfg.inverse_depth):
            layers += [nn.Linear(width, w), nn.LayerNorm(w), nn.GELU()]
            width = w
        self.mlp = nn.Sequential(*layers, nn.Linear(w, cfg.traj_len * cfg.action_dim))
        self.shape = (cfg.traj_len, cfg.action_dim)

    def forward(self, z_now: torch.Tensor, z_future: torch.Tensor, text: torch.Tensor,
                state: torch.Tensor | None) -> torch.Tensor:
        parts = [self.squeeze(z_now).flatten(1), self.squeeze(z_future).flatten(1), text]
        x = torch.cat(parts if state is None else [*parts, state], dim=-1)
        return self.mlp(x).view(-1, *self.shape)  # (B, K, A) normalized action units


def pooled_text(e) -> torch.Tensor:
    """(B, dt) the mean of the encoder's instruction token states (its language path)."""
    m = e.text_mask.unsqueeze(-1).float()
    return (e.text.float() * m).sum(1) / m.sum(1).clamp_min(1.0)


class FeatureWAM(nn.Module):
    kind = KIND

    def __init__(self, cfg: FeatureWamConfig, policy_cfg: ModelConfig, normalizer: Normalizer):
        super().__init__()
        from worldpilot.model.world_pilot import WorldPilot

        if policy_cfg.needs_prior:
            raise ValueError(f"FeatureWAM: the action model must read no prior (preset 'baseline'), found preset "
                             f"{policy_cfg.preset!r}")
        if (policy_cfg.action_horizon, policy_cfg.action_dim) != (cfg.traj_len, cfg.action_dim):
            raise ValueError(f"FeatureWAM: the action model's (K, A) = {(policy_cfg.action_horizon, policy_cfg.action_dim)}"
                             f" must equal the config's (traj_len, action_dim) = {(cfg.traj_len, cfg.action_dim)}")
        self.cfg, self.policy_cfg, self.normalizer = cfg, policy_cfg, normalizer
        self.policy = WorldPilot(policy_cfg)
        self.world = WorldPredictor(cfg, policy_cfg.backbone.text_width)
        if cfg.trajectory == "inverse":  # the policy then only lends its encoder (its head stays untrained, unused)
            self.inverse = InverseDynamics(cfg, policy_cfg.backbone.text_width)
        self.register_buffer("z_mean", torch.zeros(cfg.num_tokens, cfg.token_dim))
        self.register_buffer("z_std", torch.ones(cfg.num_tokens, cfg.token_dim))
        self.register_buffer("mean_chunk", torch.zeros(cfg.traj_len, cfg.action_dim))  # raw units (the control)
        self.hash: str | None = None

    # ---- the encoder side ---------------------------------------------------------------------------------
    def _check_images(self, images: torch.Tensor):
        v, s = self.cfg.num_views, self.cfg.image_size
        if images.ndim != 5 or tuple(images.shape[1:]) != (v, s, s, 3) or images.dtype != torch.uint8:
            raise ShapeError(f"FeatureWAM: images expected (B, {v}, {s}, {s}, 3) uint8, found {tuple(images.shape)} "
                             f"{images.dtype}")

    def normalize_state(self, raw: torch.Tensor | None) -> torch.Tensor | None:
        if raw is None or not self.cfg.state_dim:
            return None
        if raw.shape[-1] != self.cfg.state_dim:
            raise ShapeError(f"FeatureWAM: state expected width {self.cfg.state_dim}, found {tuple(raw.shape)}")
        return torch.from_numpy(self.normalizer.normalize(STATE_KEY, raw.detach().cpu().float().numpy())).to(raw.device)

    def standardize(self, tokens: torch.Tensor) -> torch.Tensor:
        return (tokens - self.z_mean) / self.z_std

    def encode(self, obs: Observation):
        """-> (EncoderOutput, the standardized current world tokens Z_now (B, Nz, Cz), the normalized state)."""
        self._check_images(obs.images)
        dev = self.z_mean.device
        raw = None if obs.state is None else obs.state.to(dev).float()
        enc = self.policy.backbone.encoder
        e = enc(obs.images.to(dev), obs.instruction, raw if enc.hand_dim else None)
        return e, self.standardize(world_tokens(e, self.cfg.pool)), self.normalize_state(raw)

    def predict_world(self, e, z_now: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        if self.cfg.null_information:
            return z_now
        return self.world(z_now, pooled_text(e), state)

    # ---- the action side ----------------------------------------------------------------------------------
    def trajectory(self, obs: Observation, e, state: torch.Tensor | None, z_now: torch.Tensor | None = None,
                   z_future: torch.Tensor | None = None) -> torch.Tensor:
        """(B, Tw, Aw) raw action units, deterministic (no noise is drawn). With trajectory "inverse" it reads the
        world tokens now and predicted (`z_now`, `z_future`)."""
        b, cfg = obs.batch_size, self.cfg
        if cfg.null_information:
            return self.mean_chunk.expand(b, -1, -1).clone()
        if cfg.trajectory == "inverse":
            a = self.inverse(z_now, z_future, pooled_text(e), state)
            return torch.from_numpy(self.normalizer.unnormalize(ACTION_KEY, a.float().cpu().numpy())).to(a.device)
        p = self.policy
        o = Observation(obs.images.to(e.features.device), obs.instruction, state, encoded=e)
        h, mask, prefix = p.context(o, WamPrior())
        x0 = torch.zeros(b, cfg.traj_len, cfg.action_dim, device=h.device)
        if cfg.traj_sampling == "mean":
            a = p.head(x0, torch.zeros(b, device=h.device), prefix, h, mask)  # the clean prediction at tau = 0
        else:
            a = p.flow.euler(lambda x, tau: p.head(x, tau, prefix, h, mask), x0, cfg.euler_steps)
        return torch.from_numpy(self.normalizer.unnormalize(ACTION_KEY, a.float().cpu().numpy())).to(h.device)

    # ---- the WAM interface (as TinyWAM's) -----------------------------------------------------------------
    def noise_dim(self, with_actions: bool | None = None) -> int:
        """Callers draw noise of this width; the feature WAM is deterministic and ignores it."""
        return self.cfg.traj_len * self.cfg.action_dim

    def indexed_noise(self, indices, seed: int, with_actions: bool | None = None) -> torch.Tensor:
        n = self.noise_dim()
        rows = [torch.randn(n, generator=torch.Generator().manual_seed(noise_seed(seed, i))) for i in indices]
        return torch.stack(rows).to(self.z_mean.device)

    @torch.no_grad()
    def predict(self, obs: Observation, steps: int = 1, latent_step: int = 1, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, decode: bool = False, stop_step: int | None = None) -> WamPrior:
        """The prior for a batch (obs.state in RAW dataset units): Z the predicted world tokens, Ã the action model's
        chunk. `steps`, `latent_step`, `generator`, `noise` and `stop_step` are accepted for TinyWAM's callers and do
        not change the result (deterministic)."""
        if decode:
            raise ValueError("FeatureWAM: it predicts encoder features, which have no image decoder; the "
                             "decoded-image preset needs a VAE WAM (`worldpilot train-wam --kind vae`)")
        e, z_now, state = self.encode(obs)
        latent = self.predict_world(e, z_now, state)
        traj = self.trajectory(obs, e, state, z_now, latent)
        return WamPrior(latent=latent.contiguous(), trajectory=traj.contiguous())

    def decode(self, latent: torch.Tensor):
        raise ValueError("FeatureWAM: no image decoder (the decoded-image preset needs `train-wam --kind vae`)")

    def as_null(self) -> FeatureWAM:
        """The null-information control of this WAM (same encoder, no prediction): a new module, weights shared."""
        out = FeatureWAM(dataclasses.replace(self.cfg, null_information=True), self.policy_cfg, self.normalizer)
        out.load_state_dict(self.state_dict())
        return out


# ---- checkpoint ---------------------------------------------------------------------------------------------


PRETRAINED_DIR = Path(__file__).resolve().parents[1] / "pretrained"
ENCODER_PREFIX = "policy.backbone.encoder."


def read_encoder(directory: Path) -> tuple[dict, dict]:
    """(weights, encoder.json) of a pretrained encoder directory, its sha256 checked (the format `pretrain-encoder`
    writes; read here so that loading a WAM does not import the trainer's package)."""
    import json

    meta = json.loads((directory / "encoder.json").read_text())
    path = directory / "encoder.safetensors"
    if sha256_file(path) != meta["files"]["encoder.safetensors"]:
        raise ValueError(f"{path}: sha256 differs from encoder.json (damaged or replaced)")
    return load_file(str(path)), meta


def save_feature_wam(directory: str | Path, wam: FeatureWAM, step: int = 0, extra: dict | None = None,
                     dtype: torch.dtype = torch.float32, encoder_ref: str | None = None) -> str:
    """model.safetensors (float tensors in `dtype`; float16 for the shipped WAM) then wam.json; -> the hash.

    `encoder_ref`: the name of a shipped encoder directory under worldpilot/pretrained holding exactly this WAM's
    encoder weights; they are then left out of model.safetensors and read from there (hash-checked) on load, so the
    shipped WAM does not carry a second copy of them."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = wam.state_dict()
    ref = None
    if encoder_ref is not None:
        weights, meta = read_encoder(PRETRAINED_DIR / encoder_ref)
        for k, v in weights.items():
            # (the policy trainer's EMA of a frozen tensor moves it by float rounding only)
            if not torch.allclose(v.float(), state[ENCODER_PREFIX + k].float(), rtol=1e-5, atol=1e-6):
                raise ValueError(f"save_feature_wam: encoder_ref {encoder_ref!r} holds other weights than this WAM's "
                                 f"encoder (tensor {k!r} differs)")
        ref = {"dir": encoder_ref, "sha256": meta["files"]["encoder.safetensors"]}
        state = {k: v for k, v in state.items() if not k.startswith(ENCODER_PREFIX)}
    tensors = {k: (v.to(dtype) if v.is_floating_point() else v).detach().contiguous().cpu()
               for k, v in state.items()}
    # the config rides in the file's metadata too, so the hash (what caches record) tells the null control apart
    # from the WAM whose weights it shares
    import json

    meta = {"format": FORMAT, "kind": KIND, "config": json.dumps(wam.cfg.to_dict(), sort_keys=True)}
    atomic_write(directory / "model.safetensors", lambda tmp: save_file(tensors, str(tmp), metadata=meta))
    digest = sha256_file(directory / "model.safetensors")
    write_json(directory / "wam.json", {
        "format": FORMAT, "kind": KIND, "config": wam.cfg.to_dict(), "policy": wam.policy_cfg.to_dict(),
        "normalizer": wam.normalizer.to_dict(), "step": int(step), "hash": digest,
        "stored_dtype": str(dtype).replace("torch.", ""), **({"encoder_ref": ref} if ref else {}),
        "shapes": {"latent": [wam.cfg.num_tokens, wam.cfg.token_dim],
                   "trajectory": [wam.cfg.traj_len, wam.cfg.action_dim]},
        "extra": extra or {}})
    wam.hash = digest
    return digest


def build_feature_wam(meta: dict, state: dict, where: Path) -> FeatureWAM:
    """The FeatureWAM of a wam.json (`meta`) and its tensors; raises WamCheckpointError naming the bad field."""
    try:
        cfg = FeatureWamConfig.from_dict(meta["config"])
        policy_cfg = ModelConfig.from_dict(meta["policy"])
        normalizer = Normalizer.from_dict(meta["normalizer"])
    except (KeyError, TypeError, ValueError) as e:
        raise WamCheckpointError(f"{where / 'wam.json'}: a feature WAM needs fields 'config', 'policy' and "
                                 f"'normalizer' that build ({type(e).__name__}: {e})") from e
    wam = FeatureWAM(cfg, policy_cfg, normalizer)
    ref = meta.get("encoder_ref")
    if ref is not None:  # a shipped WAM reads its encoder from the shipped encoder directory it names
        enc_dir = PRETRAINED_DIR / str(ref.get("dir"))
        try:
            weights, enc_meta = read_encoder(enc_dir)
        except Exception as e:  # noqa: BLE001 - any unreadable encoder gets the same advice
            raise WamCheckpointError(f"{where / 'wam.json'}: field 'encoder_ref' names {enc_dir}, which does not "
                                     f"load ({e}); reinstall the package or rebuild it with `make pretrained-wam`") from e
        if enc_meta["files"]["encoder.safetensors"] != ref.get("sha256"):
            raise WamCheckpointError(f"{where / 'wam.json'}: field 'encoder_ref' expects encoder sha256 "
                                     f"{str(ref.get('sha256'))[:12]}…, {enc_dir} has "
                                     f"{enc_meta['files']['encoder.safetensors'][:12]}…")
        state = {**state, **{ENCODER_PREFIX + k: v for k, v in weights.items()}}
    expected = set(wam.state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise WamCheckpointError(f"{where / 'model.safetensors'}: missing tensors {missing[:5]}, unexpected "
                                 f"{unexpected[:5]}")
    wam.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return wam

"""Frozen configuration dataclasses, one per component, and the named presets of paper tables 2-5.

Every ablation row is a preset of the same `ModelConfig` (docs/design.md §3); invariants are checked
in `__post_init__` so a bad combination fails where it is written, not deep inside a forward pass.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

ACTION_MODES = ("off", "token", "per-step", "flow-init", "raw")
LATENT_SOURCES = ("off", "latent", "decoded-image")
DROPOUT_MODES = ("independent", "joint", "per-batch")
LATENT_PROJS = ("mlp", "linear")
LATENT_RESIDUALS = ("pre-norm", "post-norm")
HEAD_BLOCKS = ("self+cross", "alternating")


@dataclass(frozen=True)
class BackboneConfig:
    """The VLA backbone that turns (images, instruction, state) into hidden states H (B, L, d)."""

    kind: str = "tiny"  # "tiny" | "hf"
    width: int = 128  # d, the width of H
    depth: int = 1  # fusion transformer layers (tiny)
    heads: int = 4
    num_views: int = 2
    image_size: int = 64
    patch: int = 8  # tiny image encoder: a CNN stem down to (image_size / patch)^2 tokens per view
    channels: tuple[int, ...] = (32, 48, 64)  # tiny: CNN widths, one stride-2 stage each (log2(patch) stages)
    text_width: int = 64  # tiny: width of the instruction encoder (the FiLM condition)
    pool_tokens: int = 4  # tiny: attention-pooled summary tokens per view (besides its 2 grounding tokens)
    text_vocab: int = 4096  # tiny: hashed word vocabulary
    text_len: int = 16  # tiny: max instruction tokens
    hand_state_dim: int = 0  # tiny: the grounded encoder's geometry heads also read the raw proprio state (its width;
    #                          0 = images and words only); set from the pretrained encoder, see docs/encoder.md
    encoder_path: str | None = None  # tiny: a grounded encoder from `worldpilot pretrain-encoder` to start from
    freeze_encoder: bool = False  # tiny: keep the (pretrained) encoder fixed; training then caches its outputs
    hf_path: str | None = None  # hf: local directory of a transformers VLM (Qwen3-VL first)
    freeze: bool = False  # freeze the backbone (it is trainable by default, part of theta)
    hf_dtype: str = "float32"  # hf: weight dtype ("float32" | "bfloat16")
    hf_attn: str = "sdpa"  # hf: attention implementation
    hf_grad_checkpointing: bool = False  # hf: trade compute for memory on big VLMs

    def __post_init__(self):
        if self.kind not in ("tiny", "hf"):
            raise ValueError(f"BackboneConfig.kind: expected 'tiny' or 'hf', found {self.kind!r}")
        if self.kind == "hf" and not self.hf_path:
            raise ValueError("BackboneConfig.hf_path: the 'hf' backbone needs a local model directory")
        if self.kind == "tiny":
            if self.width % self.heads:
                raise ValueError(f"BackboneConfig.width ({self.width}) must be divisible by heads ({self.heads})")
            if self.image_size % self.patch:
                raise ValueError(f"BackboneConfig.image_size ({self.image_size}) must be divisible by patch "
                                 f"({self.patch})")
            if self.patch < 2 or self.patch & (self.patch - 1):
                raise ValueError(f"BackboneConfig.patch: expected a power of two >= 2, found {self.patch}")
            if len(self.channels) != int(math.log2(self.patch)):
                raise ValueError(f"BackboneConfig.channels: expected {int(math.log2(self.patch))} widths for patch "
                                 f"{self.patch} (one per stride-2 stage), found {self.channels}")
            if any(c % 8 for c in self.channels) or self.text_width % 4:
                raise ValueError(f"BackboneConfig.channels must be multiples of 8 (GroupNorm) and text_width of 4, "
                                 f"found {self.channels} and {self.text_width}")
            object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))


@dataclass(frozen=True)
class SteeringConfig:
    """How the WAM prior enters the policy: Latent Steering (perception) and Action Steering (generator)."""

    latent: str = "latent"  # one of LATENT_SOURCES
    action: str = "token"  # one of ACTION_MODES
    latent_dim: int = 16  # Cz of the WAM latent
    heads: int = 4  # Latent Steering cross-attention heads
    dropout: float = 0.3  # condition dropout per sample, training only; dropped -> learned null embedding
    # "independent": each pathway draws its own mask (both priors present in (1 - p)^2 = 49 % of samples at 0.3);
    # "joint": one draw per sample drops both together, so 1 - p = 70 % of samples train the test regime (both);
    # "per-batch" (the authors' release): one draw per batch (under torch.distributed, rank 0's, broadcast: one per
    # global batch) drops both priors of every sample together, and a dropped or missing prior is removed, not
    # replaced by the null (H̄ = H, no token s), as the release does
    dropout_mode: str = "independent"
    # flow-init: the flow's source, in training and sampling, is b*Align_K(Ã) + (1-b)*eps with b = flow_init_tau
    flow_init_tau: float = 0.5
    trajectory_rate: float | None = None  # Align_K time grid: None stretches Tw over K (paper); r = WAM steps
    #                                       per policy step (1.0: same control rate, crop/pad in time)
    uncertainty_gate: bool = False  # a learned gate, fed the WAM's uncertainty (WamPrior.uncertainty), scales
    #                                 Latent Steering's residual and blends s toward its null; False: the paper
    max_prior_age: int = 0  # > 0: the prior's age in decisions (0 .. max - 1, WamPrior.age) is embedded and added
    #                         to its tokens, for a policy that reuses priors (train --stale-prior); 0: the paper
    # the release's choices (docs/libero.md, "The paper and the authors' release"); the defaults are the paper's:
    latent_proj: str = "mlp"  # f_dyn: "mlp" (Linear, GELU, Linear) or "linear" (one Linear, the release's projector)
    latent_positions: bool = True  # fixed sinusoidal positions on D (False: rho_fut alone, as the release's tokens)
    # "pre-norm": H̄ = H + CrossAttn(LN(H), LN(D)) (the paper's residual); "post-norm": H̄ = LN(H + CrossAttn(H, D)),
    # the release's VGGT-style fuser (post-LayerNorm residual, no norm on q or kv)
    latent_residual: str = "pre-norm"
    trajectory_steps: int = 0  # > 0: Ã truncated to its first N steps before Align_K (the release: 10); 0: all

    def __post_init__(self):
        if self.latent not in LATENT_SOURCES:
            raise ValueError(f"SteeringConfig.latent: expected one of {LATENT_SOURCES}, found {self.latent!r}")
        if self.action not in ACTION_MODES:
            raise ValueError(f"SteeringConfig.action: expected one of {ACTION_MODES}, found {self.action!r}")
        if not 0.0 <= self.flow_init_tau < 1.0:
            raise ValueError(f"SteeringConfig.flow_init_tau: expected in [0, 1), found {self.flow_init_tau}")
        if self.dropout_mode not in DROPOUT_MODES:
            raise ValueError(f"SteeringConfig.dropout_mode: expected one of {DROPOUT_MODES}, found "
                             f"{self.dropout_mode!r}")
        if self.latent_proj not in LATENT_PROJS:
            raise ValueError(f"SteeringConfig.latent_proj: expected one of {LATENT_PROJS}, found {self.latent_proj!r}")
        if self.latent_residual not in LATENT_RESIDUALS:
            raise ValueError(f"SteeringConfig.latent_residual: expected one of {LATENT_RESIDUALS}, found "
                             f"{self.latent_residual!r}")
        if not isinstance(self.trajectory_steps, int) or self.trajectory_steps < 0:
            raise ValueError(f"SteeringConfig.trajectory_steps: expected an integer >= 0, found "
                             f"{self.trajectory_steps!r}")
        if not 0.0 <= self.dropout <= 1.0:
            raise ValueError(f"SteeringConfig.dropout: expected a probability in [0, 1], found {self.dropout}")
        if not isinstance(self.max_prior_age, int) or self.max_prior_age < 0:
            raise ValueError(f"SteeringConfig.max_prior_age: expected an integer >= 0, found {self.max_prior_age!r}")


@dataclass(frozen=True)
class HeadConfig:
    """The flow-matching DiT action head g_theta."""

    width: int = 128
    depth: int = 3
    heads: int = 4
    num_queries: int = 8  # learned future-query tokens Q (32 in ABot-M0; fewer for CPU)
    use_state: bool = True  # state token u
    state_dropout: float = 0.0  # training only: replace u by a learned null per sample (GR00T's state dropout)
    # the first token of H̄ (tiny: the geometry token, after Latent Steering) joins tau in the adaLN condition of
    # every block, a direct path for "where the target is relative to the hand" (as Diffusion Policy's global
    # observation conditioning); off, the head reads the scene through cross-attention only. Measured on the tiny
    # default (recipe probe, 70 fresh scenes): 38/70 with it, 41/70 without, so it stays off by default
    cond_token: bool = False
    # training only: the chunk loss weighs its first `lead_steps` actions (those executed before the next replan)
    # `lead_weight` times the others, rescaled to a mean weight of 1 over the chunk; 1.0 is the paper's uniform
    # loss. The embedded demo uses 8 over 2 steps: 129/140 fresh scenes against 107/140 uniform (README)
    lead_weight: float = 1.0
    lead_steps: int = 2
    # "self+cross": every block self-attends, cross-attends to H̄ and runs its MLP, all adaLN-Zero (the paper's DiT);
    # "alternating": the release's DiT-B layout, one attention per block, cross to H̄ in even blocks and self in odd
    # ones, adaLN (shift, scale) before it and a plain LayerNorm before the MLP (GR00T's BasicTransformerBlock)
    block_layout: str = "self+cross"

    def __post_init__(self):
        if self.block_layout not in HEAD_BLOCKS:
            raise ValueError(f"HeadConfig.block_layout: expected one of {HEAD_BLOCKS}, found {self.block_layout!r}")
        if self.width % self.heads:
            raise ValueError(f"HeadConfig.width ({self.width}) must be divisible by heads ({self.heads})")
        if not 0.0 <= self.state_dropout <= 1.0:
            raise ValueError(f"HeadConfig.state_dropout: expected a probability in [0, 1], found {self.state_dropout}")
        if not self.lead_weight > 0:
            raise ValueError(f"HeadConfig.lead_weight: expected a positive weight, found {self.lead_weight}")
        if self.lead_steps < 1:
            raise ValueError(f"HeadConfig.lead_steps: expected >= 1, found {self.lead_steps}")


@dataclass(frozen=True)
class FlowConfig:
    """Flow-matching conventions (docs/design.md §2)."""

    num_steps: int = 4  # Euler steps at inference
    tau_alpha: float = 1.5  # Beta(alpha, beta) draws the flow time ...
    tau_beta: float = 1.0
    # ... for the noise level 1 - tau ("noise", as GR00T and pi0 apply Beta(1.5, 1): it favours noisy samples,
    # which the first Euler steps need) or for tau itself ("tau", which favours nearly clean samples)
    beta_on: str = "noise"
    min_one_minus_tau: float = 0.05  # clamp of (1 - tau) in w(tau) and in the velocity
    # training only: flow times (and noises) drawn per sample per forward pass, the head run on the batch repeated
    # that many times over one backbone pass (the release's repeated_diffusion_steps, 4); 1: the paper
    tau_draws: int = 1

    def __post_init__(self):
        if not isinstance(self.tau_draws, int) or self.tau_draws < 1:
            raise ValueError(f"FlowConfig.tau_draws: expected an integer >= 1, found {self.tau_draws!r}")
        if self.num_steps < 1:
            raise ValueError(f"FlowConfig.num_steps: expected >= 1, found {self.num_steps}")
        if self.beta_on not in ("noise", "tau"):
            raise ValueError(f"FlowConfig.beta_on: expected 'noise' or 'tau', found {self.beta_on!r}")
        if not 0 < self.min_one_minus_tau < 1:
            raise ValueError(f"FlowConfig.min_one_minus_tau: expected in (0, 1), found {self.min_one_minus_tau}")


@dataclass(frozen=True)
class ModelConfig:
    """The whole World Pilot policy. `preset` names the ablation row it came from."""

    preset: str = "full"
    action_dim: int = 5  # A
    action_horizon: int = 10  # K
    state_dim: int = 8  # S (0 = no state)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    steering: SteeringConfig = field(default_factory=SteeringConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    wam_only: bool = False  # execute Align_K(Ã) itself (Cosmos Policy analogue); no trainable policy

    def __post_init__(self):
        for name in ("action_dim", "action_horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name}: expected >= 1, found {getattr(self, name)}")
        if self.state_dim < 0:
            raise ValueError(f"ModelConfig.state_dim: expected >= 0, found {self.state_dim}")

    @property
    def needs_latent(self) -> bool:
        return self.steering.latent == "latent"

    @property
    def needs_trajectory(self) -> bool:
        return self.wam_only or self.steering.action != "off"

    @property
    def needs_image(self) -> bool:
        return self.steering.latent == "decoded-image"

    @property
    def needs_prior(self) -> bool:
        """Whether training needs the WAM's priors at all (`baseline` does not)."""
        return self.needs_latent or self.needs_trajectory or self.needs_image

    def to_dict(self) -> dict:
        """JSON-shaped: tuples become lists, so a saved config compares equal to a fresh one."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @staticmethod
    def from_dict(d: dict) -> ModelConfig:
        d = dict(d)
        known = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {sorted(unknown)} (known: {sorted(known)})")
        sub = {"backbone": BackboneConfig, "steering": SteeringConfig, "head": HeadConfig, "flow": FlowConfig}
        for k, cls in sub.items():
            if k in d and isinstance(d[k], dict):
                d[k] = cls(**d[k])
        return ModelConfig(**d)


# preset name -> (latent source, action mode, wam_only); docs/design.md §3
PRESETS: dict[str, tuple[str, str, bool]] = {
    "baseline": ("off", "off", False),
    "latent": ("latent", "off", False),
    "action": ("off", "token", False),
    "full": ("latent", "token", False),
    "latent-predict-only": ("latent", "off", False),  # same model; the prior comes from an action-free WAM
    "decoded-image": ("decoded-image", "token", False),
    "per-step": ("latent", "per-step", False),
    "flow-init": ("latent", "flow-init", False),
    "raw-prior": ("latent", "raw", False),
    "wam-only": ("off", "off", True),
}

# presets whose prior must come from the action-free WAM (paper table 3)
ACTION_FREE_PRESETS = ("latent-predict-only",)

# model sizes (DiT_models style): backbone width/depth, head width/depth
SIZES: dict[str, dict] = {
    # tiny: sized for ~500 training samples/s on one CPU core with the frozen encoder's feature cache
    "tiny": dict(backbone=dict(width=96, depth=0, heads=4), head=dict(width=96, depth=3, heads=4, num_queries=4)),
    "small": dict(backbone=dict(width=256, depth=4, heads=8), head=dict(width=256, depth=4, heads=8)),
}

# named variants of a preset, "<preset>@<variant>": the preset's pathways with these options over the size's (a
# variant may set the head's size too), the user's overrides last. docs/libero.md, "The paper and the authors' release"
RELEASE_LATENT_DIM = 16 * 28 * 28  # one token per camera: Cosmos's 16 x 28 x 28 future latent, flattened
VARIANTS: dict[str, tuple[str, dict]] = {
    # the authors' public release (ZefuLin/WorldPilot, examples/LIBERO/train_files/WorldPilot.yaml and the modules
    # it names): 2 latent tokens through one Linear and a post-LayerNorm cross-attention fuser (8 heads), Ã cut to
    # its first 10 steps, prior dropout 0.2 drawn once per global batch for both priors together, removing them, a
    # DiT-B head (width 768, 12 heads, 16 blocks alternating cross- and self-attention, 32 queries, no state token)
    # and 4 flow-time draws per forward pass. The optimizer's recipe is the trainer's (docs/libero.md)
    "full@release": ("full", dict(
        steering=dict(latent_dim=RELEASE_LATENT_DIM, heads=8, dropout=0.2, dropout_mode="per-batch",
                      latent_proj="linear", latent_positions=False, latent_residual="post-norm", trajectory_steps=10),
        head=dict(width=768, depth=16, heads=12, num_queries=32, block_layout="alternating", use_state=False),
        flow=dict(tau_draws=4),
        action_dim=7)),
}


def make_config(preset: str = "full", size: str = "tiny", **overrides) -> ModelConfig:
    """Build the ModelConfig of a named preset (config.PRESETS) or variant (config.VARIANTS, e.g. "full@release").
    `overrides` may set top-level fields, or sub-configs as dicts: make_config("full", action_dim=7,
    steering=dict(dropout=0.1), backbone=dict(kind="hf", hf_path=...))."""
    if preset not in PRESETS and preset not in VARIANTS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS) + sorted(VARIANTS)}, found {preset!r}")
    if size not in SIZES:
        raise ValueError(f"size: expected one of {sorted(SIZES)}, found {size!r}")
    base, variant = VARIANTS.get(preset, (preset, {}))
    latent, action, wam_only = PRESETS[base]
    parts = {k: dict(v) for k, v in SIZES[size].items()}
    parts.setdefault("steering", {}).update(latent=latent, action=action)
    for k, v in variant.items():
        if isinstance(v, dict):
            parts.setdefault(k, {}).update(v)
        else:
            overrides.setdefault(k, v)
    for k in ("backbone", "steering", "head", "flow"):
        if k in overrides:
            parts.setdefault(k, {}).update(overrides.pop(k))
    return ModelConfig(
        preset=preset,
        wam_only=wam_only,
        backbone=BackboneConfig(**parts.get("backbone", {})),
        steering=SteeringConfig(**parts.get("steering", {})),
        head=HeadConfig(**parts.get("head", {})),
        flow=FlowConfig(**parts.get("flow", {})),
        **overrides,
    )

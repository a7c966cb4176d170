"""Boundary objects every module agrees on: Observation, WamPrior, Batch.

Shapes are validated once, here, when the object is built; an error names the field, the expected
shape and the one found. Inside the model nothing is re-checked.
Letters: B batch, V camera views, H/W image size, S state width, L backbone tokens, d model width,
Nz latent tokens, Cz latent channels, Tw/Aw WAM trajectory length/width, K action horizon, A action width.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch


class ShapeError(ValueError):
    """A boundary object got a tensor of the wrong shape or dtype."""


def _check(name: str, t, ndim: int, expected: str, dtype=None, dims: dict[int, int] | None = None):
    if not isinstance(t, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape {expected}, found {type(t).__name__}")
    if t.ndim != ndim:
        raise ShapeError(f"{name}: expected shape {expected}, found {tuple(t.shape)}")
    if dtype is not None and t.dtype != dtype:
        raise ShapeError(f"{name}: expected dtype {dtype}, found {t.dtype}")
    for axis, size in (dims or {}).items():
        if t.shape[axis] != size:
            raise ShapeError(f"{name}: expected shape {expected} with dim {axis} = {size}, found {tuple(t.shape)}")


@dataclass
class Observation:
    """What the policy sees at one decision step, batched.

    images:      (B, V, H, W, 3) uint8, camera views in a fixed order (e.g. agentview, wrist)
    instruction: list of B strings
    state:       (B, S) float32, normalized proprioception, or None
    encoded:     the frozen image-language encoder's outputs for these images and instructions, precomputed
                 (the training feature cache; a `model.backbone.EncoderOutput`), or None to compute them
    proprio:     (B, S) float32, the same proprioception in the robot's own units (not normalized), or None; the
                 grounded encoder reads the hand's pose from it when it was pretrained to (hand_state_dim > 0)
    """

    images: torch.Tensor
    instruction: list[str]
    state: torch.Tensor | None = None
    encoded: object | None = None
    proprio: torch.Tensor | None = None

    def __post_init__(self):
        _check("Observation.images", self.images, 5, "(B, V, H, W, 3)", torch.uint8, {4: 3})
        b = self.images.shape[0]
        if isinstance(self.instruction, str):
            raise ShapeError("Observation.instruction: expected a list of B strings, found a single str")
        if len(self.instruction) != b or not all(isinstance(s, str) for s in self.instruction):
            raise ShapeError(f"Observation.instruction: expected a list of {b} strings, found {self.instruction!r:.80}")
        for name in ("state", "proprio"):  # the normalized state and the same state in the robot's units
            t = getattr(self, name)
            if t is not None:
                _check(f"Observation.{name}", t, 2, "(B, S)", dims={0: b})
                if not t.is_floating_point():
                    raise ShapeError(f"Observation.{name}: expected a float tensor, found {t.dtype}")

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    def to(self, device) -> Observation:
        st = None if self.state is None else self.state.to(device)
        enc = None if self.encoded is None else self.encoded.to(device)
        pr = None if self.proprio is None else self.proprio.to(device)
        return Observation(self.images.to(device), list(self.instruction), st, enc, pr)


@dataclass
class WamPrior:
    """What the frozen world-action model says about the future, batched.

    latent:          (B, Nz, Cz) scene-evolution latent Z (per-view latent grids flattened to tokens), or None
    trajectory:      (B, Tw, Aw) anticipated action trajectory Ã, or None (the action-free WAM has none).
                     Stored in the WAM's own units (raw robot units for the tiny WAM); the policy's loader and
                     `Policy` normalize it with the policy's action statistics when Aw == A.
    trajectory_mask: (B, Tw) bool, True where the trajectory step is valid, or None (= all valid)
    image:           (B, Vf, H, W, 3) uint8 decoded future image(s), only for the `decoded-image` preset
    uncertainty:     (B, 2) float32, how unsure the WAM is: the spread (std) of its latent and of its trajectory over
                     a few noise draws (`wam.uncertainty`), or None; read only by an uncertainty-gated policy
    age:             (B,) int64, decisions since the WAM computed this prior (0: fresh), or None (= 0); read only
                     by a policy trained with stale priors (`train --stale-prior`, SteeringConfig.max_prior_age)
    """

    latent: torch.Tensor | None = None
    trajectory: torch.Tensor | None = None
    trajectory_mask: torch.Tensor | None = None
    image: torch.Tensor | None = None
    age: torch.Tensor | None = None
    uncertainty: torch.Tensor | None = None

    def __post_init__(self):
        b = None
        if self.latent is not None:
            _check("WamPrior.latent", self.latent, 3, "(B, Nz, Cz)")
            b = self.latent.shape[0]
        if self.trajectory is not None:
            _check("WamPrior.trajectory", self.trajectory, 3, "(B, Tw, Aw)", dims={} if b is None else {0: b})
            b = self.trajectory.shape[0]
            if self.trajectory_mask is not None:
                _check("WamPrior.trajectory_mask", self.trajectory_mask, 2, "(B, Tw)", torch.bool,
                       {0: b, 1: self.trajectory.shape[1]})
        elif self.trajectory_mask is not None:
            raise ShapeError("WamPrior.trajectory_mask: given without a trajectory")
        if self.image is not None:
            _check("WamPrior.image", self.image, 5, "(B, Vf, H, W, 3)", torch.uint8,
                   {4: 3} if b is None else {0: b, 4: 3})
        if self.uncertainty is not None:
            _check("WamPrior.uncertainty", self.uncertainty, 2, "(B, 2)", torch.float32,
                   {1: 2} if b is None else {0: b, 1: 2})
        if self.age is not None:
            _check("WamPrior.age", self.age, 1, "(B,)", torch.int64, {} if b is None else {0: b})

    # what `without` clears for each removable prior (`eval --drop-prior`): its own fields, none of them kept
    DROPPED_FIELDS = {"latent": ("latent", "image"), "trajectory": ("trajectory", "trajectory_mask")}

    def without(self, names) -> WamPrior:
        """This prior with the named ones ("latent", "trajectory") removed: the policy's learned null takes their
        place, as for a condition dropped in training."""
        return replace(self, **{f: None for n in names for f in WamPrior.DROPPED_FIELDS[n]}) if names else self

    @property
    def batch_size(self) -> int | None:
        for f in (self.latent, self.trajectory, self.image):
            if f is not None:
                return f.shape[0]
        return None

    def to(self, device) -> WamPrior:
        return replace(self, **{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name).to(device))
                                for f in fields(self)})


@dataclass
class Batch:
    """One training batch.

    obs:         Observation (B samples)
    actions:     (B, K, A) float32 expert action chunk A*, normalized
    action_mask: (B, K) bool, False for steps padded past the episode end
    prior:       WamPrior for the same samples (cached at train time)
    """

    obs: Observation
    actions: torch.Tensor
    action_mask: torch.Tensor | None = None
    prior: WamPrior = field(default_factory=WamPrior)

    def __post_init__(self):
        b = self.obs.batch_size
        _check("Batch.actions", self.actions, 3, "(B, K, A)", dims={0: b})
        if self.action_mask is None:
            self.action_mask = torch.ones(self.actions.shape[:2], dtype=torch.bool, device=self.actions.device)
        _check("Batch.action_mask", self.action_mask, 2, "(B, K)", torch.bool, {0: b, 1: self.actions.shape[1]})
        pb = self.prior.batch_size
        if pb is not None and pb != b:
            raise ShapeError(f"Batch.prior: expected batch size {b} (from Batch.obs), found {pb}")

    def to(self, device) -> Batch:
        return Batch(self.obs.to(device), self.actions.to(device), self.action_mask.to(device), self.prior.to(device))

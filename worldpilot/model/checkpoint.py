"""Policy checkpoints: safetensors weights + one JSON of config, step, normalization stats and hashes.

Nothing is pickled. `load_policy(dir)` rebuilds the model from the directory alone. The trainer writes these
and `Policy` (the server, evaluation) reads them, so the format lives outside both packages. Files are written
to a temporary name and moved into place, config.json last, so a crash never leaves a half checkpoint
that loads.

    RUN/checkpoint/config.json        {"format", "model", "step", "normalizer", "files": {name: sha256}, "extra"}
    RUN/checkpoint/model.safetensors  theta (EMA weights when the trainer keeps an EMA)

"extra" holds what the trainer knew beside the weights; its "run_with" ({"replan_every", "prior_every"}) is how the
policy is meant to run: `eval` and `serve` take it unless a flag says otherwise (`run_with`).

config.json is read as a `CheckpointRecord` (`read_checkpoint`), checked field by field: an error names the file, the
field, what it expects and what it found. Its `extra` stays as written; the keys a policy reads from it (the cameras,
the image size, the WAM and its schedule, `run_with`) are typed properties of the record, with the defaults a
checkpoint written before the key runs with.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from worldpilot.config import ModelConfig
from worldpilot.data.normalize import Normalizer
from worldpilot.errors import UserError
from worldpilot.fileio import atomic_write, read_format_json, sha256_file, write_json
from worldpilot.wam.common import recorded_wam

FORMAT = "worldpilot-policy/1"
RUN_WITH = ("replan_every", "prior_every")  # what a checkpoint's extra.run_with may hold
# the keys of extra a policy reads, with what a checkpoint written before the key (or with it null) runs with
EXTRA_DEFAULTS = {"camera_names": ("agentview", "wrist"), "image_size": 64, "wam_steps": 5, "latent_step": 5,
                  "uncertainty_draws": 0}


class CheckpointError(UserError, RuntimeError):
    pass


def _integer(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


@dataclass(frozen=True)
class CheckpointRecord:
    """A policy checkpoint's config.json, checked: `model` its ModelConfig, `step` the optimizer step it was saved
    at, `normalizer` the statistics (`Normalizer.to_dict`'s; None: none saved), `files` {name: sha256} of its weights,
    `extra` what the trainer knew beside them. `where` names the file in the errors."""

    model: ModelConfig
    step: int
    normalizer: dict | None
    files: dict[str, str]
    extra: dict = field(default_factory=dict)
    where: str = field(default="config.json", compare=False)

    def __post_init__(self):
        if not isinstance(self.model, ModelConfig):
            self._bad("model", "a ModelConfig", self.model)
        if not _integer(self.step) or self.step < 0:
            self._bad("step", "an integer >= 0", self.step)
        if self.normalizer is not None and not isinstance(self.normalizer, dict):
            self._bad("normalizer", "a mapping (Normalizer.to_dict) or null", self.normalizer)
        if not isinstance(self.files, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                       for k, v in self.files.items()):
            self._bad("files", "a mapping of file names to sha256 digests", self.files)
        if not isinstance(self.extra, dict):
            self._bad("extra", "a mapping", self.extra)
        names = self.extra.get("camera_names")
        if names is not None and (isinstance(names, str) or not isinstance(names, (list, tuple)) or not names
                                  or not all(isinstance(n, str) for n in names)):
            self._bad("extra.camera_names", "a non-empty list of camera names", names)
        for key in ("image_size", "wam_steps", "latent_step"):
            v = self.extra.get(key)
            if v is not None and (not _integer(v) or v < 1):
                self._bad(f"extra.{key}", "an integer >= 1", v)
        v = self.extra.get("uncertainty_draws")
        if v is not None and (not _integer(v) or v < 0):
            self._bad("extra.uncertainty_draws", "an integer >= 0", v)
        wam = self.wam
        if wam is not None and not isinstance(wam, str):
            self._bad("extra.wam", "a WAM directory or address (a string) or null", wam)
        object.__setattr__(self, "_run_with", self._check_run_with())

    def _bad(self, name: str, expected: str, found) -> None:
        found = found if isinstance(found, (int, float, str, type(None), bool)) else type(found).__name__
        raise CheckpointError(f"{self.where}: field {name!r}: expected {expected}, found {found!r}")

    def _check_run_with(self) -> dict:
        rec = self.extra.get("run_with") or {}
        if not isinstance(rec, dict):
            self._bad("extra.run_with", "a mapping", rec)
        out = {}
        for key in RUN_WITH:
            v = rec.get(key)
            if v is None:
                continue
            if not _integer(v) or v < 1:
                self._bad(f"extra.run_with.{key}", "an integer >= 1", v)
            out[key] = int(v)
        return out

    @classmethod
    def from_dict(cls, meta: dict, where: str = "config.json") -> CheckpointRecord:
        """The record of a config.json as read (format checked, `model`, `step`, `normalizer`, `files` present)."""
        try:
            cfg = ModelConfig.from_dict(meta["model"])
        except (TypeError, ValueError, AttributeError) as e:
            raise CheckpointError(f"{where}: field 'model' is not a valid ModelConfig ({e})") from e
        return cls(cfg, meta["step"], meta["normalizer"], meta["files"], meta.get("extra") or {}, where)

    def to_dict(self) -> dict:
        """config.json's content."""
        return {"format": FORMAT, "model": self.model.to_dict(), "step": int(self.step), "normalizer": self.normalizer,
                "files": dict(self.files), "extra": self.extra}

    def __getitem__(self, key: str):
        """config.json's field `key`, as the dict this record replaced was read (`meta["step"]`); for readers not yet
        moved to the attributes (worldpilot/train/feature_wam.py)."""
        return self.to_dict()[key]

    @property
    def run_with(self) -> dict:
        """How the policy is meant to run: extra.run_with, {"replan_every": n, "prior_every": m} (`train` records its
        --lead-steps and --stale-prior); {} for a checkpoint written before the record."""
        return dict(self._run_with)

    @property
    def wam(self):
        """The WAM the policy was trained with: extra's `wam` (or `wam_dir`, its key before issue 46), or None."""
        return recorded_wam(self.extra)

    def _extra(self, key: str):
        v = self.extra.get(key)
        return EXTRA_DEFAULTS[key] if v is None else v

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self._extra("camera_names"))

    @property
    def image_size(self) -> int:
        return int(self._extra("image_size"))

    @property
    def wam_steps(self) -> int:
        """The WAM's denoising steps the policy's priors were made with."""
        return int(self._extra("wam_steps"))

    @property
    def latent_step(self) -> int:
        return int(self._extra("latent_step"))

    @property
    def uncertainty_draws(self) -> int:
        return int(self._extra("uncertainty_draws"))


def save_tensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> str:
    """Atomic safetensors write; returns the file's sha256."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=metadata))
    return sha256_file(path)


def save_policy(directory: str | Path, model, step: int, normalizer: Normalizer | None,
                extra: dict | None = None, state_dict: dict[str, torch.Tensor] | None = None) -> Path:
    """Write a loadable policy checkpoint. `state_dict` overrides the model's weights (e.g. the EMA)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = state_dict if state_dict is not None else model.state_dict()
    record = CheckpointRecord(model.cfg, int(step), None if normalizer is None else normalizer.to_dict(), {},
                              extra or {}, str(directory / "config.json"))  # checked before anything is written
    digest = save_tensors(directory / "model.safetensors", weights)
    write_json(directory / "config.json", replace(record, files={"model.safetensors": digest}).to_dict())
    return directory


def read_checkpoint(directory: str | Path) -> CheckpointRecord:
    """The checked record of the checkpoint directory's config.json (a CheckpointError names what is wrong)."""
    directory = Path(directory)
    hint = f"is {directory} a World Pilot checkpoint directory? `worldpilot train` writes RUN/checkpoint"
    path = directory / "config.json"
    meta = read_format_json(path, FORMAT, CheckpointError, hint, required=("model", "step", "normalizer", "files"))
    return CheckpointRecord.from_dict(meta, str(path))


def checkpoint_dir(directory: str | Path) -> Path:
    """RUN or RUN/checkpoint -> the checkpoint directory."""
    directory = Path(directory)
    return directory / "checkpoint" if (directory / "checkpoint" / "config.json").is_file() else directory


def run_with(directory: str | Path) -> dict:
    """How the checkpoint in `directory` (RUN or RUN/checkpoint) is meant to run: its record's `run_with`
    ({"replan_every": n, "prior_every": m}; {} for a checkpoint written before the record). A CheckpointError names
    a malformed entry."""
    return read_checkpoint(checkpoint_dir(directory)).run_with


def load_policy(directory: str | Path, map_location: str = "cpu", verify: bool = True):
    """Rebuild (model, record, normalizer) from a checkpoint directory alone; `record` is its CheckpointRecord."""
    from worldpilot.model.world_pilot import WorldPilot

    directory = Path(directory)
    meta = read_checkpoint(directory)
    model = WorldPilot(meta.model)
    wpath = directory / "model.safetensors"
    if not wpath.is_file():
        raise CheckpointError(f"{wpath}: not found")
    if verify and sha256_file(wpath) != meta.files.get("model.safetensors"):
        raise CheckpointError(f"{wpath}: sha256 does not match config.json 'files' — the file is damaged or "
                              "was replaced")
    try:
        state = load_file(wpath, device=map_location)
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{wpath}: cannot be read as safetensors ({e})") from e
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{wpath}: weights do not fit the config (missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]})")
    normalizer = None if meta.normalizer is None else Normalizer.from_dict(meta.normalizer)
    return model.eval(), meta, normalizer

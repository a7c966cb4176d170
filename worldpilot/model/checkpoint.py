"""Policy checkpoints: safetensors weights + one JSON of config, step, normalization stats and hashes.

Nothing is pickled. `load_policy(dir)` rebuilds the model from the directory alone. The trainer writes these
and `Policy` (the server, evaluation) reads them, so the format lives outside both packages. Files are written
to a temporary name and moved into place, config.json last, so a crash never leaves a half checkpoint
that loads.

    RUN/checkpoint/config.json        {"format", "model", "step", "normalizer", "files": {name: sha256}, "extra"}
    RUN/checkpoint/model.safetensors  theta (EMA weights when the trainer keeps an EMA)

"extra" holds what the trainer knew beside the weights; its "run_with" ({"replan_every", "prior_every"}) is how the
policy is meant to run: `eval` and `serve` take it unless a flag says otherwise (`run_with`).
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from worldpilot.config import ModelConfig
from worldpilot.data.normalize import Normalizer
from worldpilot.errors import UserError
from worldpilot.fileio import atomic_write, read_format_json, sha256_file, write_json

FORMAT = "worldpilot-policy/1"


class CheckpointError(UserError, RuntimeError):
    pass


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
    digest = save_tensors(directory / "model.safetensors", weights)
    write_json(directory / "config.json", {
        "format": FORMAT,
        "model": model.cfg.to_dict(),
        "step": int(step),
        "normalizer": None if normalizer is None else normalizer.to_dict(),
        "files": {"model.safetensors": digest},
        "extra": extra or {},
    })
    return directory


def read_policy_config(directory: str | Path) -> dict:
    directory = Path(directory)
    hint = f"is {directory} a World Pilot checkpoint directory? `worldpilot train` writes RUN/checkpoint"
    return read_format_json(directory / "config.json", FORMAT, CheckpointError, hint,
                            required=("model", "step", "normalizer", "files"))


RUN_WITH = ("replan_every", "prior_every")  # what a checkpoint's extra.run_with may hold


def checkpoint_dir(directory: str | Path) -> Path:
    """RUN or RUN/checkpoint -> the checkpoint directory."""
    directory = Path(directory)
    return directory / "checkpoint" if (directory / "checkpoint" / "config.json").is_file() else directory


def run_with(directory: str | Path, meta: dict | None = None) -> dict:
    """How the checkpoint in `directory` (RUN or RUN/checkpoint) is meant to run: its config.json's extra.run_with,
    {"replan_every": n, "prior_every": m} (`train` records its --lead-steps and --stale-prior); {} for a checkpoint
    written before the record. `meta`: that config.json already read (`load_policy`'s). A CheckpointError names a
    malformed entry."""
    directory = checkpoint_dir(directory)
    meta = read_policy_config(directory) if meta is None else meta
    rec = meta.get("extra", {}).get("run_with") or {}
    where = directory / "config.json"
    if not isinstance(rec, dict):
        raise CheckpointError(f"{where}: field 'extra.run_with': expected a mapping, found {type(rec).__name__}")
    out = {}
    for key in RUN_WITH:
        v = rec.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise CheckpointError(f"{where}: field 'extra.run_with.{key}': expected an integer >= 1, found {v!r}")
        out[key] = v
    return out


def load_policy(directory: str | Path, map_location: str = "cpu", verify: bool = True):
    """Rebuild (model, meta, normalizer) from a checkpoint directory alone."""
    from worldpilot.model.world_pilot import WorldPilot

    directory = Path(directory)
    meta = read_policy_config(directory)
    try:
        cfg = ModelConfig.from_dict(meta["model"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{directory / 'config.json'}: field 'model' is not a valid ModelConfig ({e})") from e
    model = WorldPilot(cfg)
    wpath = directory / "model.safetensors"
    if not wpath.is_file():
        raise CheckpointError(f"{wpath}: not found")
    if verify and sha256_file(wpath) != meta["files"].get("model.safetensors"):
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
    normalizer = None if meta["normalizer"] is None else Normalizer.from_dict(meta["normalizer"])
    return model.eval(), meta, normalizer

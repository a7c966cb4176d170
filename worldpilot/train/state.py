"""Resumable training state, in safetensors + JSON (nothing pickled): raw weights, EMA, AdamW moments,
the torch RNG and the step. A resumed run continues exactly where the saved one was.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file

from worldpilot.checkpoint import CheckpointError, save_tensors
from worldpilot.fileio import sha256_file, write_json


@dataclass
class TrainState:
    step: int = 0


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict, list]:
    sd = opt.state_dict()
    tensors = {f"{i}.{k}": (v if torch.is_tensor(v) else torch.tensor(v)) for i, st in sd["state"].items()
               for k, v in st.items()}
    return tensors, sd["param_groups"]


def optimizer_state(flat: dict[str, torch.Tensor], param_groups: list) -> dict:
    """The inverse of `_optimizer_tensors`: {"<param>.<name>": tensor} + groups -> an optimizer state dict."""
    state: dict[int, dict] = {}
    for key, v in flat.items():
        i, name = key.split(".", 1)
        state.setdefault(int(i), {})[name] = v.cpu() if name == "step" else v
    return {"state": state, "param_groups": param_groups}


def save_rng(directory: Path, info) -> None:
    """Every rank keeps its own RNG stream (flow noise, tau, dropout differ across ranks)."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and info.device.startswith("cuda"):
        rng["cuda"] = torch.cuda.get_rng_state()
    save_tensors(directory / f"rng-{info.rank}.safetensors", rng)


def save_train_state(directory: Path, model, opt, ema: dict, settings: dict, state: TrainState, info) -> None:
    """Rank 0, after every rank has called save_rng."""
    directory.mkdir(parents=True, exist_ok=True)
    tensors, groups = _optimizer_tensors(opt)
    files = {
        "model.safetensors": save_tensors(directory / "model.safetensors", model.state_dict()),
        "ema.safetensors": save_tensors(directory / "ema.safetensors", ema),
        "optimizer.safetensors": save_tensors(directory / "optimizer.safetensors", tensors),
    }
    # state.json last: it is what marks the directory as a complete, resumable state
    write_json(directory / "state.json", {"step": state.step, "param_groups": groups, "files": files,
                                          "settings": settings})


def check_resume(directory: Path, settings: dict) -> dict:
    """state.json of `directory`, after checking that its settings match `settings` and its files their sha256."""
    meta = json.loads((directory / "state.json").read_text())
    saved = meta["settings"]
    a, b = saved.get("strategy", "ddp"), settings.get("strategy", "ddp")
    if a != b:
        raise CheckpointError(f"{directory}: cannot resume: setting 'strategy' was {a!r}, now {b!r} (a state "
                              f"saved by --strategy {a} resumes with --strategy {a}; start a new --out to switch)")
    for key in ("preset", "size", "model", "train", "world_size", "fsdp", "extra_data"):
        if key in ("train",):
            a = {k: v for k, v in saved["train"].items() if k not in ("steps", "save_every", "log_every", "snapshot_every")}
            b = {k: v for k, v in settings["train"].items() if k not in ("steps", "save_every", "log_every", "snapshot_every")}
        else:
            a, b = saved.get(key), settings.get(key)
        if a != b:
            raise CheckpointError(f"{directory}: cannot resume: setting {key!r} was {a!r}, now {b!r} "
                                  "(only --steps, --save-every, --log-every and --snapshot-every may change on --resume)")
    for name, digest in meta["files"].items():
        if sha256_file(directory / name) != digest:
            raise CheckpointError(f"{directory / name}: sha256 does not match state.json; the state is damaged")
    return meta


def load_rng(directory: Path, info) -> None:
    path = directory / f"rng-{info.rank}.safetensors"
    if not path.is_file():
        raise CheckpointError(f"{path}: missing; the run was saved with fewer ranks than it resumes with")
    rng = load_file(path)
    torch.set_rng_state(rng["cpu"])
    if "cuda" in rng and info.device.startswith("cuda"):
        torch.cuda.set_rng_state(rng["cuda"])


def load_train_state(directory: Path, model, opt, ema: dict, settings: dict, info) -> TrainState:
    meta = check_resume(directory, settings)
    model.load_state_dict(load_file(directory / "model.safetensors", device=info.device), strict=False)
    for k, v in load_file(directory / "ema.safetensors").items():
        ema[k].copy_(v)
    opt.load_state_dict(optimizer_state(load_file(directory / "optimizer.safetensors", device=info.device),
                                        meta["param_groups"]))
    load_rng(directory, info)
    return TrainState(step=int(meta["step"]))

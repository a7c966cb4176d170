"""Resumable training state, one format for every trainer (the policy's, the encoder's, the VAE WAM's), in
safetensors + JSON (nothing pickled). A state directory holds

    <name>.safetensors    one per weight set the trainer names ("model", "ema", "encoder", ...)
    optimizer.safetensors the AdamW moments, flat ("<param index>.<name>"), their param groups in state.json
    rng-<rank>.safetensors the torch RNG of each rank (the policy trainer: a resumed run draws the same noise)
    state.json            written last, so its presence marks a complete state: the step, every file's sha256,
                          the settings a resume must match, and whatever else the trainer keeps (its phase, ...)

`save_state` writes one, `read_state` reads its state.json (None when there is none), `load_state` checks the
files' hashes and returns their tensors (the optimizer loaded in place); each trainer checks its own settings
between the two. The policy trainer's DDP layout is this one; its FSDP layout (sharded DCP) lives in train/fsdp.py
and shares state.json, its hashes and the RNG files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file

from worldpilot.fileio import sha256_file, write_json
from worldpilot.model.checkpoint import CheckpointError, save_tensors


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


def save_state(directory: Path, weights: dict[str, dict[str, torch.Tensor]], optimizer: torch.optim.Optimizer | None,
               step: int, settings: dict, meta: dict | None = None) -> None:
    """Write a resumable state: each weight set of `weights` as <name>.safetensors, `optimizer`'s moments (None: a
    trainer between optimizers, e.g. the VAE WAM between phases), then state.json with `meta`'s fields beside the
    step, the settings and the files' sha256 (last: a crash before it leaves the previous state.json in charge)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files = {f"{name}.safetensors": save_tensors(directory / f"{name}.safetensors", sd) for name, sd in weights.items()}
    groups = None
    if optimizer is not None:
        tensors, groups = _optimizer_tensors(optimizer)
        files["optimizer.safetensors"] = save_tensors(directory / "optimizer.safetensors", tensors)
    write_json(directory / "state.json", {**(meta or {}), "step": int(step), "param_groups": groups, "files": files,
                                          "settings": settings})


def read_state(directory: Path) -> dict | None:
    """state.json of a state directory; None when there is none (nothing to resume)."""
    path = Path(directory) / "state.json"
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except ValueError as e:
        raise CheckpointError(f"{path}: not valid JSON ({e}); the state is damaged, start a new --out") from None
    for field in ("step", "settings"):
        if field not in meta:
            raise CheckpointError(f"{path}: field {field!r} missing; not a training state of this version")
    return meta


def check_files(directory: Path, meta: dict) -> None:
    """Every file state.json lists must exist with its recorded sha256 (a state written before the hashes were
    recorded lists none)."""
    for name, digest in meta.get("files", {}).items():
        path = Path(directory) / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing; state.json lists it, the state is incomplete")
        if sha256_file(path) != digest:
            raise CheckpointError(f"{path}: sha256 does not match state.json; the state is damaged")


def load_state(directory: Path, meta: dict, names: tuple[str, ...], optimizer: torch.optim.Optimizer | None = None,
               device: str = "cpu", checked: bool = False) -> dict[str, dict[str, torch.Tensor]]:
    """The weight sets `names` of a state whose state.json is `meta` (from `read_state`, its settings checked by
    the caller), after checking the files' hashes (`checked`: the caller did, `check_resume`); `optimizer`, when
    given and saved, is loaded in place."""
    directory = Path(directory)
    if not checked:
        check_files(directory, meta)
    out = {}
    for name in names:
        path = directory / f"{name}.safetensors"
        if not path.is_file():
            raise CheckpointError(f"{path}: missing; the state holds no weight set {name!r}")
        out[name] = load_file(path, device=device)
    if optimizer is not None and (saved := optimizer_state_of(directory, meta, device)) is not None:
        optimizer.load_state_dict(saved)
    return out


def optimizer_state_of(directory: Path, meta: dict, device: str = "cpu") -> dict | None:
    """The saved optimizer's state dict (for an optimizer made later, e.g. a WAM phase's), None if none was saved."""
    if meta.get("param_groups") is None:
        return None
    return optimizer_state(load_file(Path(directory) / "optimizer.safetensors", device=device), meta["param_groups"])


# ---- the policy trainer's state: weights, EMA, AdamW, per-rank RNG ---------------------------------------------
def save_rng(directory: Path, info) -> None:
    """Every rank keeps its own RNG stream (flow noise, tau, dropout differ across ranks)."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and info.device.startswith("cuda"):
        rng["cuda"] = torch.cuda.get_rng_state()
    save_tensors(directory / f"rng-{info.rank}.safetensors", rng)


def save_train_state(directory: Path, model, opt, ema: dict, settings: dict, state: TrainState, info) -> None:
    """Rank 0, after every rank has called save_rng."""
    save_state(directory, {"model": model.state_dict(), "ema": ema}, opt, state.step, settings)


RESUMABLE = ("steps", "save_every", "log_every", "snapshot_every")  # what --resume may change


def check_resume(directory: Path, settings: dict) -> dict:
    """state.json of the policy trainer's `directory`, after checking that its settings match `settings` and its
    files their sha256."""
    meta = read_state(directory)
    if meta is None:
        raise CheckpointError(f"{directory}: no state.json; nothing to resume")
    saved = meta["settings"]
    a, b = saved.get("strategy", "ddp"), settings.get("strategy", "ddp")
    if a != b:
        raise CheckpointError(f"{directory}: cannot resume: setting 'strategy' was {a!r}, now {b!r} (a state "
                              f"saved by --strategy {a} resumes with --strategy {a}; start a new --out to switch)")
    for key in ("preset", "size", "model", "train", "world_size", "fsdp", "extra_data", "extra_priors"):
        if key == "train":
            a = {k: v for k, v in saved["train"].items() if k not in RESUMABLE}
            b = {k: v for k, v in settings["train"].items() if k not in RESUMABLE}
        else:
            a, b = saved.get(key), settings.get(key)
        if a != b:
            raise CheckpointError(f"{directory}: cannot resume: setting {key!r} was {a!r}, now {b!r} "
                                  "(only --steps, --save-every, --log-every and --snapshot-every may change on --resume)")
    check_files(directory, meta)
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
    tensors = load_state(directory, meta, ("model", "ema"), opt, device=info.device, checked=True)
    model.load_state_dict(tensors["model"], strict=False)
    for k, v in tensors["ema"].items():
        ema[k].copy_(v)
    load_rng(directory, info)
    return TrainState(step=int(meta["step"]))


@torch.no_grad()
def ema_update(ema: dict, live: dict, decay: float, step: int) -> None:
    """live: the model's state dict, built once; its tensors share storage with the parameters."""
    d = min(decay, (1 + step) / (10 + step))  # short runs: the EMA warms up instead of lagging far behind
    for k, v in live.items():
        if v.dtype.is_floating_point:
            ema[k].mul_(d).add_(v.detach().float(), alpha=1 - d)
        else:
            ema[k].copy_(v)


def ema_weights(ema: dict, model) -> dict:
    """The EMA in the model's dtypes, as a checkpoint stores it."""
    ref = model.state_dict()
    return {k: v.to(ref[k].dtype) for k, v in ema.items()}

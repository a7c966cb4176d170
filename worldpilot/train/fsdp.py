"""FSDP2 for `worldpilot train --strategy fsdp` (docs/scale.md): sharded parameters, gradients and AdamW moments.

    units   the VLM's decoder layers and vision blocks (`--backbone hf`: the classes its `_no_split_modules`
            names, e.g. Qwen3VLTextDecoderLayer, Qwen3VLVisionBlock) and the action head's DiT blocks, each
            `fully_shard`ed, then the root (the loss module: everything else)
    mixed   MixedPrecisionPolicy(param_dtype = --fsdp-param-dtype, reduce_dtype = float32) for the units, float32
            gathers for the root; the sharded master weights, the optimizer and the EMA stay float32. bfloat16
            compute runs under autocast.
    state   RUN/state/dcp-<step>/ (torch.distributed.checkpoint: model, AdamW moments and EMA, each rank its
            shards) + rng-<rank>.safetensors + state.json (the step, the settings, every file's sha256)
    export  RUN/checkpoint: the EMA gathered into full tensors, written by rank 0 with `save_policy`, the same
            format as a DDP run's, so `Policy`, `eval` and `serve` load it unchanged.

A plain `worldpilot train --strategy fsdp` (no torchrun) is a world of one: a one-process group is created here.
Parameters that get no gradient must be the same on every rank (FSDP2 reduces only the ones that have one);
every preset satisfies this (condition dropout is per sample, inside the graph).
"""

from __future__ import annotations

import contextlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

from worldpilot.errors import UserError
from worldpilot.fileio import sha256_file, write_json
from worldpilot.model.checkpoint import CheckpointError

STRATEGIES = ("ddp", "fsdp")
PARAM_DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True)
class FsdpOptions:
    param_dtype: str = "float32"  # the dtype FSDP gathers parameters in for compute
    activation_checkpointing: bool = False  # recompute every unit in backward

    def __post_init__(self):
        if self.param_dtype not in PARAM_DTYPES:
            raise ValueError(f"--fsdp-param-dtype: expected one of {PARAM_DTYPES}, found {self.param_dtype!r}")

    def to_dict(self) -> dict:
        return {"param_dtype": self.param_dtype, "activation_checkpointing": self.activation_checkpointing}


def check_strategy(strategy: str, fsdp_param_dtype: str, activation_checkpointing: bool, verify_sync: bool) -> None:
    """The --strategy flags of a TrainRun, checked before anything is built (UserError, as the trainer's others)."""
    if strategy not in STRATEGIES:
        raise UserError(f"train: --strategy: expected one of {STRATEGIES}, found {strategy!r}")
    if fsdp_param_dtype not in PARAM_DTYPES:
        raise UserError(f"train: --fsdp-param-dtype: expected one of {PARAM_DTYPES}, found {fsdp_param_dtype!r}")
    if strategy == "ddp" and (fsdp_param_dtype != "float32" or activation_checkpointing):
        raise UserError("train: --fsdp-param-dtype / --activation-checkpointing: expected with --strategy fsdp, "
                         "found --strategy ddp (DDP keeps float32 weights and runs bfloat16 autocast on CUDA)")
    if strategy == "fsdp" and verify_sync:
        raise UserError("train: --verify-sync: compares DDP replicas, found --strategy fsdp (each rank holds "
                         "different shards)")


def init_group(info) -> bool:
    """FSDP needs a process group also in a world of one; -> True when it was created here (to destroy)."""
    if dist.is_initialized():
        return False
    backend = "nccl" if info.device.startswith("cuda") else "gloo"
    dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1)
    return True


def shard_units(model) -> list[nn.Module]:
    """The modules that become their own FSDP unit, outermost last: VLM blocks (hf), then the head's blocks."""
    units: list[nn.Module] = []
    if model.cfg.backbone.kind == "hf":
        vlm = model.backbone.vlm
        names = set(getattr(vlm, "_no_split_modules", None) or ())
        if not names:
            raise ValueError(f"--strategy fsdp: {type(vlm).__name__} names no _no_split_modules (its "
                             "decoder-layer / vision-block classes); cannot choose what to shard")
        units += [m for m in vlm.modules() if type(m).__name__ in names]
    units += list(model.head.blocks)
    return units


def shard(step_module: nn.Module, model, opts: FsdpOptions, info) -> nn.Module:
    """`fully_shard` every unit of `model`, then `step_module` (the loss module holding `model`) as the root."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    mesh = init_device_mesh(info.device.split(":")[0], (info.world_size,))
    mp = MixedPrecisionPolicy(param_dtype=getattr(torch, opts.param_dtype), reduce_dtype=torch.float32)
    units = shard_units(model)
    if opts.activation_checkpointing:
        from torch.distributed._composable import checkpoint

        for unit in units:
            checkpoint(unit)  # composable: the state dict keys stay as they are
    for unit in reversed(units):  # inner units first
        fully_shard(unit, mesh=mesh, mp_policy=mp)
    # the root (embeddings, norms, steering, the head's input and output layers: a small share of the weights)
    # computes from float32 gathers: its modules meet inputs of both dtypes, which autocast handles, but not
    # a bfloat16 LayerNorm weight with a float32 input
    fully_shard(step_module, mesh=mesh, mp_policy=MixedPrecisionPolicy(reduce_dtype=torch.float32))
    return step_module


def autocast(info, opts: FsdpOptions):
    """bfloat16 autocast on CUDA (as DDP) and wherever the gathered parameters are bfloat16 (mixed dtypes meet)."""
    device_type = "cuda" if info.device.startswith("cuda") else "cpu"
    enabled = device_type == "cuda" or opts.param_dtype == "bfloat16"
    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=enabled)


@contextlib.contextmanager
def no_sync(module):
    """Gradient accumulation: no reduce-scatter on the micro-steps before the last."""
    module.set_requires_gradient_sync(False)
    try:
        yield
    finally:
        module.set_requires_gradient_sync(True)


def full_state(tensors: dict) -> dict:
    """DTensor shards -> full tensors on every rank (a collective: every rank calls it)."""
    return {k: v.full_tensor() if hasattr(v, "full_tensor") else v for k, v in tensors.items()}


def _dcp_state(model, opt, ema: dict) -> dict:
    from torch.distributed.checkpoint.state_dict import get_state_dict

    msd, osd = get_state_dict(model, opt)
    return {"model": msd, "optim": osd, "ema": ema}


def save_sharded_state(directory: Path, model, opt, ema: dict, settings: dict, step: int, info) -> None:
    """Every rank: DCP into dcp-<step>/, then rank 0 writes state.json (last: it marks the state complete) and
    removes the older dcp-* directories. Call after every rank's save_rng."""
    import torch.distributed.checkpoint as dcp

    name = f"dcp-{step:08d}"
    dcp.save(_dcp_state(model, opt, ema), checkpoint_id=str(directory / name))
    dist.barrier()
    if info.is_main:
        files = {f"{name}/{p.name}": sha256_file(p) for p in sorted((directory / name).iterdir()) if p.is_file()}
        write_json(directory / "state.json", {"step": step, "strategy": "fsdp", "dcp": name, "files": files,
                                              "settings": settings})
        for old in directory.glob("dcp-*"):
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)
    dist.barrier()


def load_sharded_state(directory: Path, model, opt, ema: dict, info) -> int:
    """The inverse of save_sharded_state, after `state.check_resume` has checked the settings and the hashes;
    -> the step. The RNG is restored by the caller."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_state_dict

    meta = json.loads((directory / "state.json").read_text())
    if "dcp" not in meta:
        raise CheckpointError(f"{directory / 'state.json'}: field 'dcp': expected the sharded state's directory "
                              "(a --strategy fsdp run), found none")
    path = str(directory / meta["dcp"])
    state = _dcp_state(model, opt, ema)
    # AdamW has no state for a parameter that never had a gradient (e.g. an unused null token); the saved
    # checkpoint lacks it, so the template must too (the optimizer then starts without it, as the saved one)
    saved = {k.removeprefix("optim.state.").rsplit(".", 1)[0]
             for k in dcp.FileSystemReader(path).read_metadata().state_dict_metadata if k.startswith("optim.state.")}
    state["optim"]["state"] = {k: v for k, v in state["optim"]["state"].items() if k in saved}
    dcp.load(state, checkpoint_id=path)  # in place, ema included
    # strict=False only for those stateless parameters: dcp.load has checked every key of the template
    set_state_dict(model, opt, model_state_dict=state["model"], optim_state_dict=state["optim"],
                   options=StateDictOptions(strict=False))
    return int(meta["step"])

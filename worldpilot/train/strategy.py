"""How the policy trainer lays a run over its devices: everything DDP and FSDP do differently, in one place.

`for_job(job, info)` gives `Ddp` (one process, or torchrun DDP: every rank a full replica) or `Fsdp` (FSDP2:
parameters, gradients and AdamW moments sharded, train/fsdp.py). The trainer asks it, in order: `session()` (the
process group's lifetime), `settings()` (what a --resume must match beyond the model), `wrap(model)` (the module
whose forward is the loss; FSDP wraps after the loader is built, `wraps_first`), `resume(...)`, per step
`autocast()`, `no_sync(...)` and `clip_grad_norm(...)`, then `save(...)` and `verify_sync(...)`.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch
import torch.nn as nn

from worldpilot.fileio import write_json
from worldpilot.model.checkpoint import save_policy
from worldpilot.train import distributed as D
from worldpilot.train.state import (
    TrainState,
    check_resume,
    ema_weights,
    load_rng,
    load_train_state,
    save_rng,
    save_train_state,
)


class LossModule(nn.Module):
    """DDP and FSDP wrap a module's forward; the policy's interface is compute_loss."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return self.model.compute_loss(batch)


class Ddp:
    """One process, or DDP over torchrun's ranks (gloo on CPU, nccl on CUDA): every rank a full replica."""

    name = "ddp"
    wraps_first = False  # the loader (and its feature cache) is built before the model is wrapped

    def __init__(self, job, info):
        self.job, self.info = job, info

    @contextlib.contextmanager
    def session(self):
        """The process group's lifetime (torchrun's, made by distributed.init_distributed)."""
        yield

    def settings(self) -> dict:
        """What a --resume must match beyond the model (nothing for DDP, so its runs resume as they always did)."""
        return {}

    def wrap(self, model) -> nn.Module:
        step_fn = LossModule(model)
        if self.info.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            step_fn = DDP(step_fn, find_unused_parameters=True)  # a dropped condition leaves some weights unused
        return step_fn

    def autocast(self):
        return torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.info.device.startswith("cuda"))

    def no_sync(self, step_fn, sync: bool):
        """Gradient accumulation: no all-reduce before the last micro-batch."""
        return contextlib.nullcontext() if sync or not self.info.enabled else step_fn.no_sync()

    @staticmethod
    def clip_grad_norm(params, clip: float) -> float:
        norm = torch.nn.utils.clip_grad_norm_(params, clip)
        return (norm.full_tensor() if hasattr(norm, "full_tensor") else norm).item()  # FSDP: a DTensor

    def resume(self, directory: Path, model, opt, ema: dict, settings: dict) -> TrainState:
        return load_train_state(directory, model, opt, ema, settings, self.info)

    def save(self, out: Path, model, opt, ema: dict, settings: dict, normalizer, extra: dict,
             state: TrainState) -> None:
        """RUN/state (what --resume needs, every rank's RNG) and RUN/checkpoint (the EMA weights) at `state.step`."""
        info = self.info
        save_rng(out / "state", info)
        D.barrier(info)
        if info.is_main:
            save_train_state(out / "state", model, opt, ema, settings, state, info)
            save_policy(out / "checkpoint", model, state.step, normalizer, extra, state_dict=ema_weights(ema, model))
        D.barrier(info)

    def verify_sync(self, model, out: Path, step: int) -> None:
        """All ranks' weights must agree after an optimizer step; a DDP bug shows here, not in the loss."""
        info = self.info
        flat = torch.cat([p.detach().double().flatten() for p in model.parameters()])
        mine = torch.stack([flat.sum(), (flat * torch.arange(1, flat.numel() + 1, dtype=torch.float64)).sum()])
        mine = mine.to(info.device)
        gathered = [torch.zeros_like(mine) for _ in range(info.world_size)]
        if info.enabled:
            torch.distributed.all_gather(gathered, mine)
        else:
            gathered = [mine]
        sums = [g.cpu().tolist() for g in gathered]
        in_sync = all(s == sums[0] for s in sums)
        if info.is_main:
            write_json(out / "sync.json", {"step": step, "world_size": info.world_size, "checksums": sums,
                                           "in_sync": in_sync})
        if not in_sync:
            raise RuntimeError(f"DDP ranks diverged at step {step}: weight checksums {sums}")


class _FsdpLoss(LossModule):
    """The FSDP root: `no_sync` as DDP's, for gradient accumulation."""

    def no_sync(self):
        from worldpilot.train.fsdp import no_sync

        return no_sync(self)


class Fsdp(Ddp):
    """FSDP2 (train/fsdp.py): sharded parameters, gradients and moments; RUN/state as sharded DCP, RUN/checkpoint
    gathered into the format of a DDP run's."""

    name = "fsdp"
    wraps_first = True  # a frozen encoder's feature cache runs the encoder outside the sharded root's forward

    def __init__(self, job, info):
        from worldpilot.train.fsdp import FsdpOptions

        super().__init__(job, info)
        self.options = FsdpOptions(job.fsdp_param_dtype, job.activation_checkpointing)

    @contextlib.contextmanager
    def session(self):
        from worldpilot.train import fsdp

        own_group = fsdp.init_group(self.info)  # FSDP needs a group even in a world of one
        try:
            yield
        finally:
            if own_group and torch.distributed.is_initialized():
                torch.distributed.destroy_process_group()

    def settings(self) -> dict:
        return {"strategy": "fsdp", "fsdp": {"param_dtype": self.job.fsdp_param_dtype,
                                             "activation_checkpointing": self.job.activation_checkpointing}}

    def wrap(self, model) -> nn.Module:
        from worldpilot.train.fsdp import shard

        return shard(_FsdpLoss(model), model, self.options, self.info)

    def autocast(self):
        from worldpilot.train.fsdp import autocast

        return autocast(self.info, self.options)

    def resume(self, directory: Path, model, opt, ema: dict, settings: dict) -> TrainState:
        from worldpilot.train.fsdp import load_sharded_state

        check_resume(directory, settings)
        step = load_sharded_state(directory, model, opt, ema, self.info)
        load_rng(directory, self.info)
        return TrainState(step=step)

    def save(self, out: Path, model, opt, ema: dict, settings: dict, normalizer, extra: dict,
             state: TrainState) -> None:
        from worldpilot.train.fsdp import full_state, save_sharded_state

        info = self.info
        save_rng(out / "state", info)
        save_sharded_state(out / "state", model, opt, ema, settings, state.step, info)
        weights = full_state(ema)  # a collective: every rank gathers
        if info.is_main:
            dtypes = {k: v.dtype for k, v in model.state_dict().items()}
            save_policy(out / "checkpoint", model, state.step, normalizer, extra,
                        state_dict={k: v.to(dtypes[k]) for k, v in weights.items()})
        torch.distributed.barrier()


def for_job(job, info) -> Ddp:
    """The strategy `job.strategy` names (a `Ddp`, or its subclass `Fsdp`), its options checked."""
    from worldpilot.train import fsdp

    fsdp.check_strategy(job.strategy, job.fsdp_param_dtype, job.activation_checkpointing, job.verify_sync)
    return Fsdp(job, info) if job.strategy == "fsdp" else Ddp(job, info)

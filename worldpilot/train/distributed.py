"""torchrun plumbing: one process per device, DDP over gloo (CPU) or nccl (CUDA).

Launch with `torchrun --nproc_per_node=N -m worldpilot.cli train ...`; a plain `worldpilot train` is a
world of one. Each rank reads its own shard of the dataset (see trainer.batch_indices).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "auto") -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(rank, world, local, device)


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def all_reduce_mean(value: float, info: DistInfo) -> float:
    if not info.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=info.device)
    dist.all_reduce(t)
    return (t / info.world_size).item()


def _check() -> None:
    """`torchrun --nproc_per_node=N -m worldpilot.train.distributed`: one all-reduce over the group (nccl on CUDA)."""
    info = init_distributed("auto")
    if not dist.is_initialized():  # a world of one still gets a group here, to exercise the backend
        backend = "nccl" if info.device.startswith("cuda") else "gloo"
        dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1)
    t = torch.full((4,), float(info.rank + 1), device=info.device)
    dist.all_reduce(t)
    expected = info.world_size * (info.world_size + 1) / 2
    if not torch.all(t == expected):
        raise RuntimeError(f"all_reduce: expected {expected}, found {t.tolist()}")
    print(f"rank {info.rank}/{info.world_size}: {dist.get_backend()} all_reduce on {info.device} ok ({t[0].item()})")
    dist.destroy_process_group()


if __name__ == "__main__":
    _check()

"""FSDP2 parity worker for tests/test_fsdp.py: World Pilot `full` on the tiny random Qwen3-VL, a few AdamW steps
on one fixed global batch (fixed flow times and noise), each rank its half, sharded by worldpilot.train.fsdp.shard.

    python -m torch.distributed.run --nproc_per_node=2 tests/fsdp_parity_worker.py TINY_QWEN3VL_DIR OUT_DIR DATA

Rank 0 writes OUT_DIR/losses.json (the ranks' mean loss per step) and OUT_DIR/weights.safetensors (the full
weights after the last step). The test runs `run_steps` on the whole batch in one process and compares.
Then, in the same launch (each process start costs seconds), `worldpilot train --strategy fsdp` on DATA through
the Python API (`resume_job`): OUT_DIR/straight, 4 uninterrupted steps, the reference of the resume test.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from torch import nn

from worldpilot.config import make_config
from worldpilot.types import Batch, Observation, WamPrior

STEPS, GLOBAL_BATCH, VIEWS = 3, 4, 2


class FixedNoiseLoss(nn.Module):
    """compute_loss with the flow time and noise given, so a split batch sees the numbers the whole one does."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch: Batch, tau: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        m = self.model
        h, mask, prefix = m.context(batch.obs, batch.prior)
        a_hat = m.head(m.flow.interpolate(batch.actions, eps, tau), tau, prefix, h, mask)
        return m.flow.loss(a_hat, batch.actions, tau, batch.action_mask)


def build_model(tiny_dir: str):
    from worldpilot.model.world_pilot import WorldPilot

    cfg = make_config("full", backbone={"kind": "hf", "hf_path": tiny_dir, "num_views": VIEWS},
                      steering={"dropout": 0.0})  # no random condition dropout: the batch alone sets the loss
    torch.manual_seed(0)
    return WorldPilot(cfg).train()


def batch_part(cfg, lo: int, hi: int) -> tuple[Batch, torch.Tensor, torch.Tensor]:
    """Samples lo:hi of the fixed global batch, with their flow times and noise."""
    g = torch.Generator().manual_seed(7)
    n, k, a = GLOBAL_BATCH, cfg.action_horizon, cfg.action_dim
    images = torch.randint(0, 256, (n, VIEWS, 64, 64, 3), dtype=torch.uint8, generator=g)
    state = torch.randn(n, cfg.state_dim, generator=g)
    latent = torch.randn(n, 32, cfg.steering.latent_dim, generator=g)
    trajectory = torch.randn(n, 12, a, generator=g)
    actions = torch.randn(n, k, a, generator=g)
    tau = torch.rand(n, generator=g) * 0.9
    eps = torch.randn(n, k, a, generator=g)
    s = slice(lo, hi)  # one instruction for all: the same token count, so no padding differs between splits
    obs = Observation(images[s], ["pick up the red block and place it in the bowl"] * (hi - lo), state[s])
    return Batch(obs, actions[s], prior=WamPrior(latent=latent[s], trajectory=trajectory[s])), tau[s], eps[s]


def run_steps(model, step_module, rank: int, world: int, all_reduce=None) -> list[float]:
    """STEPS AdamW steps on this rank's share of the global batch; -> the mean loss over ranks per step."""
    per = GLOBAL_BATCH // world
    batch, tau, eps = batch_part(model.cfg, rank * per, (rank + 1) * per)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.01)
    losses = []
    for _ in range(STEPS):
        loss = step_module(batch, tau, eps)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        losses.append(all_reduce(loss.item()) if all_reduce else loss.item())
    return losses


def resume_job(data: str, out: str, tiny_dir: str, steps: int):
    """The TrainRun of `RESUME_ARGS` (tests/test_fsdp.py) with --out `out` and --steps `steps`."""
    from worldpilot.train.trainer import ModelOptions, TrainConfig, TrainRun

    return TrainRun(data=data, out=out, preset="baseline", model=ModelOptions(backbone="hf", hf_path=tiny_dir),
                    threads=1, no_progress=True, device="cpu", strategy="fsdp",
                    optim=TrainConfig(steps=steps, batch_size=2, warmup=1, log_every=1, save_every=2))


def main(tiny_dir: str, out: str, data: str) -> None:
    import torch.distributed as dist

    from worldpilot.model.checkpoint import save_tensors
    from worldpilot.train import distributed as D
    from worldpilot.train.fsdp import FsdpOptions, full_state, shard

    torch.set_num_threads(1)
    info = D.init_distributed("cpu")
    model = build_model(tiny_dir)
    step_module = shard(FixedNoiseLoss(model), model, FsdpOptions(), info)
    sharded = sum(1 for p in model.parameters() if hasattr(p, "full_tensor"))
    losses = run_steps(model, step_module, info.rank, info.world_size, lambda v: D.all_reduce_mean(v, info))
    weights = full_state(model.state_dict())
    if info.is_main:
        Path(out).mkdir(parents=True, exist_ok=True)
        save_tensors(Path(out) / "weights.safetensors", weights)
        units = sum(1 for m in model.modules() if type(m).__name__.startswith("FSDP"))
        (Path(out) / "losses.json").write_text(json.dumps({"losses": losses, "world_size": info.world_size,
                                                           "sharded_params": sharded, "fsdp_units": units}))
    dist.barrier()
    from worldpilot.train.trainer import train

    # on the same process group (train leaves a group its caller made to the caller): the uninterrupted run, then
    # the first half of the run that tests/test_fsdp.py resumes in a launch of its own
    train(resume_job(data, str(Path(out) / "straight"), tiny_dir, 4))
    train(resume_job(data, str(Path(out) / "killed"), tiny_dir, 2))
    assert dist.is_initialized()  # neither run destroyed the launch's group
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:4])

"""Synthetic observations, priors and batches shared by the model tests, and a tiny `full` policy run."""

import numpy as np
import torch

from worldpilot.types import Batch, Observation, WamPrior

TASKS = ["put the red block on the blue plate", "push the green cylinder to the left",
         "open the drawer", "stack the yellow block on the red block"]


def synthetic_batch(b=8, k=10, a=5, s=8, nz=32, cz=16, tw=16, aw=5, seed=0, image_size=64) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = Observation(torch.randint(0, 256, (b, 2, image_size, image_size, 3), dtype=torch.uint8, generator=g),
                      [TASKS[i % len(TASKS)] for i in range(b)], torch.randn(b, s, generator=g))
    prior = WamPrior(torch.randn(b, nz, cz, generator=g), torch.randn(b, tw, aw, generator=g),
                     image=torch.randint(0, 256, (b, 1, image_size, image_size, 3), dtype=torch.uint8, generator=g))
    # smooth chunks, as a robot's are: a per-sample start and velocity per action dimension
    start, slope = torch.randn(b, 1, a, generator=g), torch.randn(b, 1, a, generator=g)
    actions = start + slope * torch.linspace(-1, 1, k).view(1, k, 1)
    return Batch(obs, actions, prior=prior)


def write_full_run(root):
    """A tiny random `full` policy run at root/run with its tiny WAM at root/wam (weights off the zero init, so
    the WAM's prior reaches the actions); -> root."""
    from worldpilot.config import make_config
    from worldpilot.data.normalize import Normalizer
    from worldpilot.model.checkpoint import save_policy
    from worldpilot.model.world_pilot import WorldPilot
    from worldpilot.wam.config import WamConfig
    from worldpilot.wam.tiny_wam import TinyWAM, save_wam

    torch.manual_seed(0)
    wam = TinyWAM(WamConfig(width=32, depth=1, heads=2, traj_len=16, action_dim=5))
    save_wam(root / "wam", wam)
    model = WorldPilot(make_config("full", steering=dict(latent_dim=wam.cfg.token_dim, trajectory_rate=1.0)))
    for p in model.parameters():
        p.data.add_(0.02 * torch.randn_like(p))
    stats = {"action": {"mean": np.full(5, 0.1), "std": np.full(5, 0.5)},
             "observation.state": {"mean": np.zeros(8), "std": np.ones(8)}}
    save_policy(root / "run" / "checkpoint", model, 7, Normalizer(stats),
                extra={"camera_names": ["agentview", "wrist"], "image_size": 64, "wam": str(root / "wam"),
                       "wam_steps": 2, "latent_step": 2})
    return root

"""Synthetic observations, priors and batches shared by the model tests."""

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

"""How sure the WAM is of its prior: the spread of its prediction over a few noise draws.

For each sample, `draws` extra noise vectors are derived from the sample's own WAM noise row (a generator seeded
by a CRC of that row's bytes and the draw number), the WAM predicts once for all of them in one batched call, and
the uncertainty is the standard deviation across the draws and the sample's own prediction, averaged over the
latent's entries and over the trajectory's (0 for an action-free WAM): (B, 2) float32.

Because the extra noise depends only on the sample's own noise row, the precomputed cache (whose rows come from
the frame index) and the online `Policy` (whose rows come from its flow noise or generator) compute the same
uncertainty whenever they start from the same row, and a sample's value does not depend on what shares its
batch.
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import torch

from worldpilot.types import Observation, WamPrior


def extra_noise(base: torch.Tensor, draws: int) -> torch.Tensor:
    """(B, n) noise rows -> (B * draws, n): row b's draws d = 0..draws-1, each from a generator seeded by
    (crc32 of row b's float32 bytes, d)."""
    rows = []
    for row in base.detach().cpu().float():
        key = zlib.crc32(row.numpy().tobytes())
        rows += [torch.randn(row.numel(), generator=torch.Generator().manual_seed(key * 1009 + d + 1))
                 for d in range(draws)]
    return torch.stack(rows).to(base.device)


def _repeat(obs: Observation, k: int) -> Observation:
    return Observation(obs.images.repeat_interleave(k, 0), [t for t in obs.instruction for _ in range(k)],
                       None if obs.state is None else obs.state.repeat_interleave(k, 0))


def with_uncertainty(wam, obs: Observation, prior: WamPrior, noise: torch.Tensor, draws: int, steps: int,
                     latent_step: int, stop_step: int | None = None) -> WamPrior:
    """`prior` with its `spread` as WamPrior.uncertainty; unchanged when `draws` is 0 (no uncertainty asked)."""
    if not draws:
        return prior
    return replace(prior, uncertainty=spread(wam, obs, prior, noise, draws, steps, latent_step, stop_step))


def spread(wam, obs: Observation, prior: WamPrior, noise: torch.Tensor, draws: int, steps: int,
           latent_step: int, stop_step: int | None = None) -> torch.Tensor:
    """(B, 2) [latent std, trajectory std] over `prior` (the WAM's prediction from `noise` (B, n)) and `draws`
    more predictions from `extra_noise(noise, draws)`; obs.state in the WAM's raw units, as for `predict`."""
    if draws < 1:
        raise ValueError(f"uncertainty draws: expected >= 1, found {draws}")
    b = obs.batch_size
    with torch.no_grad():
        more = wam.predict(_repeat(obs, draws), steps, latent_step, noise=extra_noise(noise, draws), stop_step=stop_step)
    lat = torch.cat([prior.latent[:, None], more.latent.view(b, draws, *more.latent.shape[1:])], 1)
    out = [lat.float().std(1).flatten(1).mean(1)]
    if prior.trajectory is not None and more.trajectory is not None:
        traj = torch.cat([prior.trajectory[:, None], more.trajectory.view(b, draws, *more.trajectory.shape[1:])], 1)
        out.append(traj.float().std(1).flatten(1).mean(1))
    else:
        out.append(torch.zeros(b, device=lat.device))
    return torch.stack(out, 1).float().contiguous()

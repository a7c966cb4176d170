"""Action Steering (paper section 3.3): s = f_act(Align_K(Ã)), one prior token for the action head.

Align_K resamples any WAM trajectory (Tw, Aw) to the policy's (K, A): linear interpolation in time,
zero-pad or crop in the action dimension, with a validity mask. The variants of table 5 live here too:
`per-step` (one encoded token per resampled step) and `raw` (Align_K(Ã) and its mask as they are, the
rest of width d a sinusoidal step position, no encoder). `flow-init` needs no encoder: the flow's source, in training as in
sampling, is Align_K(Ã) blended with the noise (`WorldPilot.flow_source`).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from worldpilot.model.layers import sinusoidal


def align_k(traj: torch.Tensor, k: int, a: int, traj_mask: torch.Tensor | None = None,
            rate: float | None = None, steps: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Align_K: (B, Tw, Aw) -> aligned (B, K, A) and validity mask (B, K, A) bool.

    `steps` = N > 0 first truncates Ã to its first N steps (SteeringConfig.trajectory_steps; the authors' release
    keeps the first 10 of Cosmos's 16 and never reads the rest), then aligns what is left; 0 keeps every step.

    Time: the K output steps sit at WAM times t_k = k * r, linearly interpolated, where r = (Tw - 1) / (K - 1)
    stretches the whole trajectory over the chunk (the paper's resampling, the default) and a given `rate`
    r = WAM steps per policy step keeps the control rate (1.0: crop or pad in time). Steps past the
    trajectory's last valid step are padded with it and marked invalid. Dims: crop to A or zero-pad (invalid).
    """
    if steps:
        traj = traj[:, :steps]
        traj_mask = None if traj_mask is None else traj_mask[:, :steps]
    b, tw, aw = traj.shape
    if traj_mask is None:
        n_valid = torch.full((b,), tw, device=traj.device)
    else:
        n_valid = traj_mask.sum(1).clamp_min(1)  # a mask is a valid prefix (padding at the end)
    last = (n_valid - 1).to(traj.dtype)  # (B,)
    ks = torch.arange(k, device=traj.device, dtype=traj.dtype)  # (K,)
    if rate is None:
        t = ks[None, :] * (last[:, None] / max(k - 1, 1))  # (B, K)
    else:
        t = ks[None, :].expand(b, k) * rate
    time_valid = t <= last[:, None] + 1e-6  # (B, K)
    t = torch.minimum(t, last[:, None])
    lo = t.floor().long().clamp(0, tw - 1)
    hi = (lo + 1).clamp(max=tw - 1)
    frac = (t - lo.to(t.dtype)).unsqueeze(-1)  # (B, K, 1)
    gather = lambda idx: traj.gather(1, idx.unsqueeze(-1).expand(b, k, aw))  # noqa: E731
    out = gather(lo) * (1 - frac) + gather(hi) * frac  # (B, K, Aw)
    if aw >= a:
        out = out[..., :a]
        dim_valid = torch.ones(a, dtype=torch.bool, device=traj.device)
    else:
        out = torch.cat([out, out.new_zeros(b, k, a - aw)], dim=-1)
        dim_valid = torch.arange(a, device=traj.device) < aw
    mask = time_valid[:, :, None] & dim_valid[None, None, :]  # (B, K, A)
    return out * mask, mask


class ActionSteering(nn.Module):
    """Encodes Align_K(Ã) into prior tokens: 1 (`token`), K (`per-step`) or K unencoded (`raw`)."""

    def __init__(self, mode: str, k: int, a: int, width: int, rate: float | None = None, steps: int = 0):
        super().__init__()
        if mode not in ("token", "per-step", "raw"):
            raise ValueError(f"ActionSteering.mode: expected 'token', 'per-step' or 'raw', found {mode!r}")
        if mode == "raw" and 2 * a > width:
            raise ValueError(f"raw prior: action width {a} (x2 with its mask) must fit the head width {width}")
        self.mode, self.k, self.a, self.width, self.rate, self.steps = mode, k, a, width, rate, steps
        self.num_tokens = 1 if mode == "token" else k
        if mode == "token":
            self.f_act = nn.Sequential(nn.Linear(2 * k * a, width), nn.GELU(), nn.Linear(width, width))
        elif mode == "per-step":
            self.f_act = nn.Sequential(nn.Linear(2 * a, width), nn.GELU(), nn.Linear(width, width))
        self.null = nn.Parameter(torch.zeros(1, 1, width))  # stands in for a dropped or missing trajectory

    def forward(self, traj: torch.Tensor | None, traj_mask: torch.Tensor | None, batch: int,
                drop: torch.Tensor | None = None) -> torch.Tensor:
        """traj (B, Tw, Aw) or None -> prior tokens (B, num_tokens, d)."""
        null = self.null.expand(batch, self.num_tokens, self.width)
        if traj is None:
            return null
        aligned, valid = align_k(traj, self.k, self.a, traj_mask, self.rate, self.steps)  # (B, K, A) each
        x = torch.cat([aligned, valid.to(aligned.dtype)], dim=-1)  # (B, K, 2A)
        if self.mode == "token":
            s = self.f_act(x.flatten(1)).unsqueeze(1)  # (B, 1, d) the single prior token
        elif self.mode == "per-step":
            s = self.f_act(x) + sinusoidal(self.k, self.width, x.device)  # (B, K, d)
        else:  # raw: the values themselves, no encoder; the width left over carries the step's position (without
            # it the head's attention sees the K tokens as a set: a time-reversed Ã gave the same actions)
            pos = sinusoidal(self.k, self.width - x.shape[-1], x.device).to(x.dtype)
            s = torch.cat([x, pos.unsqueeze(0).expand(batch, -1, -1)], dim=-1)  # (B, K, d)
        if drop is not None:
            s = torch.where(drop[:, None, None], null, s)
        return s

"""Does the policy move toward what it sees? On fresh `pick_place` scenes, before its first gripper close, the
first action of each chunk is compared with the direction to the target: the *gain* is the action's xy
projected on clip(offset / POS_SCALE, -1, 1), the expert's approach action (1: as the expert, 0: standing
still), binned by the hand's xy distance to the target. Beside it the encoder's own estimate of that offset
(its gain and error), so a head that ignores a correct estimate shows as a low action gain next to a high
encoder gain.

    python benchmarks/action_gain.py --checkpoint runs/demo/runs/baseline --episodes 12
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from worldpilot.runtime.policy import Policy
from worldpilot.sim.tabletop import TabletopEnv
from worldpilot.sim.tabletop.env import POS_SCALE


def encoder_offset(pol: Policy, obs: dict, instruction: str) -> np.ndarray:
    """The encoder's estimate of the target's xy offset from the fingertips, in metres."""
    with torch.no_grad():
        images = torch.from_numpy(np.stack([obs["agentview"], obs["wrist"]])[None])
        proprio = torch.from_numpy(obs["state"][None].astype(np.float32))
        return pol.model.backbone.encoder(images, [instruction], proprio).geometry[0, :2].numpy() / 10


def gain(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per row, x projected on ref in units of |ref| (1: as ref, 0: nothing along it)."""
    return (x * ref).sum(1) / np.maximum((ref * ref).sum(1), 1e-9)


def rows_of_episode(pol: Policy, seed: int, steps: int) -> list[tuple]:
    env = TabletopEnv("pick_place", image_size=64)
    try:
        obs, _ = env.reset(seed=seed)
        target, rng, rows = env.episode.target, np.random.default_rng(seed), []
        for _ in range(steps):
            action = pol.infer_batch([obs], noise=rng.standard_normal((1, 10, 5)).astype(np.float32))[0]["actions"][0]
            offset = (env.object_pos(target) - env.tcp)[:2]
            est = encoder_offset(pol, obs, env.instruction)
            rows.append((*action[:2], *np.clip(offset / POS_SCALE, -1, 1), *offset, *est))
            if action[4] > 0:
                break
            obs, *_ = env.step(action)
        return rows
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="a `worldpilot train` run directory (tiny backbone)")
    ap.add_argument("--episodes", type=int, default=12, help="fresh scenes (seeds 10**6 + k)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    pol = Policy.from_checkpoint(a.checkpoint)
    r = np.array([row for k in range(a.episodes) for row in rows_of_episode(pol, 10**6 + k, 40)])
    act, ideal, true, est = r[:, 0:2], r[:, 2:4], r[:, 4:6], r[:, 6:8]
    dist = np.linalg.norm(true, axis=1) * 100

    for lo, hi in ((0, 2), (2, 5), (5, 10), (10, 60)):
        m = (dist >= lo) & (dist < hi)
        if m.any():
            print(f"hand {lo:>2}-{hi:<2} cm from the target ({m.sum():3d} decisions): action gain median "
                  f"{np.median(gain(act[m], ideal[m])):.2f}; encoder offset gain {np.median(gain(est[m], true[m])):.2f}, "
                  f"error {np.median(np.linalg.norm(est[m] - true[m], axis=1)) * 100:.2f} cm")


if __name__ == "__main__":
    main()

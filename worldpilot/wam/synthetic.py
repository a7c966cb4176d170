"""A small synthetic dataset with the LeRobotDataset interface (docs/INTERFACES.md), for WAM tests.

Coloured discs pushed towards a goal corner named in the instruction, on a coloured background, seen
from two views ("agentview": the whole table; "wrist": a 2x zoom that follows the disc). Actions are the
expert's velocity commands, so the future frame and the action chunk are predictable from the present
frame, the instruction and the state — exactly what the WAM has to learn. Fully deterministic in `seed`.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

COLOURS = {"red": (220, 40, 40), "green": (40, 190, 60), "blue": (40, 80, 230), "yellow": (230, 210, 40)}
GOALS = {"top left": (0.2, 0.2), "top right": (0.8, 0.2), "bottom left": (0.2, 0.8), "bottom right": (0.8, 0.8)}


class SyntheticDataset:
    camera_keys = ("observation.images.agentview", "observation.images.wrist")
    fps = 10

    def __init__(self, num_episodes: int = 8, episode_len: int = 30, image_size: int = 64, action_dim: int = 5,
                 state_dim: int = 8, action_horizon: int = 10, seed: int = 0, randomize: bool = False):
        self.action_horizon, self.action_dim, self.state_dim = action_horizon, action_dim, state_dim
        rng = np.random.default_rng(seed)
        images, states, actions, eps, frames, instr, self.episodes = [], [], [], [], [], [], []
        for e in range(num_episodes):
            colour = list(COLOURS)[rng.integers(len(COLOURS))]
            goal_name = list(GOALS)[rng.integers(len(GOALS))]
            goal = np.array(GOALS[goal_name])
            bg = rng.integers(60, 200, 3) if randomize else np.array([150, 130, 110])
            pos, vel = rng.uniform(0.3, 0.7, 2), np.zeros(2)
            start = len(eps)
            for t in range(episode_len):
                act = np.zeros(action_dim, np.float32)
                act[:2] = np.clip((goal - pos) * 0.25, -0.05, 0.05) / 0.05  # in [-1, 1]
                if action_dim > 2:
                    act[2] = 1.0 if np.linalg.norm(goal - pos) < 0.1 else -1.0  # "gripper"
                st = np.zeros(state_dim, np.float32)
                st[: min(state_dim, 8)] = np.r_[pos, vel, goal, act[2] if action_dim > 2 else 0, t / episode_len][
                    : min(state_dim, 8)]
                images.append(self._render(pos, COLOURS[colour], bg, image_size))
                states.append(st)
                actions.append(act)
                eps.append(e)
                frames.append(t)
                vel = act[:2] * 0.05
                pos = np.clip(pos + vel, 0.08, 0.92)
            instr.append(f"push the {colour} disc to the {goal_name}")
            self.episodes.append({"episode_index": e, "from": start, "to": len(eps), "dataset_from_index": start,
                                  "dataset_to_index": len(eps), "tasks": [instr[-1]]})
        self.images = np.stack(images)  # (N, V, H, W, 3) uint8
        self.state = np.stack(states)  # (N, S)
        self.action = np.stack(actions)  # (N, A), the action taken at each frame
        self.episode_index = np.asarray(eps, np.int64)
        self.frame_index = np.asarray(frames, np.int64)
        self._instructions = instr
        self.fingerprint = hashlib.sha256(self.images.tobytes() + self.action.tobytes()).hexdigest()[:16]
        self.stats = {k: {"mean": v.mean(0), "std": v.std(0), "min": v.min(0), "max": v.max(0)}
                      for k, v in (("observation.state", self.state), ("action", self.action))}

    @staticmethod
    def _render(pos, colour, bg, size) -> np.ndarray:
        yy, xx = np.mgrid[0:size, 0:size] / size
        views = []
        for zoom, centre in ((1.0, (0.5, 0.5)), (2.0, pos)):  # agentview, wrist (follows the disc)
            x = (xx - 0.5) / zoom + centre[0]
            y = (yy - 0.5) / zoom + centre[1]
            img = np.empty((size, size, 3), np.float32)
            img[:] = bg
            img[(np.abs(x - 0.25) < 0.08) & (np.abs(y - 0.7) < 0.08)] = (240, 240, 240)  # static block
            img[(x < 0) | (x > 1) | (y < 0) | (y > 1)] = (20, 20, 20)  # off the table
            img[(x - pos[0]) ** 2 + (y - pos[1]) ** 2 < 0.07**2] = colour
            views.append(img)
        return np.stack(views).astype(np.uint8)

    def __len__(self) -> int:
        return len(self.episode_index)

    def _episode(self, i: int) -> dict:
        return self.episodes[int(self.episode_index[i])]

    def future_frame_index(self, i: int, offset: int) -> int:
        """Global index of the frame `offset` steps after i, clamped to the episode's last frame."""
        return int(min(i + offset, self._episode(i)["dataset_to_index"] - 1))

    def frame_images(self, i: int) -> np.ndarray:
        return self.images[i]

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        end = self._episode(i)["dataset_to_index"]
        idx = np.minimum(np.arange(i, i + self.action_horizon), end - 1)
        return {
            "images": self.images[i],
            "state": self.state[i],
            "actions": self.action[idx],
            "action_mask": np.arange(i, i + self.action_horizon) < end,
            "instruction": self._episode(i)["tasks"][0],
            "episode_index": int(self.episode_index[i]),
            "frame_index": int(self.frame_index[i]),
            "index": i,
        }


def random_wam(dataset=None, seed: int = 0, **overrides):
    """An untrained TinyWAM whose zero-initialized outputs are perturbed, so every denoising step moves the
    sample (tests of step-taking, determinism and caching need that); statistics from `dataset` if given."""
    from worldpilot.wam.config import make_wam_config
    from worldpilot.wam.tiny_wam import TinyWAM

    if dataset is not None:
        overrides = {"state_dim": dataset.state_dim, "action_dim": dataset.action_dim, **overrides}
    torch.manual_seed(seed)
    wam = TinyWAM(make_wam_config("tiny", **overrides))
    with torch.no_grad():
        for p in wam.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    if dataset is not None:
        wam.set_stats(dataset.state.mean(0), dataset.state.std(0), dataset.action.mean(0), dataset.action.std(0))
    return wam.eval()

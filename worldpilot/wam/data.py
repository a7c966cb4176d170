"""Training data for the WAM: a dataset's frames read once into memory (a `FrameTable`).

Works with anything that has the LeRobotDataset interface of docs/INTERFACES.md (`ds[i]` dicts,
`ds.episodes`, `ds.future_frame_index`). Trajectory targets of length Tw are rebuilt from each frame's
first action, so they do not depend on the dataset's own `action_horizon`; steps past the episode end
repeat the last action and are masked out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm


@dataclass
class FrameTable:
    images: np.ndarray  # (N, V, H, W, 3) uint8
    state: np.ndarray  # (N, S) float32, raw units
    action: np.ndarray  # (N, A) float32, the action taken at each frame
    instruction: list[str]  # N strings
    episode: np.ndarray  # (N,) int64
    frame: np.ndarray  # (N,) int64
    index: np.ndarray  # (N,) int64, the dataset's global frame index
    future: np.ndarray  # (N,) int64, row of the frame `future_offset` ahead (clamped to the episode)
    last: np.ndarray  # (N,) int64, row of the last frame of each row's episode

    def __len__(self) -> int:
        return len(self.index)

    def chunks(self, rows: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Action chunks (len(rows), length, A) starting at each row, and their validity mask."""
        steps = rows[:, None] + np.arange(length)[None]  # (R, T)
        last = self.last[rows][:, None]
        return self.action[np.minimum(steps, last)], steps <= last


def episode_ids(ds) -> list[int]:
    return [int(e["episode_index"]) for e in ds.episodes]


def split_episodes(ds, holdout: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """(train, held-out) episode ids; at least one held out when holdout > 0 and there are 2+ episodes."""
    eps = episode_ids(ds)
    n_out = round(holdout * len(eps))
    if holdout > 0 and len(eps) > 1:
        n_out = min(max(1, n_out), len(eps) - 1)
    perm = np.random.default_rng(seed).permutation(len(eps))
    out = sorted(eps[i] for i in perm[:n_out])
    return [e for e in eps if e not in set(out)], out


def load_frames(ds, future_offset: int, episodes: list[int] | None = None, max_frames: int | None = None,
                desc: str = "reading frames", progress: bool = True) -> FrameTable:
    """Read the frames of `episodes` (all by default; evenly thinned to `max_frames` whole episodes)."""
    # positions (what ds[i] takes) of each episode; they equal global indices when the dataset holds every episode
    span = {int(e["episode_index"]): (int(e.get("from", e["dataset_from_index"])),
                                      int(e.get("to", e["dataset_to_index"]))) for e in ds.episodes}
    chosen = list(span) if episodes is None else list(episodes)
    if max_frames is not None:
        lengths = [span[e][1] - span[e][0] for e in chosen]
        if sum(lengths) > max_frames:
            keep = max(1, int(len(chosen) * max_frames / sum(lengths)))
            chosen = [chosen[int(i)] for i in np.linspace(0, len(chosen) - 1, keep).round().astype(int)]
    positions = [i for e in chosen for i in range(*span[e])]
    images, state, action, instr, ep, fr, idx = [], [], [], [], [], [], []
    for i in tqdm(positions, desc=desc, disable=not progress, leave=False):
        s = ds[i]
        images.append(np.asarray(s["images"], np.uint8))
        state.append(np.asarray(s["state"], np.float32).reshape(-1))
        action.append(np.asarray(s["actions"], np.float32)[0])
        instr.append(str(s["instruction"]))
        ep.append(int(s["episode_index"]))
        fr.append(int(s["frame_index"]))
        idx.append(int(s["index"]))
    index = np.asarray(idx, np.int64)
    row_of = {p: r for r, p in enumerate(positions)}
    future = np.asarray([row_of[int(ds.future_frame_index(i, future_offset))] for i in positions], np.int64)
    episode = np.asarray(ep, np.int64)
    last = np.empty(len(positions), np.int64)
    start = 0
    for r in range(1, len(positions) + 1):  # rows of one episode are contiguous
        if r == len(positions) or episode[r] != episode[start]:
            last[start:r] = r - 1
            start = r
    return FrameTable(np.stack(images), np.stack(state), np.stack(action), instr, episode,
                      np.asarray(fr, np.int64), index, future, last)

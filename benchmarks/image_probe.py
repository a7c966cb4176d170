"""Does a policy look at its cameras? Swap the images (or the instructions) between dataset samples and
measure how much the predicted chunk moves, with the same flow noise.

    python benchmarks/image_probe.py --checkpoint runs/demo/runs/baseline --data runs/demo/data/demos

Prints the mean |Δ| of the first 5 actions' xyz, in raw action units (the tabletop's lie in [-1, 1]), when
images are swapped, when instructions are swapped, and the error against the expert for reference.
A policy that ignores its images shows ~0 for the image swap.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from worldpilot.data.dataset import LeRobotDataset
from worldpilot.policy import Policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--episodes", type=int, default=16, help="samples (one per episode, 3 frames in)")
    p.add_argument("--words", default="push,slide", help="keep episodes whose instruction has one of these words")
    args = p.parse_args()
    torch.set_num_threads(1)
    ds = LeRobotDataset(args.data)
    policy = Policy.from_checkpoint(args.checkpoint)
    words = [w for w in args.words.split(",") if w]
    eps = [e for e in ds.episodes if not words or any(w in e["task"] for w in words)][: args.episodes]
    samples = [ds[e["from"] + 3] for e in eps]
    obs = [{"agentview": s["images"][0], "wrist": s["images"][1], "state": s["state"], "instruction": s["instruction"]}
           for s in samples]
    expert = np.stack([s["actions"] for s in samples])
    noise = np.zeros((len(obs), *expert.shape[1:]), np.float32)
    perm = np.roll(np.arange(len(obs)), 1)

    def predict(batch):
        return np.stack([o["actions"] for o in policy.infer_batch(batch, noise=noise)])

    base = predict(obs)
    swapped_img = predict([{**o, "agentview": obs[j]["agentview"], "wrist": obs[j]["wrist"]} for o, j in zip(obs, perm)])
    swapped_txt = predict([{**o, "instruction": obs[j]["instruction"]} for o, j in zip(obs, perm)])
    d = lambda a, b: float(np.abs(a - b)[:, :5, :3].mean())  # noqa: E731
    print(f"# image_probe: {args.checkpoint} on {len(obs)} samples of {args.data}")
    print(f"error vs expert {d(base, expert):.4f}   (predicting zeros: {d(0 * expert, expert):.4f})")
    print(f"change when images are swapped {d(base, swapped_img):.2e}   when instructions are swapped "
          f"{d(base, swapped_txt):.2e}")


if __name__ == "__main__":
    main()

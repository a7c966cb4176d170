"""How far off is the pretrained encoder's geometry, phase by phase of the scripted expert's episodes?

The privileged expert drives fresh scenes (seeds 10**6 + k); at every step the encoder reads the two rendered views,
the instruction and the hand state, and its target and goal offsets from the fingertips (xy) are compared with the
sim's. Prints, per task and expert phase, the median and p90 error in cm. A policy can only place as precisely as
this; `benchmarks/phase_gain.py` asks whether the head acts on it.

    python benchmarks/encoder_phase_error.py --tasks pick_place,stack,place_in_container --episodes 8
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch

from worldpilot.sim.grounding import geometry
from worldpilot.sim.tabletop import TabletopEnv
from worldpilot.sim.tabletop.expert import make_expert
from worldpilot.train.pretrain_encoder import load_grounded_encoder


def phase_errors(enc, task: str, episodes: int) -> dict[str, tuple[list[float], list[float]]]:
    """{phase: (target xy errors, goal xy errors)} in cm over the expert's steps of `episodes` fresh scenes."""
    errs: dict[str, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
    for k in range(episodes):
        env = TabletopEnv(task, image_size=enc.cfg.image_size)
        try:
            obs, _ = env.reset(seed=10**6 + k)
            expert = make_expert(env)
            for _ in range(env.max_steps):
                true = geometry(env)
                with torch.no_grad():
                    images = torch.from_numpy(np.stack([obs["agentview"], obs["wrist"]])[None])
                    proprio = torch.from_numpy(obs["state"][None].astype(np.float32)) if enc.hand_dim else None
                    est = enc(images, [env.instruction], proprio).geometry[0].numpy()
                tgt, goal = errs[expert.phase]
                tgt.append(float(np.hypot(*(est[0:2] - true[0:2]))) * 10)  # decimetres -> cm
                goal.append(float(np.hypot(*(est[3:5] - true[3:5]))) * 10)
                obs, _, term, trunc, _ = env.step(expert.act(obs))
                if term or trunc:
                    break
        finally:
            env.close()
    return errs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--enc", default="worldpilot/pretrained/tabletop_encoder", help="encoder directory")
    ap.add_argument("--tasks", default="pick_place,stack,place_in_container")
    ap.add_argument("--episodes", type=int, default=8, help="fresh scenes per task")
    a = ap.parse_args()
    torch.set_num_threads(1)
    enc = load_grounded_encoder(a.enc)
    for task in [t for t in a.tasks.split(",") if t]:
        print(task)
        for phase, (tgt, goal) in phase_errors(enc, task, a.episodes).items():
            print(f"  {phase:10s} {len(tgt):4d} steps: target {np.median(tgt):.2f} cm (p90 {np.quantile(tgt, 0.9):.2f}), "
                  f"goal {np.median(goal):.2f} cm (p90 {np.quantile(goal, 0.9):.2f})")


if __name__ == "__main__":
    main()

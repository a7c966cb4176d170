"""How far off the pretrained encoder's geometry is along expert episodes, per task and expert phase.

The grounding set's held-out scenes say how the encoder does on average; what decides a grasp or a placement
is how it does in the states a policy meets, phase by phase (above the target, descending, carrying, lowering).
This runs noise-free expert episodes on fresh seeds (2 * 10**6 + k, never used by collect, eval or the
grounding set), feeds every frame to the encoder and prints the median xy error (cm) of the target's and the
goal's offset from the fingertips (t, g) and of their world positions (T, G).

    python benchmarks/encoder_trajectories.py --enc worldpilot/pretrained/tabletop_encoder --episodes 2
"""

from __future__ import annotations

import argparse
import collections

import numpy as np
import torch

from worldpilot.sim.grounding import GOAL_TASKS, geometry
from worldpilot.sim.tabletop import TabletopEnv, make_expert
from worldpilot.sim.tabletop.tasks import TASKS
from worldpilot.train.pretrain_encoder import load_grounded_encoder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--enc", required=True, help="encoder directory (from `worldpilot pretrain-encoder`)")
    ap.add_argument("--episodes", type=int, default=2, help="expert episodes per task")
    a = ap.parse_args()
    torch.set_num_threads(1)
    enc = load_grounded_encoder(a.enc)
    errs: dict[tuple[str, str, str], list[float]] = collections.defaultdict(list)
    for task in TASKS:
        env = TabletopEnv(task, image_size=enc.cfg.image_size)
        for e in range(a.episodes):
            obs, _ = env.reset(seed=2 * 10**6 + e)
            expert = make_expert(env)
            frames, labels, phases, states = [], [], [], []
            for _ in range(env.max_steps):
                frames.append(np.stack([obs["agentview"], obs["wrist"]]))
                states.append(obs["state"])
                labels.append(geometry(env))
                phases.append(expert.phase)
                obs, _, term, trunc, _ = env.step(expert.act(obs))
                if term or trunc:
                    break
            with torch.no_grad():
                proprio = torch.from_numpy(np.stack(states).astype(np.float32)) if enc.hand_dim else None
                pred = enc(torch.from_numpy(np.stack(frames)), [env.instruction] * len(frames), proprio).geometry.numpy()
            err = (pred - np.stack(labels)) * 10  # cm
            for ph, row in zip(phases, err):
                errs[(task, ph, "t")].append(float(np.hypot(*row[0:2])))
                errs[(task, ph, "T")].append(float(np.hypot(*row[8:10])))
                if task in GOAL_TASKS:
                    errs[(task, ph, "g")].append(float(np.hypot(*row[3:5])))
                    errs[(task, ph, "G")].append(float(np.hypot(*row[11:13])))
        env.close()
    print(f"{'task':>18} {'phase':>12}  frames  target offset / position (t, T), goal offset / position (g, G): "
          "median xy error, cm")
    for task in TASKS:
        for ph in dict.fromkeys(p for (t, p, _) in errs if t == task):
            cells = [f"{k} {np.median(errs[(task, ph, k)]):5.2f}" for k in "tTgG" if (task, ph, k) in errs]
            print(f"{task:>18} {ph:>12}  {len(errs[(task, ph, 't')]):6d}  " + "   ".join(cells))


if __name__ == "__main__":
    main()

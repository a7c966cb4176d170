"""Does the policy make the expert's small corrections? On scenes the scripted expert drives (so the states are the
expert's, optionally with `--kick` shoves that put descents off the line), the policy's first action is compared
with the expert's clean action at every step, grouped by the expert's phase: the *gain* is the policy's xy action
projected on the expert's (1: as the expert, 0: no correction), over the steps whose expert xy action exceeds 0.3
(0.6 cm), beside the encoder's estimate of the target's offset on those steps (a head that ignores a right
estimate shows as a low action gain next to an encoder gain near 1).

    python benchmarks/phase_gain.py --checkpoint runs/demo/runs/baseline --task pick_place --episodes 10 --kick 0.5
    python benchmarks/phase_gain.py ... --train-seeds        # the demonstrations' own scenes (collect --seed 0)
    python benchmarks/phase_gain.py ... --mean               # start the flow from zeros instead of noise
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch
from action_gain import encoder_offset, gain  # a sibling script: benchmarks/ is on sys.path when run as one

from worldpilot.runtime.policy import Policy
from worldpilot.sim.collect import episode_seed
from worldpilot.sim.tabletop import TabletopEnv, make_expert
from worldpilot.sim.tabletop.tasks import TASKS


def episode_rows(pol: Policy, task: str, seed: int, noise: float, kick: float, mean: bool) -> list[tuple]:
    """(phase, policy action (5), expert clean action (5), encoder offset estimate (2), true offset (2)) per step."""
    env = TabletopEnv(task, image_size=64)
    try:
        obs, _ = env.reset(seed=seed)
        expert, rng, rows = make_expert(env, noise=noise, seed=seed, kick=kick), np.random.default_rng(seed), []
        for _ in range(env.max_steps):
            executed, clean = expert.act_pair(obs)
            start = np.zeros((1, 10, 5), np.float32) if mean else rng.standard_normal((1, 10, 5)).astype(np.float32)
            action = pol.infer_batch([obs], noise=start)[0]["actions"][0]
            est = encoder_offset(pol, obs, env.instruction)
            true = (env.object_pos(env.episode.target) - env.tcp)[:2]
            rows.append((expert.phase, action[:5], clean[:5], est, true))
            obs, _, terminated, truncated, _ = env.step(executed)
            if terminated or truncated:
                break
        return rows
    finally:
        env.close()


def report(rows: list[tuple]) -> None:
    by_phase = defaultdict(list)
    for r in rows:
        by_phase[r[0]].append(r[1:])
    for phase, rs in by_phase.items():
        act, ref, est, true = (np.array([r[i] for r in rs]) for i in range(4))
        big = np.abs(ref[:, :2]).max(1) > 0.3
        line = f"{phase:12s} {len(rs):4d} steps, {big.sum():3d} with an xy correction > 0.3"
        if big.any():
            line += (f": action gain {np.median(gain(act[big, :2], ref[big, :2])):5.2f}; encoder offset gain "
                     f"{np.median(gain(est[big], true[big])):5.2f}, error "
                     f"{np.median(np.linalg.norm(est[big] - true[big], axis=1)) * 100:.2f} cm, hand "
                     f"{np.median(np.linalg.norm(true[big], axis=1)) * 100:.1f} cm from the target")
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="a `worldpilot train` run directory (tiny backbone)")
    ap.add_argument("--task", default="pick_place", choices=list(TASKS))
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--noise", type=float, default=0.2, help="the expert's executed-action noise (collect's)")
    ap.add_argument("--kick", type=float, default=0.0, help="the expert's shoves (collect --kick)")
    ap.add_argument("--train-seeds", action="store_true",
                    help="the scenes of `collect --seed 0` (with the same --noise / --kick: the training states)")
    ap.add_argument("--mean", action="store_true", help="start the flow from zeros (its mean), not from noise")
    a = ap.parse_args()
    torch.set_num_threads(1)
    pol = Policy.from_checkpoint(a.checkpoint)
    k0 = list(TASKS).index(a.task)
    seeds = [episode_seed(0, k0 + len(TASKS) * k, 0) if a.train_seeds else 10**6 + k for k in range(a.episodes)]
    report([r for s in seeds for r in episode_rows(pol, a.task, s, a.noise, a.kick, a.mean)])


if __name__ == "__main__":
    main()

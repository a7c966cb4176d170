"""How much position error does a grasp tolerate? The scripted expert, privileged and without rendering, with the
target's position it reads shifted by a fixed xy offset per episode (`bias`, a random direction) or by fresh
Gaussian noise at every step (`noise`, std per axis). Separates the sim's grasp physics (a fixed error) from
what per-frame jitter does to a controller that waits until it is within tolerance (the experts do).

    python benchmarks/grasp_tolerance.py --task pick_place --episodes 16
"""

from __future__ import annotations

import argparse

import numpy as np

from worldpilot.sim.rollout import Rollout
from worldpilot.sim.tabletop import TabletopEnv
from worldpilot.sim.tabletop.expert import make_expert


def episode(env: TabletopEnv, seed: int, kind: str, cm: float) -> bool:
    env.reset(seed=seed)
    target, expert = env.episode.target, make_expert(env)
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi)
    bias = cm / 100 * np.array([np.cos(ang), np.sin(ang), 0.0])
    true = env.object_pos

    class Shifted:  # the expert, reading the target's position shifted (a fresh draw each step for `noise`)
        def act_pair(self, obs=None):
            shift = bias if kind == "bias" else np.r_[rng.normal(0, cm / 100, 2), 0.0]
            # only the expert reads the shifted position; the env's own step and success check read the true one
            env.object_pos = lambda name, _s=shift: true(name) + (_s if name == target else 0.0)
            try:
                action = expert.act(None)
            finally:
                del env.__dict__["object_pos"]
            return action, action

    run = Rollout(env, Shifted())  # physics only, until success or the step limit (worldpilot/sim/rollout.py)
    for _ in run:
        pass
    return run.success


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--episodes", type=int, default=16, help="episodes per setting (seeds 5 * 10**6 + k)")
    ap.add_argument("--cm", default="0,0.5,1,1.5,2,3", help="error sizes to try, cm")
    a = ap.parse_args()
    env = TabletopEnv(a.task, image_size=16)
    try:
        for kind in ("bias", "noise"):
            for cm in (float(c) for c in a.cm.split(",")):
                ok = sum(episode(env, 5 * 10**6 + k, kind, cm) for k in range(a.episodes))
                print(f"{a.task} {kind} {cm:.1f} cm: {ok}/{a.episodes}", flush=True)
    finally:
        env.close()


if __name__ == "__main__":
    main()

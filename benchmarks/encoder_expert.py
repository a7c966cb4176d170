"""Is the encoder's geometry precise enough to act on? The scripted expert, driven by the pretrained encoder's
estimates instead of the sim's true positions and yaw (recomputed from the rendered views at every step).

An upper bound on what a policy that reads only the encoder's geometry could do with the experts' plans; `--mode
true` feeds the same harness the true geometry (the check that the harness itself is sound).

    python benchmarks/encoder_expert.py --enc worldpilot/pretrained/tabletop_encoder --episodes 10
    python benchmarks/encoder_expert.py --enc worldpilot/pretrained/tabletop_encoder --mode position   # world positions, not offsets
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from worldpilot.model.backbone import GroundedEncoder
from worldpilot.sim.grounding import geometry
from worldpilot.sim.tabletop import TabletopEnv
from worldpilot.sim.tabletop.expert import make_expert
from worldpilot.train.pretrain_encoder import load_grounded_encoder

PATCHED = ("object_pos", "plate_pos", "container_pos", "object_yaw")


def run_episode(enc: GroundedEncoder, task: str, seed: int, mode: str) -> bool:
    env = TabletopEnv(task, image_size=enc.cfg.image_size)
    try:
        obs, _ = env.reset(seed=seed)
        expert, ep = make_expert(env), env.episode
        true = {m: getattr(env, m) for m in PATCHED}
        for _ in range(env.max_steps):
            if mode == "true":
                g = geometry(env)
            else:
                with torch.no_grad():
                    images = torch.from_numpy(np.stack([obs["agentview"], obs["wrist"]])[None])
                    proprio = torch.from_numpy(obs["state"][None].astype(np.float32)) if enc.hand_dim else None
                    g = enc(images, [env.instruction], proprio).geometry[0].numpy()
            tcp = env.tcp.copy()
            target = tcp + g[0:3] / 10 if mode != "position" else g[8:11] / 10
            goal = tcp + g[3:6] / 10 if mode != "position" else g[11:14] / 10
            yaw = float(np.arctan2(g[6], g[7]) / 4)
            # only the expert reads the estimates: the accessors are patched around its call, never around the
            # env's own step and success check
            env.object_pos = lambda n, _o=true["object_pos"]: (target.copy() if n == ep.target else
                                                                goal.copy() if task == "stack" and n == ep.goal
                                                                else _o(n))
            env.plate_pos = lambda c, _p=true["plate_pos"]: goal.copy() if c == ep.goal else _p(c)
            env.container_pos = lambda: goal.copy()
            env.object_yaw = lambda n, _y=true["object_yaw"]: yaw if n == ep.target else _y(n)
            try:
                action = expert.act(obs)
            finally:
                for m in PATCHED:
                    del env.__dict__[m]
            obs, _, term, trunc, _ = env.step(action)
            if term or trunc:
                return bool(term)
        return False
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--enc", required=True, help="encoder directory (from `worldpilot pretrain-encoder`)")
    ap.add_argument("--episodes", type=int, default=10, help="fresh scenes per task (seeds 10**6 + k)")
    ap.add_argument("--tasks", default="pick_place,place_in_container,stack")
    ap.add_argument("--mode", choices=("offset", "position", "true"), default="offset",
                    help="the encoder's offsets from the fingertips, its world positions, or the true geometry")
    a = ap.parse_args()
    torch.set_num_threads(1)
    enc = load_grounded_encoder(a.enc)
    total = 0
    tasks = [t for t in a.tasks.split(",") if t]
    for task in tasks:
        ok = sum(run_episode(enc, task, 10**6 + k, a.mode) for k in range(a.episodes))
        total += ok
        print(f"{task}: {ok}/{a.episodes}", flush=True)
    print(f"mode {a.mode}: {total}/{a.episodes * len(tasks)} solved")


if __name__ == "__main__":
    main()

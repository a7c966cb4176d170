"""The WAM's trajectory error online: on the states a closed-loop rollout visits, against the scripted expert's own
next actions from the same state (the lookahead `eval --oracle-prior` uses), per perturbation axis.

    python benchmarks/wam_online_error.py --wam worldpilot/pretrained/tabletop_wam_v4 --episodes 3 \
        --axes id,camera,light,background [--driver wam|expert]

The rollout is driven by the WAM's own chunk (`--driver wam`, replanning every 2 actions as the demo's evaluation:
the states `wam-only` meets) or by the expert (`--driver expert`: the states of a demonstration). At every decision
the WAM's Ã (B, 10, A) and the expert's next 10 clean actions are compared: MSE over the chunk and over its first
2 actions (the executed ones), in raw action units, with the mean-chunk baseline's MSE beside them. Episodes:
`--episodes` per task and level (levels 1, 3 and 5 of each perturbed axis; the unperturbed `id` group once),
seeded as the evaluation seeds its episodes. These are the "online" figures beside report.json's in-sample and
held-out ones (docs/wam.md).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch


def run_axis(wam, axis: str, levels: list[int], episodes: int, driver: str, replan: int = 2) -> dict:
    from worldpilot.eval.rollout import episode_seed
    from worldpilot.sim.perturbations import Perturbation
    from worldpilot.sim.tabletop.env import TabletopEnv
    from worldpilot.sim.tabletop.expert import make_expert
    from worldpilot.sim.tabletop.oracle import expert_lookahead
    from worldpilot.sim.tabletop.tasks import TASKS
    from worldpilot.types import Observation

    k = wam.cfg.traj_len
    mean = wam.mean_chunk.numpy()
    sq, sq2, sqm, n, successes, runs = 0.0, 0.0, 0.0, 0, 0, 0
    for task in TASKS:
        env = TabletopEnv(task)
        for lv in levels:
            for e in range(episodes):
                seed = episode_seed(0, axis, lv, e)
                env.set_perturbation(None if axis == "id" else Perturbation(axis, lv, seed))
                obs, _ = env.reset(seed=seed)
                expert = make_expert(env)
                chunk, t, done = [], 0, False
                while not done and t < env.max_steps:
                    look = expert_lookahead(env, expert, k)
                    o = Observation(torch.from_numpy(np.stack([obs["agentview"], obs["wrist"]])[None]),
                                    [obs["instruction"]], torch.from_numpy(obs["state"][None].astype(np.float32)))
                    traj = wam.predict(o).trajectory[0].numpy()
                    sq += float(((traj - look) ** 2).mean())
                    sq2 += float(((traj[:2] - look[:2]) ** 2).mean())
                    sqm += float(((mean - look) ** 2).mean())
                    n += 1
                    chunk = list(traj[:replan]) if driver == "wam" else list(look[:replan])
                    for a in chunk:
                        expert.act()  # the expert follows the episode (its plan advances with the state)
                        obs, _, term, trunc, info = env.step(a)
                        t += 1
                        if term or trunc or info.get("success"):
                            done = True
                            successes += bool(info.get("success", term))
                            break
                runs += 1
    return {"decisions": n, "traj_mse": round(sq / n, 5), "traj_mse_first2": round(sq2 / n, 5),
            "traj_mse_mean_chunk": round(sqm / n, 5), "episodes": runs, "driver_success": round(successes / runs, 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wam", default="worldpilot/pretrained/tabletop_wam_v4")
    p.add_argument("--episodes", type=int, default=2, help="per task and level")
    p.add_argument("--axes", default="id,camera,light,background")
    p.add_argument("--levels", default="1,3,5", help="levels of the perturbed axes")
    p.add_argument("--driver", default="wam", choices=("wam", "expert"))
    p.add_argument("--out", default=None, help="also write the figures to this JSON file")
    args = p.parse_args()
    torch.set_num_threads(1)
    from worldpilot.wam import load_wam

    wam = load_wam(args.wam)
    levels = [int(x) for x in args.levels.split(",")]
    res = {}
    for axis in [a for a in args.axes.split(",") if a]:
        res[axis] = run_axis(wam, axis, [0] if axis == "id" else levels, args.episodes, args.driver)
        print(axis, json.dumps(res[axis]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"wam": args.wam, "driver": args.driver, "episodes": args.episodes, "axes": res}, f, indent=2)


if __name__ == "__main__":
    main()

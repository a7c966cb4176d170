"""Does the renderer change what a policy does? The fast renderer against robosuite's own on LIBERO-Plus instances.

    MUJOCO_GL=egl python benchmarks/libero_render_probe.py --checkpoint RUN --libero-plus-root CLONE \
        --categories camera,robot,language,noise,background --limit 10 --json probe.json

For each selected runnable instance, the same scene under the release's protocol (`--protocol release`: simulator
seed 7, the instance's first initial state, the 10 settling steps) is drawn twice: by the project's fast renderer
(simplified meshes, at the policy's size) and by robosuite's own (full meshes, 256 px, turned by 180 degrees and
INTER_AREA-resized to 224, then to the policy's size). Reported per instance and on average: the states' largest
difference (0: the same scene), the mean absolute pixel difference per camera (of 255), and the policy's first chunk
on each frame with the same flow noise: the mean absolute difference of its arm actions, against the same policy's
difference between two flow noises on the fast frame (the spread the policy has anyway), between the fast frame and
black frames (whether it reads its images at all: a policy that does not is no probe of a renderer), and between
consecutive instances of a category (`actions_between_instances_other_noise`: each instance draws its own flow noise,
so this mixes the scene's change with the noise's). A renderer that is a valid stand-in moves the actions less than the
policy's own spread. The episodes themselves are `eval --protocol release` with and without `--renderer fast`
(docs/libero.md, "The release's protocol").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _chunk(policy, obs, noise) -> np.ndarray:
    return np.asarray(policy.infer_batch([obs], noise=noise[None])[0]["actions"], np.float64)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="a LIBERO policy's RUN directory")
    p.add_argument("--libero-plus-root", required=True, help="a clone of https://github.com/sylvestf/LIBERO-plus")
    p.add_argument("--categories", default="camera,robot,language,noise,background")
    p.add_argument("--limit", type=int, default=10, help="instances per category, evenly spaced over its ids")
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from worldpilot.eval.rollout import episode_seed
    from worldpilot.runtime.policy import Policy
    from worldpilot.sim.libero import plus
    from worldpilot.sim.libero.env import LiberoEnv

    insts = [i for i in plus.catalog(args.libero_plus_root, categories=tuple(args.categories.split(",")),
                                     limit=args.limit) if i.runnable]
    policy = Policy.from_checkpoint(args.checkpoint, seed=0)
    size, k, a = int(policy.image_size), int(policy.metadata["action_horizon"]), int(policy.metadata["action_dim"])
    envs: dict = {}
    rows, t0 = [], time.perf_counter()
    for inst in insts:
        obs = {}
        for r in ("fast", "native"):
            env = envs.get((r, inst.task))
            if env is None:
                env = envs[(r, inst.task)] = LiberoEnv(inst.task, image_size=size, renderer=r, protocol="release")
            env.set_perturbation(inst)
            obs[r] = env.reset(seed=episode_seed(7, inst.axis, inst.level, inst.id))[0]
        rng = np.random.default_rng(inst.id)
        n1, n2 = rng.standard_normal((2, k, a), dtype=np.float32)
        fast, native, fast2 = _chunk(policy, obs["fast"], n1), _chunk(policy, obs["native"], n1), \
            _chunk(policy, obs["fast"], n2)
        blank = _chunk(policy, {**obs["fast"], **{c: np.zeros_like(obs["fast"][c]) for c in ("agentview", "wrist")}}, n1)
        rows.append({"key": inst.key, "axis": inst.axis, "level": inst.level,
                     "state_diff": float(np.abs(obs["fast"]["state"] - obs["native"]["state"]).max()),
                     **{f"pixels_{c}": float(np.abs(obs["fast"][c].astype(float) - obs["native"][c]).mean())
                        for c in ("agentview", "wrist")},
                     "actions_renderer": float(np.abs(fast - native)[:, :6].mean()),
                     "actions_flow_noise": float(np.abs(fast - fast2)[:, :6].mean()),
                     "actions_blank_images": float(np.abs(fast - blank)[:, :6].mean()),
                     "grip_renderer": float(np.mean(np.sign(fast[:, 6]) != np.sign(native[:, 6]))),
                     "fast_chunk": fast.round(4).tolist()})
        print(f"{inst.key:28s} {inst.axis:10s} pixels {rows[-1]['pixels_agentview']:5.1f} / "
              f"{rows[-1]['pixels_wrist']:5.1f}, actions renderer {rows[-1]['actions_renderer']:.4f} vs flow noise "
              f"{rows[-1]['actions_flow_noise']:.4f}", flush=True)
    for e in envs.values():
        e.close()
    # between two instances of a category: the fast chunks of consecutive instances (each with its own flow noise)
    between = [float(np.abs(np.asarray(x["fast_chunk"]) - np.asarray(y["fast_chunk"]))[:, :6].mean())
               for x, y in zip(rows, rows[1:]) if x["axis"] == y["axis"]]
    mean = {m: float(np.mean([r[m] for r in rows])) for m in ("state_diff", "pixels_agentview", "pixels_wrist",
                                                             "actions_renderer", "actions_flow_noise", "actions_blank_images",
                                                             "grip_renderer")}
    mean["actions_between_instances_other_noise"] = float(np.mean(between)) if between else None
    out = {"checkpoint": args.checkpoint, "instances": len(rows), "mean": mean, "wall_s": round(time.perf_counter() - t0, 1),
           "rows": [{k2: v for k2, v in r.items() if k2 != "fast_chunk"} for r in rows]}
    print(json.dumps(out["mean"], indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

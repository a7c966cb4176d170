"""Recipe probe: train a `baseline` policy on a dataset for N steps (in-process, one core) and roll it out on
fresh tabletop scenes, all envs in lockstep. A quick A/B tool for the embedded recipe, cheaper than the full
`worldpilot train` + `worldpilot eval` chain (no perturbations, no reports); the README's recipe table was made
with it.

    python benchmarks/recipe_probe.py --data runs/demo/data/demos --enc worldpilot/pretrained/tabletop_encoder --steps 4000
    python benchmarks/recipe_probe.py ... --state-drop 0.3 --clamp 0.2     # the issue's other levers
    python benchmarks/recipe_probe.py ... --tune                           # train the encoder too (no cache)
    python benchmarks/recipe_probe.py ... --eval-only --save pol.pt --train-seeds
    python benchmarks/recipe_probe.py ... --oracle        # privileged: the true geometry instead of the encoder's
    python benchmarks/recipe_probe.py ... --noise-scale 0 # sample from the flow's mean start (no noise)
    python benchmarks/recipe_probe.py ... --replan 2 --lead-weight 8  # weigh the 2 executed actions 8x in the loss

Training: AdamW, 100 warm-up steps, cosine to 0.1 x lr, clip 1.0, EMA 0.995 (as `worldpilot train`); the
encoder frozen and cached (`encode_frames`) unless --tune (then at 0.3 x lr). Evaluation: --eval-per-task
scenes per task with seeds 10**6 + k (never used by collect), or the collect seeds with --train-seeds; chunks
of 10 actions, the first --replan executed; prints the successes per task.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
import torch.nn as nn

from worldpilot.config import make_config
from worldpilot.data.normalize import Normalizer
from worldpilot.data.reader import LeRobotDataset
from worldpilot.model.world_pilot import WorldPilot
from worldpilot.train.loader import BatchLoader, encode_frames
from worldpilot.train.pretrain_encoder import check_encoder_config, load_encoder
from worldpilot.types import Observation


def oracle_geometry(data: str, n_frames: int, ds) -> torch.Tensor:
    """The true geometry (sim.grounding.geometry) of every frame of a `worldpilot collect` dataset, by replaying
    its episodes from their seeds without rendering (checked: the replayed states equal the stored ones)."""
    import json
    from pathlib import Path

    from worldpilot.sim.collect import episode_seed
    from worldpilot.sim.grounding import geometry
    from worldpilot.sim.tabletop import TabletopEnv, expert_steps

    meta = json.loads((Path(data) / "meta" / "worldpilot_collect.json").read_text())
    tasks, labels, states, k = meta["tasks"], [], [], 0
    envs = {t: TabletopEnv(t, image_size=meta["image_size"]) for t in tasks}
    while len(labels) < n_frames:
        env = envs[tasks[k % len(tasks)]]
        for _ in expert_steps(env, episode_seed(meta["seed"], k, 0), meta["noise"]):
            labels.append(geometry(env))
            states.append(env._state())
        k += 1
    for i in range(0, n_frames, max(1, n_frames // 50)):
        if not np.allclose(states[i], ds[i]["state"]):
            raise SystemExit(f"--oracle: frame {i} does not replay (a discarded rollout shifts the seeds)")
    return torch.from_numpy(np.stack(labels[:n_frames]))


def with_oracle(e, envs: list, live: list[int]):
    """The encoder's outputs with the geometry replaced by the sim's own (privileged)."""
    from worldpilot.sim.grounding import geometry

    e.geometry = torch.from_numpy(np.stack([geometry(envs[i]) for i in live]))
    return e


def train(m: WorldPilot, ds, norm: Normalizer, a) -> None:
    feats = None if a.tune else encode_frames(m.backbone.encoder, ds, progress=False)
    if a.oracle or a.oracle_train:
        true = oracle_geometry(a.data, len(ds), ds).to(feats.geometry.dtype)
        if a.oracle_mix < 1:  # a share of the frames keeps the encoder's own geometry
            keep = torch.rand(len(ds), generator=torch.Generator().manual_seed(1)) >= a.oracle_mix
            true[keep] = feats.geometry[keep]
        feats.geometry = true
    loader = BatchLoader(ds, norm, None, a.bs, 0, ds.action_dim, ds.state_dim, features=feats)
    params = [p for p in m.parameters() if p.requires_grad]
    enc = {id(p) for p in m.backbone.encoder.parameters()}
    groups = [{"params": [p for p in params if id(p) not in enc], "scale": 1.0},
              {"params": [p for p in params if id(p) in enc], "scale": 0.3}]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], a.lr, weight_decay=0.01)
    ema = {k: v.detach().clone() for k, v in m.state_dict().items()}
    m.train()
    t0 = time.time()
    for it in range(a.steps):
        lr = a.lr * min(1, (it + 1) / 100) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / a.steps)))
        for g in opt.param_groups:
            g["lr"] = lr * g["scale"]
        loss, logs = m.compute_loss(loader(it))
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        with torch.no_grad():
            d = min(0.995, (1 + it) / (10 + it))
            for k, v in m.state_dict().items():
                if v.dtype.is_floating_point:
                    ema[k].mul_(d).add_(v, alpha=1 - d)
        if it % 500 == 0 or it == a.steps - 1:
            print(f"step {it}: loss {logs['loss']:.4f} action_mse {logs['action_mse']:.4f}, "
                  f"{(it + 1) * a.bs / (time.time() - t0):.0f} samples/s", flush=True)
    m.load_state_dict(ema)


@torch.no_grad()
def evaluate(m: WorldPilot, norm: Normalizer, a) -> dict[str, list[bool]]:
    from worldpilot.sim.tabletop import TabletopEnv
    from worldpilot.sim.tabletop.tasks import TASKS

    m.eval()
    specs = [(t, k if a.train_seeds else 10**6 + k) for t in TASKS for k in range(a.eval_per_task)]
    envs = [TabletopEnv(t, image_size=64) for t, _ in specs]
    obs = [e.reset(seed=s)[0] for e, (_, s) in zip(envs, specs)]
    done, succ, chunk = [False] * len(envs), [False] * len(envs), [None] * len(envs)
    grasp_cm: list[float | None] = [None] * len(envs)  # tcp-to-target xy distance when the gripper first closes
    gen, step = torch.Generator().manual_seed(0), 0
    while not all(done):
        live = [i for i in range(len(envs)) if not done[i]]
        if step % a.replan == 0:
            im = torch.from_numpy(np.stack([np.stack([obs[i]["agentview"], obs[i]["wrist"]]) for i in live]))
            raw = np.stack([obs[i]["state"] for i in live]).astype(np.float32)
            st = torch.from_numpy(norm.normalize("observation.state", raw))
            o = Observation(im, [obs[i]["instruction"] for i in live], st, proprio=torch.from_numpy(raw))
            if a.oracle:
                o.encoded = with_oracle(m.backbone.encoder(im, o.instruction, o.proprio), envs, live)
            noise = torch.randn(len(live), 10, 5, generator=gen) * a.noise_scale
            ch = m.sample_actions(o, noise=noise, num_steps=a.nsteps)
            ch = norm.unnormalize("action", ch.numpy())
            for j, i in enumerate(live):
                chunk[i] = ch[j]
        for i in live:
            action = chunk[i][step % a.replan]
            target = envs[i].episode.target
            picks = envs[i].task in ("pick_place", "place_in_container", "stack")  # push closes a fist far away
            if action[4] > 0 and grasp_cm[i] is None and picks:
                grasp_cm[i] = float(np.hypot(*(envs[i].tcp - envs[i].object_pos(target))[:2]) * 100)
            obs[i], _, term, trunc, _ = envs[i].step(action)
            if term or trunc:
                done[i], succ[i] = True, bool(term)
        step += 1
    for name, ok in (("successes", True), ("failures", False)):
        d = [g for g, s_ in zip(grasp_cm, succ) if g is not None and s_ == ok]
        if d:
            print(f"pick tasks, first gripper close, tcp to target (xy), {name}: median {np.median(d):.1f} cm "
                  f"(p90 {np.quantile(d, 0.9):.1f}, {len(d)} episodes)")
    per: dict[str, list[bool]] = {}
    for (t, _), ok in zip(specs, succ):
        per.setdefault(t, []).append(ok)
    return per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="LeRobot dataset (from `worldpilot collect`)")
    ap.add_argument("--enc", required=True, help="pretrained encoder (from `worldpilot pretrain-encoder`)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--bs", type=int, default=64)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--clamp", type=float, default=0.05, help="min (1 - tau) in w(tau)")
    ap.add_argument("--state-drop", type=float, default=0.0)
    ap.add_argument("--tune", action="store_true", help="train the encoder too")
    ap.add_argument("--eval-per-task", type=int, default=10)
    ap.add_argument("--replan", type=int, default=5)
    ap.add_argument("--nsteps", type=int, default=4, help="Euler steps")
    ap.add_argument("--train-seeds", action="store_true", help="evaluate on the scenes of the demonstrations")
    ap.add_argument("--save", default="recipe_probe_policy.pt", help="where the trained weights go (torch.save)")
    ap.add_argument("--eval-only", action="store_true", help="load --save instead of training")
    ap.add_argument("--oracle", action="store_true",
                    help="privileged upper bound: the sim's true geometry replaces the encoder's, in training and "
                         "evaluation (needs the dataset's worldpilot_collect.json, no discarded rollouts)")
    ap.add_argument("--oracle-train", action="store_true",
                    help="the sim's true geometry in training only; evaluation reads the encoder's (as deployed)")
    ap.add_argument("--oracle-mix", type=float, default=1.0,
                    help="with --oracle / --oracle-train: the share of training frames given the true geometry")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="scale of the flow's start noise at evaluation")
    ap.add_argument("--cond-token", action="store_true", help="HeadConfig.cond_token (geometry token in adaLN)")
    ap.add_argument("--lead-weight", type=float, default=1.0,
                    help="HeadConfig.lead_weight: the chunk loss's weight on its first --replan actions (train's)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    sd, meta = load_encoder(a.enc)
    cfg = make_config("baseline", backbone=dict(freeze_encoder=not a.tune,
                                                hand_state_dim=meta["backbone"].get("hand_state_dim", 0)),
                      head=dict(state_dropout=a.state_drop, cond_token=a.cond_token, lead_weight=a.lead_weight,
                                lead_steps=a.replan),
                      flow=dict(min_one_minus_tau=a.clamp))
    check_encoder_config(meta, cfg.backbone, a.enc)
    m = WorldPilot(cfg).load_encoder(sd)
    ds = LeRobotDataset(a.data, action_horizon=cfg.action_horizon)
    norm = Normalizer.from_dataset_stats(ds.stats, {"action": "mean_std", "observation.state": "mean_std"})
    if a.eval_only:
        m.load_state_dict(torch.load(a.save, weights_only=True))
    else:
        train(m, ds, norm, a)
        torch.save(m.state_dict(), a.save)
    t0 = time.time()
    per = evaluate(m, norm, a)
    n = sum(sum(v) for v in per.values())
    print(f"success {n}/{sum(len(v) for v in per.values())} in {time.time() - t0:.0f} s:",
          ", ".join(f"{t} {sum(v)}/{len(v)}" for t, v in per.items()))


if __name__ == "__main__":
    main()

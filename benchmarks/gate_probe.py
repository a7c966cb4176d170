"""What an uncertainty-gated policy's gate does on fresh scenes: the WAM's uncertainty (spread over noise draws) and
the gate values g_latent, g_action it gives, unperturbed and at the hard perturbation levels.

    python benchmarks/gate_probe.py --checkpoint runs/gate/gated_s0/run [--scenes 4]

Per condition: --scenes reset scenes of every task (the first observation of an episode, the same seeds for every
condition), the online prior with its uncertainty (`Policy.prior_for`, as a decision computes it), then the gate.
A gate that reads the uncertainty closes (g < its unperturbed value) where the WAM is less sure.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

from worldpilot.runtime.policy import Policy
from worldpilot.sim.perturbations import Perturbation
from worldpilot.sim.tabletop import TASKS, TabletopEnv

CONDITIONS = [(None, 0), ("camera", 4), ("camera", 5), ("noise", 4), ("noise", 5), ("layout", 4), ("layout", 5),
              ("light", 5), ("background", 5)]


def probe(policy: Policy, axis: str | None, level: int, scenes: int) -> tuple[np.ndarray, np.ndarray]:
    """(uncertainty (N, 2), gates (N, 2)) over `scenes` scenes of every task."""
    obs = []
    for task in TASKS:
        for k in range(scenes):
            pert = Perturbation(axis, level, 1000 + k) if axis else None
            env = TabletopEnv(task, image_size=policy.image_size, perturbation=pert)
            obs.append(env.reset(seed=1000 + k)[0])
    _, wam_obs = policy.to_observations(obs)
    prior = policy.prior_for(wam_obs, list(range(len(obs))))
    with torch.no_grad():
        gates = policy.model.gates(prior)
    return prior.uncertainty.numpy(), gates.numpy()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a RUN trained with `train --uncertainty-gate`")
    p.add_argument("--wam", default=None)
    p.add_argument("--scenes", type=int, default=4, help="scenes per task and condition")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    policy = Policy.from_checkpoint(args.checkpoint, wam=args.wam)
    if policy.model.gate is None:
        p.error(f"--checkpoint: {args.checkpoint} has no uncertainty gate (train it with --uncertainty-gate)")
    print("| condition | latent spread | trajectory spread | g_latent | g_action |\n| --- | ---: | ---: | ---: | ---: |")
    for axis, level in CONDITIONS:
        u, g = probe(policy, axis, level, args.scenes)
        name = "unperturbed" if axis is None else f"{axis} {level}"
        print(f"| {name} | {u[:, 0].mean():.4f} | {u[:, 1].mean():.4f} | {g[:, 0].mean():.3f} ± {g[:, 0].std():.3f} | "
              f"{g[:, 1].mean():.3f} ± {g[:, 1].std():.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""WAM calls per episode of a reusing `full` policy against the feature trigger's threshold F: the numbers to
choose `--prior-feature-trigger` by (how far the VLA's pooled features move per decision depends on the backbone).

    python benchmarks/trigger_calibration.py --checkpoint runs/study/cells/full_s0/run --wam runs/study/wam/main \
        --thresholds 0.1,0.2,0.3,0.5 --every 8 [--episodes 2] [--out runs/trigger_calibration]

Each threshold is one `eval` (unperturbed, camera and layout at level 3; --episodes per (axis, level)) of the same
scenes; printed: F, WAM calls and decisions per episode.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from worldpilot.eval.suite import EvalRun, evaluate
from worldpilot.runtime.prior_plan import PriorPlan


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a full RUN directory")
    p.add_argument("--wam", default=None, help="its WAM (default: the one the checkpoint names)")
    p.add_argument("--thresholds", type=lambda s: [float(x) for x in s.split(",")], default=[0.1, 0.2, 0.3, 0.5])
    p.add_argument("--every", type=int, default=8, help="the longest reuse (decisions)")
    p.add_argument("--episodes", type=int, default=2, help="episodes per (axis, level)")
    p.add_argument("--replan-every", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("runs/trigger_calibration"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print("| F | WAM calls / episode | decisions / episode |\n| ---: | ---: | ---: |")
    for f in args.thresholds:
        res = evaluate(args.checkpoint, EvalRun(
            out=args.out / f"F{f:g}", episodes=args.episodes, axes=("camera", "layout"), levels=(3,),
            replan_every=args.replan_every, workers=1, envs_per_worker=8, videos=0, no_progress=True,
            prior=PriorPlan(every=args.every, feature_trigger=f), wam=args.wam))
        t = res["timing"]
        print(f"| {f:g} | {t['wam_calls_per_episode']:.1f} | {t['decisions_per_episode']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

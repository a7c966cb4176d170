"""Refit a trained world-action WAM's inverse dynamics (`train-wam --trajectory inverse`) under variants of its
recipe, the world predictor kept, and report each variant's trajectory error on held-out demonstrations.

    python benchmarks/inverse_variants.py --wam runs/wam-v4/wam --data runs/wam-v4/demos \\
        --heldout runs/wam-v4/heldout --variant noise=0.3 --variant steps=2000 --out runs/wam-v4/variants

Each variant is `key=value[,key=value]` over FeatureOptions' inverse_* fields (steps, lr, noise, batch); its WAM is
written to OUT/<variant> (float32), ready for `train --preset wam-only --online-wam --wam OUT/<variant>` and `eval`.
The features are the WAM's own cache (WAM/features), so a variant costs the inverse dynamics' training only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from worldpilot.data.reader import LeRobotDataset
from worldpilot.train.feature_wam import _fit_inverse, _Frames, _predicted, trajectory_errors
from worldpilot.train.loader import shared_encode_frames
from worldpilot.train.wam_command import FeatureOptions, WamRun
from worldpilot.wam.feature_wam import InverseDynamics, save_feature_wam
from worldpilot.wam.tiny_wam import load_wam


def _variant(text: str) -> dict:
    out = {}
    for part in filter(None, text.split(",")):
        key, _, value = part.partition("=")
        field = f"inverse_{key}"
        if field not in {f.name for f in dataclasses.fields(FeatureOptions)}:
            sys.exit(f"inverse_variants: --variant {text!r}: unknown key {key!r} (steps, lr, noise, batch)")
        out[field] = type(getattr(FeatureOptions(), field))(value)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wam", type=Path, required=True, help="a trained world-action WAM (train-wam --trajectory inverse)")
    p.add_argument("--data", type=Path, required=True, help="the demonstrations it trained on (its --data)")
    p.add_argument("--heldout", type=Path, required=True, help="demonstrations it never saw (its --eval-data)")
    p.add_argument("--variant", action="append", default=[], help="key=value[,key=value] (repeat)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    wam = load_wam(args.wam)
    if wam.cfg.trajectory != "inverse":
        sys.exit(f"inverse_variants: {args.wam} is not a world-action WAM (trajectory {wam.cfg.trajectory!r})")
    ds, held = LeRobotDataset(args.data), LeRobotDataset(args.heldout)
    feats = shared_encode_frames(wam.policy.backbone.encoder, ds, args.wam / "features", progress=False)
    rows = {"as trained": trajectory_errors(wam, held, seed=args.seed)}
    # the frames, their tokens and the predictor's futures: the world predictor is kept, so they are every variant's
    s = _Frames(wam, ds, feats, WamRun(data=str(args.data), out=str(args.out), seed=args.seed), with_actions=True)
    z = wam.standardize(s.tokens)
    futures = {0: _predicted(wam, s, z)}
    for text in args.variant:
        job = WamRun(data=str(args.data), out=str(args.out), seed=args.seed, traj_len=wam.cfg.traj_len,
                     feature=dataclasses.replace(FeatureOptions(), **_variant(text)))
        torch.manual_seed(args.seed)
        wam.inverse = InverseDynamics(wam.cfg, wam.policy_cfg.backbone.text_width)
        t0 = time.time()
        _fit_inverse(wam, [s], [z], futures, job, progress=False)
        wam.eval().requires_grad_(False)
        rows[text] = {**trajectory_errors(wam, held, seed=args.seed), "seconds": round(time.time() - t0, 1)}
        save_feature_wam(args.out / text.replace("=", "-").replace(",", "_"), wam, 0, {"variant": text})
        print(text, json.dumps(rows[text]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "variants.json").write_text(json.dumps(rows, indent=1))
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`worldpilot wam-control`: WAMs that carry no information, to tell a steering gain from extra capacity.

    --kind null   the null-information WAM of a feature WAM: the same encoder and shapes, but Z is the current
                  frame's world tokens (no prediction) and Ã the post-training data's mean action chunk, whatever
                  the scene. A policy trained and evaluated on it exactly like `full` is the `full@null-wam` control:
                  it has every extra parameter and the WAM's image path, and none of what the WAM predicts.

The result is an ordinary WAM directory (`load_wam` reads it, `precompute` caches it, `eval --wam` runs it).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def make_null_wam(wam_dir: str | Path, out: str | Path) -> str:
    """Write the null-information control of the feature WAM in `wam_dir` to `out`; -> its hash."""
    import json

    import torch

    from worldpilot.wam.feature_wam import FeatureWAM, save_feature_wam
    from worldpilot.wam.tiny_wam import WamCheckpointError, load_wam

    wam = load_wam(wam_dir)
    if not isinstance(wam, FeatureWAM):
        raise WamCheckpointError(f"{Path(wam_dir) / 'wam.json'}: field 'kind' is 'vae'; the null-information control "
                                 "is made from a feature WAM (`worldpilot train-wam --kind feature`)")
    meta = json.loads((Path(wam_dir) / "wam.json").read_text())
    ref = (meta.get("encoder_ref") or {}).get("dir")
    dtype = torch.float16 if meta.get("stored_dtype") == "float16" else torch.float32
    return save_feature_wam(out, wam.as_null(), meta.get("step", 0), {"control": "null", "from": str(wam_dir),
                                                                     "from_hash": wam.hash}, dtype, ref)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kind", default="null", choices=("null",), help="which control (see above)")
    p.add_argument("--wam", required=True, help="the feature WAM the control stands beside")
    p.add_argument("--out", required=True, help="the control's WAM directory")


def run(args) -> int:
    digest = make_null_wam(args.wam, args.out)
    print(f"null-information WAM written to {args.out} (hash {digest[:12]})")
    return 0

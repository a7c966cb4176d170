"""Does an encoder read frames under randomized light and background as well as clean ones? Fresh grounding scenes
(a seed no pretraining set uses), rendered twice: as they are and under `--randomize appearance` (the same scenes,
labels and states; only the pixels differ). Each encoder's held-out figures (`pretrain-encoder`'s) on both.

    python benchmarks/encoder_appearance.py --enc worldpilot/pretrained/tabletop_encoder \
        --enc runs/study-breadth/encoders/appearance [--scenes 700]

The policy reads the encoder's geometry (target and goal offsets, world positions) and keypoints: an encoder whose
target offset error grows several-fold on randomized frames gives a policy trained on them a wrong read-out for
the same expert action (docs/study.md, the breadth controls).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from worldpilot.sim.grounding import make_shard
from worldpilot.sim.tabletop.tasks import TASKS
from worldpilot.train.pretrain_encoder import _evaluate, load_grounded_encoder

SEED = 977  # not a pretraining seed (those are 0 and the set's own), so every scene is new to every encoder
SHOWN = ("agentview_target", "agentview_goal", "wrist_target", "target_offset_cm_median", "target_offset_cm_p90",
         "target_position_cm_median", "goal_offset_cm_median", "target_keypoint_px_median")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--enc", action="append", required=True, help="an encoder directory (repeat for several)")
    ap.add_argument("--scenes", type=int, default=700, help="fresh scenes, each rendered clean and randomized")
    ap.add_argument("--randomize", default="appearance", choices=("appearance", "visual"),
                    help="appearance: light and background; visual: also the camera (the WAM encoder's pretraining)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    tasks = list(TASKS)
    sets = {mode: make_shard(0, a.scenes, SEED, 64, 8, tasks, shard_size=a.scenes, randomize=mode)
            for mode in (None, a.randomize)}
    # the same scenes: every label (appearance), or those a moved camera leaves alone (visual: the pixel labels move)
    same = [k for k in sets[None] if k != "images"] if a.randomize == "appearance" else \
        [k for k in ("geometry", "state", "instruction", "task", "has_goal") if k in sets[None]]
    for k in same:
        np.testing.assert_array_equal(sets[None][k], sets[a.randomize][k], err_msg=k)
    print(f"{a.scenes} fresh grounding scenes (seed {SEED}), clean | randomized {a.randomize}")
    print("| encoder | " + " | ".join(SHOWN) + " |")
    print("| --- |" + " ---: |" * len(SHOWN))
    for path in a.enc:
        enc = load_grounded_encoder(path)
        got = {mode: _evaluate(enc, val, val["task"]) for mode, val in sets.items()}
        cells = [f"{_fmt(got[None][k])} \\| {_fmt(got[a.randomize][k])}" for k in SHOWN]
        print(f"| {path} | " + " | ".join(cells) + " |", flush=True)


def _fmt(v) -> str:
    if isinstance(v, list):
        return "/".join(_fmt(x) for x in v)
    return "—" if v is None else f"{v:.3g}"


if __name__ == "__main__":
    main()

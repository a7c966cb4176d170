#!/usr/bin/env bash
# The world-action WAM (v4, docs/wam.md) end to end on a fresh clone, then the fair fight on it (docs/protocol.md):
#   bash benchmarks/world_action_pipeline.sh [BUILD=runs/wam-v4] [DEMO=runs/demo-v4]
# 1. data, all from the training pool: the demo's own demonstrations (`make demo` collects the same: 490 episodes,
#    seed 0, kicks 0.5), an action-free corpus of 980 episodes under the training pool's visual randomization
#    (seed 200; its actions are never read) and 98 held-out episodes (seed 300) for the report;
# 2. `train-wam --trajectory inverse` on them: one model that predicts the encoder's world tokens ahead and the
#    trajectory as inverse dynamics on that prediction, on the shipped WAM encoder (pretrained on training-pool
#    grounding scenes only); exported (float16) over worldpilot/pretrained/tabletop_wam_v4, the WAM `make demo`
#    steers by, which is committed at once (COMMIT=0 to skip); `make pretrained-wam` builds the same WAM and its
#    cross-fit folds (benchmarks/cross_fit_pipeline.sh adds the folds to the shipped one);
# 3. `make demo` on it and benchmarks/fair_fight.py's arms (matched: the demo's demonstrations through the WAM's
#    encoder, since the WAM's actions were the demo's).
# Each stage leaves a marker and is skipped when rerun, so a crash loses only the stage it was in.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${1:-runs/wam-v4}
DEMO=${2:-runs/demo-v4}
COMMIT=${COMMIT:-1}
WP=.venv/bin/worldpilot
PY=.venv/bin/python
mkdir -p "$BUILD"
. benchmarks/pipeline_common.sh  # stage, commit_paths, collect, demo_and_fight
collect demos 490 0
collect corpus 980 200 --randomize visual
collect heldout 98 300
if [ ! -f "$BUILD/wam.exported" ]; then
  stage "train-wam --trajectory inverse"
  $WP train-wam --kind feature --trajectory inverse --data "$BUILD/demos" --pretrain-data "$BUILD/corpus" \
    --out "$BUILD/wam" --encoder worldpilot/pretrained/tabletop_wam_encoder --seed 0 --threads 2 \
    --eval-data "$BUILD/heldout" --no-progress
  $PY -c "from worldpilot.train.feature_wam import export_wam; \
export_wam('$BUILD/wam', 'worldpilot/pretrained/tabletop_wam_v4', encoder_ref='tabletop_wam_encoder')"
  touch "$BUILD/wam.exported"
  mkdir -p results/world-action-demo/wam
  cp "$BUILD/wam/report.json" results/world-action-demo/wam/report.json
  commit_paths "The world-action WAM v4 (train-wam --trajectory inverse), from the training pool only (benchmarks/world_action_pipeline.sh)" \
    worldpilot/pretrained/tabletop_wam_v4 results/world-action-demo/wam
fi
demo_and_fight "$DEMO" --no-full-matched
stage "done"

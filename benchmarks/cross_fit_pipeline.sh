#!/usr/bin/env bash
# Cross-fitted priors for the world-action WAM v4 (docs/wam.md, "Cross-fitting"), then `make demo` and the fair
# fight on it (docs/protocol.md):
#   bash benchmarks/cross_fit_pipeline.sh [BUILD=runs/wam-v4-xfit] [DEMO=runs/demo-v4-xfit]
# 1. data, all from the training pool, as benchmarks/world_action_pipeline.sh collects it: the demo's own 490
#    demonstrations (seed 0) and the 980-episode action-free corpus (seed 200, `--randomize visual`);
# 2. `train-wam --trajectory inverse --cross-fit 2 --resume` on the shipped WAM v4 (copied into BUILD/wam: the
#    WAM itself is kept bit for bit, only its two fold WAMs are trained, each on the demonstrations of the other
#    fold plus the whole corpus); their float16 export put beside it in worldpilot/pretrained/tabletop_wam_v4, the
#    WAM `make demo` steers by (the WAM's own files untouched), committed at once (COMMIT=0 to skip). Before
#    2026-12-25 the demo steered by v3 and this step also copied v4 over worldpilot/pretrained/tabletop_wam;
# 3. `make demo` on it: its `precompute` finds the folds (the demo's demonstrations are the dataset they were fitted
#    on: same fingerprint) and gives each episode the priors of the fold WAM that never saw it; evaluation runs the
#    WAM itself, online, as before. Then benchmarks/fair_fight.py's arms.
# Each stage leaves a marker and is skipped when rerun, so a crash loses only the stage it was in.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${1:-runs/wam-v4-xfit}
DEMO=${2:-runs/demo-v4-xfit}
COMMIT=${COMMIT:-1}
WP=.venv/bin/worldpilot
PY=.venv/bin/python
V4=worldpilot/pretrained/tabletop_wam_v4
mkdir -p "$BUILD"
. benchmarks/pipeline_common.sh  # stage, commit_paths, collect, demo_and_fight
collect demos 490 0
collect corpus 980 200 --randomize visual
if [ ! -f "$BUILD/wam.exported" ]; then
  stage "train-wam --cross-fit 2 on the shipped WAM v4"
  if [ ! -f "$BUILD/wam/wam.json" ]; then
    mkdir -p "$BUILD/wam"
    cp "$V4/model.safetensors" "$V4/wam.json" "$BUILD/wam/"
  fi
  $WP train-wam --kind feature --trajectory inverse --cross-fit 2 --resume --data "$BUILD/demos" \
    --pretrain-data "$BUILD/corpus" --out "$BUILD/wam" --encoder worldpilot/pretrained/tabletop_wam_encoder \
    --seed 0 --threads 2 --no-progress
  $PY -c "from worldpilot.train.feature_wam import export_cross_fit; \
export_cross_fit('$BUILD/wam', '$V4', encoder_ref='tabletop_wam_encoder')"
  git diff --quiet -- "$V4/model.safetensors" "$V4/wam.json" || { echo "the WAM v4 itself changed"; exit 1; }
  touch "$BUILD/wam.exported"
  mkdir -p results/cross-fit-demo/wam
  cp "$BUILD/wam/report.json" "$BUILD/wam/cross_fit.json" results/cross-fit-demo/wam/
  commit_paths "The world-action WAM v4's cross-fit folds (train-wam --cross-fit 2; benchmarks/cross_fit_pipeline.sh)" \
    "$V4" results/cross-fit-demo/wam
fi
demo_and_fight "$DEMO" --no-full-matched
stage "done"

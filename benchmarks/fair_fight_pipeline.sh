#!/usr/bin/env bash
# The fair fight end to end on a fresh clone (docs/protocol.md): the WAM rebuilt from the training pool only
# (`make pretrained-wam`'s steps), `make demo` on it, then benchmarks/fair_fight.py's extra arms.
#   bash benchmarks/fair_fight_pipeline.sh [BUILD=runs/pretrained-wam] [DEMO=runs/demo]
# Each stage leaves a marker and is skipped when rerun, so a crash loses only the stage it was in; the exported WAM
# and encoder are committed as soon as they exist (COMMIT=0 to skip that).
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${1:-runs/pretrained-wam}
DEMO=${2:-runs/demo}
COMMIT=${COMMIT:-1}
WP=.venv/bin/worldpilot
PY=.venv/bin/python
mkdir -p "$BUILD"
. benchmarks/pipeline_common.sh  # stage, commit_paths, collect, demo_and_fight
collect demos 490 100
collect demos-rand 980 200 --randomize visual
collect heldout 98 0
if [ ! -f "$BUILD/encoder.exported" ]; then
  stage "pretrain-encoder"
  $WP pretrain-encoder --out "$BUILD/encoder" --randomize visual --init worldpilot/pretrained/tabletop_encoder \
    --scenes 25000 --steps 1000 --lr 5e-4 --seed 3 --threads 2 --no-progress
  $PY -c "from worldpilot.train.pretrain_encoder import export_encoder; \
export_encoder('$BUILD/encoder', 'worldpilot/pretrained/tabletop_wam_encoder')"
  touch "$BUILD/encoder.exported"
fi
if [ ! -f "$BUILD/wam.exported" ]; then
  stage "train-wam"
  $WP train-wam --kind feature --data "$BUILD/demos" --extra-data "$BUILD/demos-rand" --out "$BUILD/wam" \
    --encoder worldpilot/pretrained/tabletop_wam_encoder --action-steps 7000 --seed 0 --threads 1 \
    --eval-data "$BUILD/heldout" --no-progress
  $PY -c "from worldpilot.train.feature_wam import export_wam; \
export_wam('$BUILD/wam', 'worldpilot/pretrained/tabletop_wam', encoder_ref='tabletop_wam_encoder')"
  touch "$BUILD/wam.exported"
  mkdir -p results/zero-shot-demo/wam
  cp "$BUILD/wam/report.json" results/zero-shot-demo/wam/report.json 2>/dev/null || true
  commit_paths "The shipped feature WAM and its encoder rebuilt from the training pool only (benchmarks/fair_fight_pipeline.sh)" \
    worldpilot/pretrained/tabletop_wam worldpilot/pretrained/tabletop_wam_encoder results/zero-shot-demo/wam
fi
demo_and_fight "$DEMO"
stage "done"

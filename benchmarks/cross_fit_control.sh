#!/usr/bin/env bash
# The control for cross-fitting (docs/protocol.md, "Cross-fitted priors"): beside a finished
# benchmarks/cross_fit_pipeline.sh demo, `full` trained exactly as the demo's but on the WAM's own (in-sample) priors
# (`precompute --no-cross-fit`), evaluated on the demo's plan, and paired with the demo's `full` and `baseline`:
#   bash benchmarks/cross_fit_control.sh [DEMO=runs/demo-v4-xfit] [OUT=runs/xfit-control]
# Only the training priors differ between the two `full` runs (same data, code, seed, evaluation scenes, and the same
# WAM online). Resumable: each stage leaves a marker.
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=${1:-runs/demo-v4-xfit}
OUT=${2:-runs/xfit-control}
WP=.venv/bin/worldpilot
WAM=worldpilot/pretrained/tabletop_wam_v4
mkdir -p "$OUT"
stage() { echo "[$(date -u +%H:%M:%S)] $*"; }
if [ ! -f "$OUT/priors.done" ]; then
  stage "precompute --no-cross-fit"
  $WP precompute --wam "$WAM" --data "$DEMO/data/demos" --out "$OUT/priors" --no-cross-fit --no-progress
  touch "$OUT/priors.done"
fi
if [ ! -f "$OUT/train.done" ]; then
  stage "train full on in-sample priors"
  resume=(); [ -f "$OUT/runs/full/state/state.json" ] && resume=(--resume)
  $WP train --data "$DEMO/data/demos" --priors "$OUT/priors" --wam "$WAM" --preset full --out "$OUT/runs/full" \
    --steps 3500 --batch-size 64 --lr 0.0005 --seed 0 --threads 1 --lead-weight 8.0 --lead-steps 2 \
    --encoder worldpilot/pretrained/tabletop_encoder --save-every 350 --no-progress "${resume[@]}"
  touch "$OUT/train.done"
fi
if [ ! -f "$OUT/eval.done" ]; then
  stage "eval"
  $WP eval --checkpoint "$OUT/runs/full" --suite tabletop --wam "$WAM" --out "$OUT/eval/full-in-sample" --workers 1 \
    --envs-per-worker 16 --replan-every 2 --episodes 20 --videos 0 --no-progress
  touch "$OUT/eval.done"
fi
stage "compare"
{ $WP compare "$DEMO/eval/full" "$OUT/eval/full-in-sample" --names full,full-in-sample
  $WP compare "$OUT/eval/full-in-sample" "$DEMO/eval/baseline" --names full-in-sample,baseline; } | tee "$OUT/compare.md"

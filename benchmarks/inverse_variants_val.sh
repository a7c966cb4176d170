#!/usr/bin/env bash
# A world-action WAM's inverse-dynamics variants (benchmarks/inverse_variants.py: its world predictor kept), each
# executed alone (`wam-only`) on the validation split's unperturbed scenes, beside the WAM as trained:
#   bash benchmarks/inverse_variants_val.sh WAM_BUILD DEMOS HELDOUT OUT ["noise=0.3 noise=0.6 steps=1500"]
# WAM_BUILD: a `train-wam --trajectory inverse` output directory (float32, with its features/ cache), e.g.
# runs/wam-seeds/w1/build from benchmarks/wam_seeds.sh; DEMOS its --data, HELDOUT its --eval-data. Each arm: 100 val
# scenes (20 per task group of the plan, replan 2, one worker), the same scenes for every arm, so they pair.
# Resumable: a finished evaluation is skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
B=$1; DEMOS=$2; HELD=$3; O=$4
V=${5:-noise=0.3 noise=0.6 steps=1500}
WP=.venv/bin/worldpilot
args=(); for v in $V; do args+=(--variant "$v"); done
[ -f "$O/variants.json" ] || .venv/bin/python benchmarks/inverse_variants.py --wam "$B" --data "$DEMOS" \
  --heldout "$HELD" "${args[@]}" --out "$O"
dirs=("$B"); for v in $V; do dirs+=("$O/$(echo "$v" | sed 's/=/-/g; s/,/_/g')"); done
for d in "${dirs[@]}"; do
  n=$(basename "$d")
  [ -f "$O/eval-$n/episodes.jsonl" ] && continue
  $WP train --data "$DEMOS" --wam "$d" --online-wam --preset wam-only --out "$O/run-$n" --no-progress
  $WP eval --checkpoint "$O/run-$n" --suite tabletop --wam "$d" --out "$O/eval-$n" --split val --axes '' \
    --episodes 20 --workers 1 --envs-per-worker 16 --replan-every 2 --videos 0 --no-progress
done

#!/usr/bin/env bash
# More policy seeds of `make demo`'s recipe on the demo's own data and (cross-fitted) prior cache: `baseline` and
# `full` trained with --seed S (S = 1 2 by default; the demo itself is seed 0), evaluated on the demo's test scenes
# (scene seed 0, the same 800 episodes), then benchmarks/policy_seeds.py pools the seeds:
#   bash benchmarks/policy_seeds.sh [DEMO=runs/demo] [OUT=runs/policy-seeds] [SEEDS="1 2"]
# Only the policies' seed changes (initialization, batch order, noise); data, priors, WAM and scenes are the demo's.
# PRESETS="full" trains and evaluates only those (e.g. after the WAM changed: `baseline` does not depend on it, and
# its evaluations, OUT/eval/sS/baseline, can be copied from an earlier run). Trainings run two at a time, one core each.
# Resumable: each training and evaluation leaves a marker.
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=${1:-runs/demo}
OUT=${2:-runs/policy-seeds}
SEEDS=${3:-1 2}
PRESETS=${PRESETS:-baseline full}
WP=.venv/bin/worldpilot
PY=.venv/bin/python
. benchmarks/pipeline_common.sh  # recipe_train
WAM=$($PY -c "import json,sys; print(json.load(open(sys.argv[1]))['wam'])" "$DEMO/priors/manifest.json")
mkdir -p "$OUT"
train_one() {  # S P
  local S=$1 P=$2 priors="" wam="" resume=()
  [ $P = full ] && priors="$DEMO/priors" && wam="$WAM"
  [ -f "$OUT/s$S/$P/state/state.json" ] && resume=(--resume)
  recipe_train $P "$DEMO/data/demos" "$OUT/s$S/$P" "$S" "$priors" "$wam" --no-progress "${resume[@]}" \
    > "$OUT/s$S.$P.train.log" 2>&1
  touch "$OUT/s$S.$P.trained"
}
todo=()  # "S P", every training not done yet (s$S.trained: both presets of seed S, from before PRESETS)
for S in $SEEDS; do for P in $PRESETS; do
  [ -f "$OUT/s$S.trained" ] || [ -f "$OUT/s$S.$P.trained" ] || todo+=("$S $P")
done; done
set -- "${todo[@]}"
while [ $# -gt 0 ]; do
  echo "[$(date -u +%H:%M:%S)] train ${1}${2:+ and $2} (seed preset; one core each)"
  train_one $1 &
  [ $# -gt 1 ] && { train_one $2 & shift; }
  shift
  wait
done
for S in $SEEDS; do
  for P in $PRESETS; do
    if [ ! -f "$OUT/s$S.$P.evaluated" ]; then
      echo "[$(date -u +%H:%M:%S)] eval $P, seed $S"
      w=(); [ $P = full ] && w=(--wam "$WAM")
      $WP eval --checkpoint "$OUT/s$S/$P" --suite tabletop "${w[@]}" --out "$OUT/eval/s$S/$P" --workers 2 \
        --envs-per-worker 16 --replan-every 2 --episodes 20 --videos 0 --no-progress > "$OUT/s$S.$P.eval.log" 2>&1
      touch "$OUT/s$S.$P.evaluated"
    fi
  done
done
$PY benchmarks/policy_seeds.py --demo "$DEMO" --seeds-dir "$OUT/eval" | tee "$OUT/policy_seeds.md"

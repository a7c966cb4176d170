#!/usr/bin/env bash
# More WAM seeds of the demo's world-action WAM v4 (issue 44: two WAM seeds x three policy seeds), each with
# everything that depends on it rebuilt, and the seeds pooled:
#   bash benchmarks/wam_seeds.sh [DEMO=runs/demo] [OUT=runs/wam-seeds] [WAM_SEEDS="1"] [POLICY_SEEDS="0 1 2"]
# For WAM seed W: `make pretrained-wam`'s recipe with `train-wam --seed W` (the demo's own 490 demonstrations from
# DEMO/data/demos, the 980-episode action-free corpus of the training pool, seed 200, and the 98 held-out episodes,
# seed 300, collected once into OUT/data; --cross-fit 2), exported as float16 into OUT/wW/wam like the shipped v4;
# the demo's cross-fitted prior cache recomputed from its folds; `full` trained with each policy seed S on it; the
# WAM's `wam-only`; each evaluated on the demo's 800 test scenes with WAM W online. `baseline` does not depend on the
# WAM: its seeds are the demo's (S = 0) and benchmarks/policy_seeds.sh's. WAM seed 0 is the shipped v4 itself.
# Then benchmarks/wam_seeds.py pools every (WAM seed, policy seed) pair with WAM seed 0's committed evaluations
# (W0_RESULTS, default results/cross-fit-demo) into OUT/wam_seeds.md.
# Resumable: each stage leaves a marker; a crashed `train` or `train-wam` resumes from its last save.
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=${1:-runs/demo}
OUT=${2:-runs/wam-seeds}
WAM_SEEDS=${3:-1}
POLICY_SEEDS=${4:-0 1 2}
WP=.venv/bin/worldpilot
PY=.venv/bin/python
BUILD=$OUT/data
COMMIT=0
mkdir -p "$BUILD"
. benchmarks/pipeline_common.sh  # stage, collect, recipe_train
[ -f "$DEMO/data/demos/meta/info.json" ] || { echo "wam_seeds: expected the demo's demonstrations in $DEMO/data/demos (run \`make demo\`)"; exit 2; }
collect corpus 980 200 --randomize visual
collect heldout 98 300

train_full() {  # W S: `full`, policy seed S, on WAM W's priors (the demo's training command)
  local W=$1 S=$2 run=$OUT/w$1/full-s$2 resume=()
  [ -f "$run/state/state.json" ] && resume=(--resume)
  recipe_train full "$DEMO/data/demos" "$run" "$S" "$OUT/w$W/priors" "$OUT/w$W/wam" --no-progress "${resume[@]}" \
    > "$run.train.log" 2>&1
}
evaluate() {  # W RUN NAME WORKERS: the demo's evaluation (800 test scenes, replan 2) with WAM W online
  $WP eval --checkpoint "$2" --suite tabletop --wam "$OUT/w$1/wam" --out "$OUT/eval/w$1/$3" --workers "$4" \
    --envs-per-worker 16 --replan-every 2 --episodes 20 --videos 0 --no-progress > "$OUT/w$1/$3.eval.log" 2>&1
}

for W in $WAM_SEEDS; do
  mkdir -p "$OUT/w$W"
  if [ ! -f "$OUT/w$W/wam.exported" ]; then
    stage "train-wam --seed $W --cross-fit 2"
    resume=(); [ -f "$OUT/w$W/build/wam.json" ] && resume=(--resume)
    $WP train-wam --kind feature --trajectory inverse --cross-fit 2 --data "$DEMO/data/demos" \
      --pretrain-data "$BUILD/corpus" --eval-data "$BUILD/heldout" --out "$OUT/w$W/build" \
      --encoder worldpilot/pretrained/tabletop_wam_encoder --seed "$W" --threads 2 --no-progress "${resume[@]}"
    $PY -c "from worldpilot.train.feature_wam import export_wam; \
export_wam('$OUT/w$W/build', '$OUT/w$W/wam', encoder_ref='tabletop_wam_encoder')"
    touch "$OUT/w$W/wam.exported"
  fi
  if [ ! -f "$OUT/w$W/priors.done" ]; then
    stage "precompute the demo's cross-fitted priors with WAM seed $W"
    $WP precompute --wam "$OUT/w$W/wam" --data "$DEMO/data/demos" --out "$OUT/w$W/priors" --no-progress
    $WP train --data "$DEMO/data/demos" --priors "$OUT/w$W/priors" --wam "$OUT/w$W/wam" --preset wam-only \
      --out "$OUT/w$W/wam-only" --no-progress > "$OUT/w$W/wam-only.train.log" 2>&1
    touch "$OUT/w$W/priors.done"
  fi
  set -- $POLICY_SEEDS
  while [ $# -gt 0 ]; do  # two trainings at a time, one core each
    pair=("$1"); shift
    [ $# -gt 0 ] && { pair+=("$1"); shift; }
    todo=()
    for S in "${pair[@]}"; do [ -f "$OUT/w$W/full-s$S.trained" ] || todo+=("$S"); done
    [ ${#todo[@]} -eq 0 ] && continue
    stage "train full, WAM seed $W, policy seeds ${todo[*]}"
    if [ ${#todo[@]} -eq 1 ] && [ ! -f "$OUT/w$W/wam-only.evaluated" ]; then
      # an odd one out trains beside the WAM's own evaluation, on one worker
      train_full "$W" "${todo[0]}" &
      pid=$!
      evaluate "$W" "$OUT/w$W/wam-only" wam-only 1
      touch "$OUT/w$W/wam-only.evaluated"
      wait "$pid"
    else
      for S in "${todo[@]}"; do train_full "$W" "$S" & done
      wait
    fi
    for S in "${todo[@]}"; do touch "$OUT/w$W/full-s$S.trained"; done
  done
  if [ ! -f "$OUT/w$W/wam-only.evaluated" ]; then
    stage "eval wam-only, WAM seed $W"
    evaluate "$W" "$OUT/w$W/wam-only" wam-only 2
    touch "$OUT/w$W/wam-only.evaluated"
  fi
  for S in $POLICY_SEEDS; do
    if [ ! -f "$OUT/w$W/full-s$S.evaluated" ]; then
      stage "eval full, WAM seed $W, policy seed $S"
      evaluate "$W" "$OUT/w$W/full-s$S" "full-s$S" 2
      touch "$OUT/w$W/full-s$S.evaluated"
    fi
  done
done
# pooled with WAM seed 0: the shipped v4's evaluations, as committed (the demo's and benchmarks/policy_seeds.sh's)
R=${W0_RESULTS:-results/cross-fit-demo}
if [ -d "$R/policy-seeds/eval" ] && [ -d "$R/fair-fight/eval/wam-only" ]; then
  pool=(--baseline "0=$R/eval/baseline" --full "0,0=$R/eval/full" --wam-only "0=$R/fair-fight/eval/wam-only"
        --matched "$R/fair-fight/eval/baseline@matched")
  for S in 1 2; do pool+=(--baseline "$S=$R/policy-seeds/eval/s$S/baseline" --full "0,$S=$R/policy-seeds/eval/s$S/full"); done
  for W in $WAM_SEEDS; do
    pool+=(--wam-only "$W=$OUT/eval/w$W/wam-only")
    for S in $POLICY_SEEDS; do pool+=(--full "$W,$S=$OUT/eval/w$W/full-s$S"); done
  done
  $PY benchmarks/wam_seeds.py "${pool[@]}" | tee "$OUT/wam_seeds.md"
fi
stage "done"

#!/bin/bash
# The steering controls of issue 28 on a finished `make demo` directory (its demonstrations, prior cache and eval
# plan), in lanes: 1 full@null-wam; 2 full@oracle-prior then wam-only on the camera / light / background axes (with
# DROP=1 also the demo's `full` with each prior dropped at test time, `eval --drop-prior`); 3 full@view-swap (`train
# --view-swap ${VIEW_SWAP:-0.25}`); 4 full@joint-dropout; 5 full@shuffled-prior (trained on `wam-control --control
# shuffled`'s cache, evaluated with the real WAM online); 6 full@view-swap-0.1; 7 full@view-swap-agentview
# (`--view-swap 0.25 --view-swap-views agentview`). LANES picks them (default "1 2"; each lane is one process). Each policy is trained exactly like the demo's `full` (3,500 steps, batch 64,
# lead weight 8, seed 0, the shipped encoder, the recipe's view swaps `--view-swap ${RECIPE_VIEW_SWAP:-0.25}`, which
# a lane's own --view-swap overrides; RECIPE_VIEW_SWAP=0 gives the recipe before 2026-12-23) and evaluated on the first EPISODES (default 10) of the demo's 20
# episodes per (axis, level), so every episode pairs with the demo's `baseline` and `full` ones
# (benchmarks/paired.py prints the differences). The same rows as the `steering` study grid (docs/study.md).
#   [LANES="1 2 3 4 5 6 7"] [DROP=1] [VIEW_SWAP=P] bash benchmarks/steering_controls.sh [DEMO_DIR=runs/demo] [OUT=runs/controls] [EPISODES=10]
set -euo pipefail
DEMO=${1:-runs/demo}; OUT=${2:-runs/controls}; EP=${3:-10}
WP=".venv/bin/worldpilot"; WAM=${WAM:-worldpilot/pretrained/tabletop_wam_v4}; D=$DEMO/data/demos
export OMP_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
train() {  # NAME PRIORS WAM [more train flags]
  local name=$1 priors=$2 wam=$3; shift 3
  [ -f "$OUT/$name/checkpoint/config.json" ] && [ "$(python3 -c "import json;print(json.load(open('$OUT/$name/checkpoint/config.json'))['step'])")" = 3500 ] && return
  $WP train --data "$D" --priors "$priors" --wam "$wam" --preset full --out "$OUT/$name" --steps 3500 --batch-size 64 \
    --lr 5e-4 --seed 0 --threads 1 --save-every 350 --lead-weight 8 --lead-steps 2 \
    --encoder worldpilot/pretrained/tabletop_encoder --no-progress --view-swap "${RECIPE_VIEW_SWAP:-0.25}" \
    $( [ -f "$OUT/$name/state/state.json" ] && echo --resume ) "$@"
}
evaluate() {  # NAME CHECKPOINT WAM [more eval flags]
  local name=$1 ckpt=$2 wam=$3; shift 3
  $WP eval --checkpoint "$ckpt" --wam "$wam" --out "$OUT/eval/$name" --workers 1 --envs-per-worker 16 \
    --replan-every 2 --episodes "$EP" --videos 0 --no-progress "$@"
}
lane1() {
  [ -f "$OUT/null-wam/wam.json" ] || $WP wam-control --control null --from-wam $WAM --out "$OUT/null-wam"
  $WP precompute --wam "$OUT/null-wam" --data "$D" --out "$OUT/priors-null" --no-progress
  train full@null-wam "$OUT/priors-null" "$OUT/null-wam"
  evaluate full@null-wam "$OUT/full@null-wam" "$OUT/null-wam"
}
lane2() {
  $WP wam-control --control oracle --priors "$DEMO/priors" --data "$D" --out "$OUT/priors-oracle"
  train full@oracle-prior "$OUT/priors-oracle" $WAM
  evaluate full@oracle-prior "$OUT/full@oracle-prior" $WAM --oracle-prior
  evaluate wam-only-axes "$DEMO/runs/wam-only" $WAM --no-id --axes camera,light,background
  # with DROP=1: what the demo's `full` reads, each prior removed at test time (the learned null in its place)
  if [ "${DROP:-0}" = 1 ]; then
    for d in latent trajectory; do
      evaluate "full-drop-$d" "$DEMO/runs/full" $WAM --drop-prior $d
    done
  fi
}
steered() {  # NAME [more train flags]: trained on the demo's own prior cache, evaluated with the shipped WAM
  local name=$1; shift
  train "$name" "$DEMO/priors" $WAM "$@"
  evaluate "$name" "$OUT/$name" $WAM
}
lane3() { steered full@view-swap --view-swap "${VIEW_SWAP:-0.25}"; }
lane4() { steered full@joint-dropout --dropout-mode joint; }
lane5() {
  [ -f "$OUT/priors-shuffled/manifest.json" ] && grep -q '"complete": true' "$OUT/priors-shuffled/manifest.json" ||
    $WP wam-control --control shuffled --priors "$DEMO/priors" --data "$D" --out "$OUT/priors-shuffled"
  train full@shuffled-prior "$OUT/priors-shuffled" $WAM
  evaluate full@shuffled-prior "$OUT/full@shuffled-prior" $WAM
}
lane6() { steered full@view-swap-0.1 --view-swap 0.1; }
lane7() { steered full@view-swap-agentview --view-swap 0.25 --view-swap-views agentview; }
for lane in ${LANES:-1 2}; do
  (lane$lane > "$OUT/lane$lane.log" 2>&1; echo "lane$lane exit $?" >> "$OUT/lane$lane.log") &
done
wait
for lane in ${LANES:-1 2}; do tail -n 3 "$OUT/lane$lane.log"; done

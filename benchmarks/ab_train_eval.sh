#!/usr/bin/env bash
# The demo's training and evaluation paths at two commits, interleaved on the same data (a ratio that one loaded
# machine can give: each round runs A then B, so load that drifts hits both):
#
#   benchmarks/ab_train_eval.sh BASE_REV [ROUNDS] [DEMO_DIR]     # default 2 rounds, runs/demo (a make demo output)
#
# Per round and side: `train --preset full --steps 150 --batch-size 64` on DEMO_DIR's demonstrations and prior
# cache, then `eval` of DEMO_DIR's full policy on ID + camera levels 1-2 (4 episodes each). Prints the wall times and
# the training loop's own time (log.jsonl's train_s); the losses must be equal on both sides (same seed, same run).
set -euo pipefail
BASE="$1"; ROUNDS="${2:-2}"; DEMO="${3:-runs/demo}"
cd "$(dirname "$0")/.."
PY="$PWD/.venv/bin/python"
W="${AB_OUT:-/tmp/ab}"
rm -rf "$W" "$W-base"; mkdir -p "$W"
git worktree add -q --detach "$W-base" "$BASE"
trap 'git worktree remove --force "$W-base"' EXIT
export MUJOCO_GL="${MUJOCO_GL:-egl}"
for round in $(seq "$ROUNDS"); do
  for side in base head; do
    if [ "$side" = base ]; then SRC="$W-base"; else SRC="$PWD"; fi
    t0=$(date +%s.%N)
    PYTHONPATH="$SRC" "$PY" -m worldpilot.cli train --data "$DEMO/data/demos" --priors "$DEMO/priors" --preset full \
      --steps 150 --batch-size 64 --out "$W/train-$side-$round" --threads 1 --no-progress > "$W/train-$side-$round.log" 2>&1
    t1=$(date +%s.%N)
    PYTHONPATH="$SRC" "$PY" -m worldpilot.cli eval --checkpoint "$DEMO/runs/full" --out "$W/eval-$side-$round" \
      --axes camera --levels 1,2 --episodes 4 --workers 1 --envs-per-worker 4 --videos 0 --no-progress \
      > "$W/eval-$side-$round.log" 2>&1
    t2=$(date +%s.%N)
    "$PY" - "$W/train-$side-$round/log.jsonl" "$round" "$side" "$t0" "$t1" "$t2" <<'PYEOF'
import json, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
r, side, t0, t1, t2 = sys.argv[2], sys.argv[3], *map(float, sys.argv[4:7])
print(f"round {r} {side}: train {t1 - t0:.1f} s (loop {rows[-1]['train_s']:.1f} s, last loss {rows[-1]['loss']:.6f}), "
      f"eval {t2 - t1:.1f} s")
PYEOF
  done
done

#!/usr/bin/env bash
# Is the fast renderer a valid stand-in for robosuite's own? One policy on the same LIBERO-Plus instances under the
# release's protocol (`eval --protocol release`), once on robosuite's native renderer and once on the project's fast
# one (`--renderer fast`), paired by instance (`worldpilot compare`), then the same scenes' first chunks compared frame
# by frame (benchmarks/libero_render_probe.py). docs/libero.md, "The release's protocol", has the figures.
#
#   MUJOCO_GL=egl bash benchmarks/libero_release_pair.sh RUN CLONE OUT [CATEGORIES] [LIMIT]
#
# RUN: a LIBERO policy whose chunk has >= 10 actions; CLONE: a clone of sylvestf/LIBERO-plus; the defaults take 10
# instances of each of camera, robot, language, noise and background on LIBERO-Object (50), which run without the
# benchmark's asset archive. The two evaluations run side by side, one process each.
set -euo pipefail
RUN=$1 CLONE=$2 OUT=$3 CATS=${4:-camera,robot,language,noise,background} LIMIT=${5:-10}
WP=${WP:-.venv/bin/worldpilot}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
common=(eval --checkpoint "$RUN" --suite libero-plus --libero-plus-root "$CLONE" --protocol release
        --categories "$CATS" --limit "$LIMIT" --workers 1 --envs-per-worker 3 --threads 1 --videos 2 --no-progress)
( /usr/bin/time -v nice -n 10 "$WP" "${common[@]}" --out "$OUT/native" > "$OUT/native.log" 2>&1 ) &
native=$!
( /usr/bin/time -v nice -n 10 "$WP" "${common[@]}" --renderer fast --out "$OUT/fast" > "$OUT/fast.log" 2>&1 ) &
fast=$!
wait $native
wait $fast
"$WP" compare "$OUT/fast" "$OUT/native" --names fast,native --json "$OUT/compare.json" | tee "$OUT/compare.md"
nice -n 10 "$PY" benchmarks/libero_render_probe.py --checkpoint "$RUN" --libero-plus-root "$CLONE" \
    --categories "$CATS" --limit "$LIMIT" --json "$OUT/probe.json" > "$OUT/probe.log" 2>&1
tail -n 12 "$OUT/probe.log"

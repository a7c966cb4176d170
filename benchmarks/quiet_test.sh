#!/bin/bash
# The test suite's timing on a quiet machine while a long job (a study grid) holds the cores: that job's process
# group is stopped (SIGSTOP) for the length of the run and continued after it, even when the run fails.
#
#   benchmarks/quiet_test.sh [PGID] [LOG]     # PGID: the group to pause (e.g. `ps -o pgid= -p <pid of the study>`)
#
# Runs what `make test` runs (two workers, -m "not slow") in this checkout under /usr/bin/time -v, with --durations=50;
# LOG defaults to runs/quiet-test.log. docs/measurements.md has its figures.
set -u
cd "$(dirname "$0")/.."
PG=${1:-}; LOG=${2:-runs/quiet-test.log}
mkdir -p "$(dirname "$LOG")"
: > "$LOG"
if [ -n "$PG" ]; then
  echo "pausing process group $PG" >> "$LOG"
  kill -STOP -- "-$PG"
  trap 'kill -CONT -- "-$PG"' EXIT
fi
PY=${PY:-.venv/bin/python}
date -u >> "$LOG"
MUJOCO_GL=${MUJOCO_GL:-egl} /usr/bin/time -v "$PY" -m pytest -n 2 --dist loadfile -m "not slow" tests -o addopts="" -q \
  -p no:cacheprovider --durations=50 >> "$LOG" 2>&1
date -u >> "$LOG"

#!/bin/bash
# `make test` on a fresh clone of this checkout's HEAD, under /usr/bin/time -v, every install included (a new venv,
# the pinned packages, the LIBERO extra): the house issue's timing. A long job holding the cores (a study grid) can
# be paused for its length: its process group is stopped (SIGSTOP) and continued on exit, even when the run fails.
#
#   benchmarks/fresh_clone_test.sh [PGID] [DIR]    # DIR: where to clone (default /tmp/fresh-test)
#
# Writes DIR.log (pytest's output, --durations=30) and DIR-time-v.txt; docs/measurements.md has its figures.
set -u
SRC="$(cd "$(dirname "$0")/.." && pwd)"
PG=${1:-}; DIR=${2:-/tmp/fresh-test}
if [ -n "$PG" ]; then
  kill -STOP -- "-$PG"
  trap 'kill -CONT -- "-$PG"' EXIT
fi
rm -rf "$DIR" && git clone -q "$SRC" "$DIR" && cd "$DIR" || exit 1
echo "$(git log --oneline -1)"; date -u
/usr/bin/time -v -o "$DIR-time-v.txt" make test PYTEST_ADDOPTS="--durations=30" > "$DIR.log" 2>&1
echo "rc=$?"; date -u
grep -E "Elapsed|Maximum resident" "$DIR-time-v.txt"; tail -1 "$DIR.log"

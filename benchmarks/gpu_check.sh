#!/usr/bin/env bash
# The one-GPU check for a bare machine (docs/scale.md): the machine's own python3 and PyTorch, no `make install`;
# transformers and what it imports come from a folder of wheels made here (benchmarks/gpu_check_wheels.sh). Runs
# benchmarks/gpu_check.py: a Qwen3-VL-2B-shaped `full` under FSDP2 bf16 on one GPU, CPU-vs-CUDA and bf16-vs-fp32
# loss checks, the WAM's decision latency; one table at the end. About 5 minutes, at most 8 (then it is stopped).
#
#   benchmarks/gpu_check.sh [--wheels DIR]              # on the GPU machine (DIR default .whl, if there)
#   benchmarks/gpu_check.sh --dry-run [--wheels DIR]    # every step at toy sizes on the CPU (no GPU needed)
#   PYTHON=/path/to/python3 GPU_CHECK_OUT=DIR ...       # another interpreter; work directory (default /tmp/gpu_check)
#
# The first step that fails ends it with one line (GPU_CHECK_TRACEBACK=1 for the traceback), so a rerun fits the
# same loan.
set -euo pipefail
DRY=()
WHEELS=.whl
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=(--dry-run) ;;
    --wheels) WHEELS="$2"; shift ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "gpu_check.sh: unknown argument '$1' (expected --dry-run, --wheels DIR or --help)" >&2; exit 2 ;;
  esac
  shift
done
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
W="${GPU_CHECK_OUT:-/tmp/gpu_check}"
mkdir -p "$W"
if [ -d "$WHEELS" ] && ls "$WHEELS"/*.whl >/dev/null 2>&1; then
  todo=()
  for f in "$WHEELS"/*.whl; do  # the machine's own numpy and torch stay (its PyTorch was built against them)
    case "$(basename "$f")" in
      numpy-*) "$PY" -c "import numpy" 2>/dev/null && continue ;;
      torch-*) continue ;;
    esac
    todo+=("$f")
  done
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$W/site" "${todo[@]}" \
    || { echo "gpu_check: installing the wheels of $WHEELS into $W/site failed" >&2; exit 1; }
  export PYTHONPATH="$W/site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
else
  export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi
"$PY" -c "import torch, numpy, transformers, tokenizers, safetensors, PIL" 2>/dev/null || {
  echo "gpu_check: $PY lacks one of torch, numpy, transformers, tokenizers, safetensors, pillow; make the wheels here with" \
       "benchmarks/gpu_check_wheels.sh PYTHON_VERSION DIR and pass --wheels DIR" >&2; exit 1; }
export PYTHONUNBUFFERED=1 TOKENIZERS_PARALLELISM=false HF_HUB_OFFLINE=1
timeout 480 "$PY" benchmarks/gpu_check.py "${DRY[@]}" --out "$W/results.json" || {
  rc=$?; [ "$rc" = 124 ] && echo "gpu_check: stopped after 480 s" >&2; exit "$rc"; }

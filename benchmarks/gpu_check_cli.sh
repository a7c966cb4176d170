#!/usr/bin/env bash
# One-GPU check of the CUDA paths (docs/scale.md), unattended, in about 5 minutes (at most 8) on one GPU:
#   bf16 autocast training steps (DDP path, world of one), FSDP2 with bf16 parameters over nccl (torchrun, one
#   process) including a sharded --resume, `precompute --device cuda`, `serve --device cuda` under load, and
#   200 steps of `full` with the tiny backbone and with the tiny random Qwen3-VL (`--backbone hf`).
# Prints throughput, peak GPU memory and a finite-loss check per run; the summary table is pasteable into the README.
#
#   benchmarks/gpu_check_cli.sh        # run it (first step: `make install`; installs nothing else)
#   (benchmarks/gpu_check.sh is the check for a bare machine: its own python3 and PyTorch, no make install)
#   benchmarks/gpu_check_cli.sh --dry-run  # print every step it would take, run nothing (works without a GPU)
#   GPU_CHECK_OUT=DIR benchmarks/gpu_check_cli.sh   # work directory (default runs/gpu_check; removed first)
set -euo pipefail

DRY=0
for arg in "$@"; do
  case "$arg" in
    --dry-run) DRY=1 ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "gpu_check_cli.sh: unknown argument '$arg' (expected --dry-run or --help)" >&2; exit 2 ;;
  esac
done

cd "$(dirname "$0")/.."
W="${GPU_CHECK_OUT:-runs/gpu_check}"
PY=.venv/bin/python
WP="$PY -m worldpilot.cli"
TORCHRUN="$PY -m torch.distributed.run --standalone --nproc_per_node=1"
STEP_TIMEOUT=300  # seconds any one step may take before the check fails
T0=$(date +%s)
N=0

step() {  # step NAME COMMAND...: print it; run it (unless --dry-run) under a timeout, with its wall time
  local name="$1"; shift
  N=$((N + 1))
  echo "### [$N] $name"
  echo "+ $*"
  if [ "$DRY" = 1 ]; then return 0; fi
  local t=$(date +%s)
  timeout "$STEP_TIMEOUT" "$@"
  echo "    ($name: $(( $(date +%s) - t )) s)"
}

TRAIN_COMMON=(--data "$W/data" --priors "$W/priors" --preset full --batch-size 16 --log-every 20 --save-every 100
              --warmup 20 --no-progress --device cuda)
HF=(--backbone hf --hf-path "$W/tiny_qwen3vl")

if [ "$DRY" = 0 ]; then rm -rf "$W"; fi
step "install (make install; nothing else)" make install
step "CUDA is visible to torch" $PY -c "import torch; assert torch.cuda.is_available(), 'torch.cuda.is_available() is False: a CPU torch build or no GPU'; print(torch.__version__, torch.version.cuda, torch.cuda.get_device_name(0), f'{torch.cuda.get_device_properties(0).total_memory / 1e9:.1f} GB'); print('bf16 supported:', torch.cuda.is_bf16_supported())"
step "nccl all-reduce, one process via torchrun" $TORCHRUN -m worldpilot.train.distributed
step "demonstrations (CPU, MuJoCo)" $WP collect --suite tabletop --episodes 24 --out "$W/data"
step "tiny random Qwen3-VL directory (offline)" $PY tests/fixtures/hf_tiny.py "$W/tiny_qwen3vl"
step "tiny WAM (CPU; the prior source only)" $WP train-wam --kind vae --data "$W/data" --out "$W/wam" --steps 60 --no-progress
step "prior cache on the GPU" $WP precompute --wam "$W/wam" --data "$W/data" --out "$W/priors" --device cuda --no-progress
step "full, tiny backbone, 200 steps, DDP path, bf16 autocast" \
  $WP train "${TRAIN_COMMON[@]}" --steps 200 --out "$W/full_tiny"
step "full, hf tiny Qwen3-VL, 200 steps, DDP path, bf16 autocast" \
  $WP train "${TRAIN_COMMON[@]}" "${HF[@]}" --steps 200 --out "$W/full_hf"
step "full, hf, FSDP2 bf16 params + activation checkpointing, nccl, 100 of 200 steps" \
  $TORCHRUN -m worldpilot.cli train "${TRAIN_COMMON[@]}" "${HF[@]}" --strategy fsdp --fsdp-param-dtype bfloat16 \
  --activation-checkpointing --steps 100 --out "$W/full_hf_fsdp"
step "the same FSDP run resumed from its sharded state to 200 steps" \
  $TORCHRUN -m worldpilot.cli train "${TRAIN_COMMON[@]}" "${HF[@]}" --strategy fsdp --fsdp-param-dtype bfloat16 \
  --activation-checkpointing --steps 200 --resume --out "$W/full_hf_fsdp"
step "serve --device cuda (the FSDP run's export), 2 clients x 50 requests" \
  $PY benchmarks/serve_load.py --checkpoint "$W/full_hf_fsdp/checkpoint" --device cuda --clients 2 --requests 50 \
  --out "$W/serve.json"
step "summary (throughput, peak memory, finite losses)" \
  $PY benchmarks/gpu_check_summary.py "$W/full_tiny" "$W/full_hf" "$W/full_hf_fsdp"

if [ "$DRY" = 1 ]; then
  echo "dry run: $N steps printed, none run"
else
  echo "gpu_check: all $N steps passed in $(( $(date +%s) - T0 )) s"
fi

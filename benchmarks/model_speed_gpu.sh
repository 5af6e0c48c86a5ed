#!/usr/bin/env bash
# FLOWER full preset on one GPU in bf16: training samples/s at batch 64, sampling latency and
# throughput at chunk 50 (4 Euler steps), peak VRAM. Random weights, no download needed.
#   bash benchmarks/model_speed_gpu.sh            # JSON to benchmarks/out/ (or $OUT when set)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python )}
DEST=${OUT:-benchmarks/out}
mkdir -p "$DEST"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" benchmarks/model_speed.py --preset flower --device cuda --dtype bf16 --chunk 50 --train-batch 64 \
    --infer-batch 32 --json "$DEST/model_speed_flower_cuda.json"
# Optional: torch.compile of the Flow Transformer blocks (inference only); a failure is reported, not fatal.
"$PY" benchmarks/model_speed.py --preset flower --device cuda --dtype bf16 --chunk 50 --skip-train --compile \
    --infer-batch 32 --json "$DEST/model_speed_flower_cuda_compile.json" || echo "compile run failed (see above)"

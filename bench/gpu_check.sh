#!/usr/bin/env bash
# The paper-size GPU check (bench/gpu_check.py): latency per chunk with the demo cached, encode_demo, batched
# throughput at 1/8/32 sessions, one training step's time and peak memory at batch 32. One H100, <= 8 minutes.
#
#   bash bench/gpu_check.sh            (from anywhere; PY=/path/to/python to pick the interpreter)
#
# Needs the project installed with a CUDA build of torch: pip install -e '.[train]' (or `make TORCH=torch install`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
if ! "$PY" -c "import contextflow.model, contextflow.train" 2>/dev/null; then
    echo "gpu_check: contextflow is not importable with $PY; install it: $PY -m pip install -e '.[train]'" >&2
    exit 2
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
# 480 s hard stop; the script itself stops starting sections after --budget-s
exec timeout 480 "$PY" -m bench.gpu_check --budget-s 420 "$@"

#!/usr/bin/env bash
# The GPU check in one short run (see benchmarks/gpu.py): device and versions, SDPA kernels, the latency table at
# paper size (eager and compiled, bf16), measured vs estimated peak memory per setting, training MFU.
#   bash benchmarks/gpu.sh [extra gpu.py flags, e.g. --presets pi05 acot --steps 3]
# On 8 GPUs, also: torchrun --nproc_per_node 8 benchmarks/gpu.py --only memory   (the FSDP2 setting)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
exec "$PY" benchmarks/gpu.py "$@"

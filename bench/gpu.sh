#!/usr/bin/env bash
# One-go GPU benchmark: the device, parity at highest matmul precision and the bf16 forward's
# error on the parity fixture, and forward (batch 1, 8) / train step (batch 3, 12) in float32
# and bfloat16 at the CARLA config, all into one JSON record (bench/speed.py's, with the
# commit, device and date). Uses the preinstalled JAX; needs no network. Meant to finish in
# under 8 minutes on one H100 (each item compiles once; the train steps dominate).
#
#   bash bench/gpu.sh [OUT.json]                  (default out/gpu_bench.json)
#
# Environment (all optional):
#   PYTHON                    interpreter (default: python3 on the PATH, e.g. an activated venv)
#   SBEVNET_BENCH_CONFIG      config (default configs/carla.py)
#   SBEVNET_BENCH_PLAN        what:batch list (default forward:1,forward:8,train:3,train:12)
#   SBEVNET_BENCH_DTYPES      model.dtype list (default float32,bfloat16)
#   SBEVNET_BENCH_PARITY      fixture dir (default: the first of ../shared/parity/carla,
#                             shared/parity/carla, parity_fixture/carla that exists; "none" skips)
#   SBEVNET_BENCH_ALLOW_CPU=1 run even when no GPU is visible (the CPU test of this script)
#   SBEVNET_BENCH_EXTRA       extra flags for bench/speed.py (e.g. "--runs=3")
#   SBEVNET_BENCH_TIMEOUT     seconds before the python part is killed (default 460)
set -euo pipefail
cd "$(dirname "$0")/.."

OUT="${1:-out/gpu_bench.json}"
mkdir -p "$(dirname "$OUT")"
PYTHON="${PYTHON:-python3}"

echo "== bench/gpu.sh: $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(hostname)"
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
elif [[ "${SBEVNET_BENCH_ALLOW_CPU:-0}" != 1 ]]; then
  echo "no nvidia-smi: no NVIDIA GPU visible (set SBEVNET_BENCH_ALLOW_CPU=1 to run anyway)" >&2
  exit 3
fi
"$PYTHON" -c 'import jax, jaxlib; print("jax", jax.__version__, "jaxlib", jaxlib.__version__, "devices", jax.devices())'

PARITY="${SBEVNET_BENCH_PARITY:-}"
if [[ -z "$PARITY" ]]; then
  for d in ../shared/parity/carla shared/parity/carla parity_fixture/carla; do
    if [[ -f "$d/fixture.json" ]]; then PARITY="$d"; break; fi
  done
  [[ -n "$PARITY" ]] || { echo "parity fixture not found: parity skipped"; PARITY=none; }
fi
[[ "$PARITY" == none ]] && PARITY=""

# GPU memory: let XLA take what it needs per item instead of 75% up front; a float32 train
# step at batch 12 needs tens of GB.
export XLA_PYTHON_CLIENT_PREALLOCATE="${XLA_PYTHON_CLIENT_PREALLOCATE:-false}"

# The python part (tests/test_bench.py runs this same command on the CPU with a tiny config).
timeout "${SBEVNET_BENCH_TIMEOUT:-460}" "$PYTHON" bench/speed.py \
  --config="${SBEVNET_BENCH_CONFIG:-configs/carla.py}" \
  --plan="${SBEVNET_BENCH_PLAN:-forward:1,forward:8,train:3,train:12}" \
  --dtypes="${SBEVNET_BENCH_DTYPES:-float32,bfloat16}" \
  --parity="$PARITY" --out="$OUT" ${SBEVNET_BENCH_EXTRA:-}
echo "== wrote $OUT"

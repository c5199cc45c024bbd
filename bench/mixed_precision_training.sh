#!/bin/bash
# bf16 vs float32 training on the synthetic default (issue 6 part 3, issue 16 item 3): three
# seeds each, then the authors' evaluation of each set (per seed, mean ± std, ensemble).
#
#   bash bench/mixed_precision_training.sh [SEEDS...]      (default: 0 1 2)
#
# Runs go to runs/mp_<dtype>/ckpt_<seed>, evaluations to runs/mp_<dtype>/eval_test/, logs to
# runs/mp_logs/. Six 600-step runs: about 50 min on an idle 2-core CPU (a run that finished
# is not trained again: train.py resumes from its checkpoint). On the CPU XLA
# computes bf16 convolutions in float32 and rounds their inputs and outputs to bf16, so this
# measures bf16's rounding, not its speed.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -gt 0 ]; then seeds=("$@"); else seeds=(0 1 2); fi
mkdir -p runs/mp_logs
for seed in "${seeds[@]}"; do
  for dt in bfloat16 float32; do
    echo "=== $dt seed $seed start $(date +%T)"
    python train.py --config=configs/synthetic.py --config.seed="$seed" \
      --config.model.dtype="$dt" --workdir="runs/mp_$dt/ckpt_$seed" \
      > "runs/mp_logs/train_${dt}_$seed.log" 2>&1
    tail -1 "runs/mp_logs/train_${dt}_$seed.log"
  done
done
for dt in bfloat16 float32; do
  dirs=$(printf "runs/mp_$dt/ckpt_%s," "${seeds[@]}")
  python evaluate.py --ensemble "${dirs%,}" --out "runs/mp_$dt/eval_test" | tail -12
done

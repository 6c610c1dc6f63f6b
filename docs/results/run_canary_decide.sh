#!/usr/bin/env bash
# Issue 44's canary runs: Method IV with the trend rule (configs/results/canary_decide.toml) on the
# canary_v2 data, each chosen checkpoint evaluated on the same 100 unseen episodes (seeds 200000-200099)
# as the committed canary_learn_chunk10 runs of Methods I, III and IV, so the tables pair them.
# Usage: bash docs/results/run_canary_decide.sh [TRAINING_SEEDS...]   (default: 0 1 2)
# Reruns skip what is finished (also runs whose records are kept under docs/results/records, lib.sh)
# and resume an interrupted training run.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh
SEEDS=("${@:-0 1 2}")
SEEDS=(${SEEDS[*]})

canary_v2_data

for seed in "${SEEDS[@]}"; do
  run=runs/results/canary_decide-method_IV-seed${seed}
  if recorded "$run"; then continue; fi
  train_run "$run" --config configs/results/canary_learn.toml --config configs/methods/method_IV.toml \
    --config configs/results/canary_cpu_trainer.toml --config configs/results/canary_decide.toml \
    --set "run.seed=${seed}" --set metrics.enabled=false --set run.torch_threads="${TORCH_THREADS:-0}"
  [ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes 100 \
    --seeds 1 --workers 2 --max-episode-steps 200 --label "Method IV, trend rule" \
    --json "$run/eval_best.json" | tee "$run/eval_best.txt"
  keep_records "$run"
done

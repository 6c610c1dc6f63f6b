#!/usr/bin/env bash
# The issue-11 canary measurements of docs/results.md: demos (success held 10 steps), shards stored at 512
# points with 50 goal points, then the methods, each best checkpoint evaluated on 100 unseen episodes.
# Usage: bash docs/results/run_canary_learn.sh [METHODS] [TRAINING_SEEDS...]   (default: "I IV" 0)
# CHUNK=k trains with policy.action_chunk=k into runs/results/canary_learn_chunk<k>-... instead.
# Reruns skip what is finished (also runs whose records are kept under docs/results/records, lib.sh)
# and resume an interrupted training run.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh
METHODS=(${1:-I IV})
shift || true
SEEDS=("${@:-0}")
CHUNK=${CHUNK:-1}
name=canary_learn
chunk=()
if [ "$CHUNK" != 1 ]; then
  name=canary_learn_chunk${CHUNK}
  chunk=(--set "policy.action_chunk=${CHUNK}")
fi

canary_v2_data

for seed in "${SEEDS[@]}"; do
  for method in "${METHODS[@]}"; do
    run=runs/results/${name}-method_${method}-seed${seed}
    if recorded "$run"; then continue; fi
    budget=()
    case "$method" in I|III) budget=(--set controller.stage_one_max_steps=8000) ;; esac
    train_run "$run" --config configs/results/canary_learn.toml --config "configs/methods/method_${method}.toml" \
      --config configs/results/canary_cpu_trainer.toml --set "run.seed=${seed}" --set metrics.enabled=false \
      --set run.torch_threads="${TORCH_THREADS:-0}" "${budget[@]}" "${chunk[@]}"
    [ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes 100 \
      --seeds 1 --workers 2 --max-episode-steps 200 --label "Method ${method}" \
      --json "$run/eval_best.json" | tee "$run/eval_best.txt"
    keep_records "$run"
  done
done

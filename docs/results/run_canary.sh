#!/usr/bin/env bash
# The canary measurements of docs/results.md, end to end: demos, shards, three methods, evaluation.
# Usage: bash docs/results/run_canary.sh [TRAINING_SEEDS...]   (default: 0)
# Reruns skip what is finished and resume an interrupted training run.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh
SEEDS=("${@:-0}")

[ -f data/canary/demos/trajectory.h5 ] || $PY -m actors.generate --task PickCube-v0 --episodes 120 \
  --workers 2 --out data/canary/demos --seed 1000 --sim-device cpu
[ -f data/canary/shards/manifest.json ] || $PY -m actors.convert --demos data/canary/demos/trajectory.h5 \
  --out data/canary/shards --workers 2 --task PickCube-v0 --n-points 256 --frame ee --sim-device cpu

for seed in "${SEEDS[@]}"; do
  for method in I III IV; do
    run=runs/results/canary-method_${method}-seed${seed}
    # Same 2,000 steps for every method: IV spends them as 1,400 in stage one and 600 in stage two.
    budget=()
    [ "$method" = IV ] || budget=(--set controller.stage_one_max_steps=2000)
    train_run "$run" --config configs/results/canary.toml --config "configs/methods/method_${method}.toml" \
      --config configs/results/canary_cpu_trainer.toml --set "run.seed=${seed}" --set metrics.enabled=false \
      "${budget[@]}"
    [ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes 50 \
      --seeds 1 --workers 2 --max-episode-steps 200 --label "Method ${method}" \
      --json "$run/eval_best.json" | tee "$run/eval_best.txt"
  done
done

#!/usr/bin/env bash
# Longer canary training: copies of the 2,000-step Methods I and III runs of one training seed, trained
# on to STEPS by --resume with raised budgets, then the 50-episode evaluation of each chosen checkpoint.
# Usage: bash docs/results/run_canary_long.sh [STEPS] [TRAINING_SEED]   (default: 4000 0)
# Needs the finished runs of run_canary.sh for that seed; reruns skip what is finished.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
PY=.venv/bin/python
STEPS=${1:-4000}
SEED=${2:-0}

for method in I III; do
  short=runs/results/canary-method_${method}-seed${SEED}
  run=runs/results/canary-${STEPS}-method_${method}-seed${SEED}
  [ -f "$short/summary.json" ] || { echo "error: $short has not finished; run docs/results/run_canary.sh $SEED first" >&2; exit 2; }
  if [ ! -d "$run" ]; then
    cp -r "$short" "$run.tmp"
    rm -f "$run.tmp"/eval_best.* "$run.tmp"/diagnose_latest.*
    mv "$run.tmp" "$run"
  fi
  if [ "$($PY -c "import json,sys; print(json.load(open(sys.argv[1]))['steps'])" "$run/summary.json")" -lt "$STEPS" ]; then
    $PY -m learner.main --resume "$run" --set "run.max_steps=${STEPS}" --set "controller.stage_one_max_steps=${STEPS}"
  fi
  [ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes 50 \
    --seeds 1 --workers 2 --max-episode-steps 200 --label "Method ${method}, ${STEPS} steps" \
    --json "$run/eval_best.json" | tee "$run/eval_best.txt"
done

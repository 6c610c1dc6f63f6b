#!/usr/bin/env bash
# The issue-11 Fill-v0 measurement of docs/results.md: the expert recorded straight into shards by
# actors.record (one simulation per episode, in the training control mode, 2,400 points stored, the learner
# draws 1,200 per batch), GP2E (Method III) with the canary's learning fixes and 10-action chunks, then
# evaluator.main on unseen seeds 200000 onwards.
# Usage: [EPISODES=16] [STEPS=3000] [EVAL_EPISODES=50] bash docs/results/run_fill_learn.sh
# Reruns skip what is finished: the recording resumes per written shard, the training from its last
# checkpoint, the evaluation from the episodes evaluator.main kept.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

$PY -m actors.record --task Fill-v0 --episodes "${EPISODES:-16}" --seed 100 --out data/fill_learn/shards \
  --workers 2 --n-points 2400 --frame ee --sim-device cpu

run=runs/results/fill_learn-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/fill_learn.toml \
  --set metrics.enabled=false --set "run.max_steps=${STEPS:-3000}" \
  --set "controller.stage_one_max_steps=${STEPS:-3000}"
[ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes "${EVAL_EPISODES:-50}" \
  --seeds 1 --workers 2 --max-episode-steps 250 --label "Method III" --json "$run/eval_best.json" \
  | tee "$run/eval_best.txt"
keep_records "$run"

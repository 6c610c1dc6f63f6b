#!/usr/bin/env bash
# The Pour-v0 measurement of docs/results.md: the expert recorded straight into shards by actors.record
# on the unseen seeds of docs/experts.md (8000-8009; one simulation per episode, in the training control
# mode, 2,400 points stored, the learner draws 1,200 per batch), GP2E (Method III) for 3,000 steps, 4
# evaluation episodes.
# Usage: [EPISODES=10] [STEPS=3000] [EVAL_EPISODES=4] bash docs/results/run_pour.sh   (reruns skip what is finished:
# the recording resumes per written shard, one Pour episode each, and the training from its last
# checkpoint). The measured run: EPISODES=5 STEPS=2000 EVAL_EPISODES=2, what one 3-hour session allowed.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

$PY -m actors.record --task Pour-v0 --episodes "${EPISODES:-10}" --seed 8000 --out data/pour/shards --workers 2 \
  --n-points 2400 --frame ee --sim-device cpu

run=runs/results/pour-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/pour.toml \
  --set metrics.enabled=false --set "eval.episodes=${EVAL_EPISODES:-4}" --set "run.max_steps=${STEPS:-3000}" \
  --set "controller.stage_one_max_steps=${STEPS:-3000}"

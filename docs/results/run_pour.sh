#!/usr/bin/env bash
# The Pour-v0 measurement of docs/results.md: the expert recorded straight into shards by actors.record
# on the unseen seeds of docs/experts.md (8000-8009; one simulation per episode, in the training control
# mode, 2,400 points stored, the learner draws 1,200 per batch), GP2E (Method III) for 3,000 steps, 4
# evaluation episodes.
# Usage: bash docs/results/run_pour.sh   (reruns skip what is finished: the recording resumes per
# written shard, one Pour episode each, and the training from its last checkpoint)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

$PY -m actors.record --task Pour-v0 --episodes 10 --seed 8000 --out data/pour/shards --workers 2 \
  --n-points 2400 --frame ee --sim-device cpu

run=runs/results/pour-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/pour.toml \
  --set metrics.enabled=false

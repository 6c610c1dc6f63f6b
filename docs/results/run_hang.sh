#!/usr/bin/env bash
# The Hang-v0 measurement of docs/results.md: 10 scripted demos (the expert's unseen-seed check, seeds
# 3000-3009), their conversion (2,400 points stored; the learner draws 1,200 per batch), GP2E (Method III)
# for 3,000 steps, 4 in-run evaluation episodes, then 12 more unseen episodes of the chosen checkpoint.
# Usage: bash docs/results/run_hang.sh   (reruns skip what is finished; the conversion resumes itself)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

[ -f data/hang/demos/trajectory.h5 ] || $PY -m actors.generate --task Hang-v0 --episodes 10 --workers 2 \
  --out data/hang/demos --seed 3000 --sim-device cpu
$PY -m actors.convert --demos data/hang/demos/trajectory.h5 \
  --out data/hang/shards --workers 2 --task Hang-v0 --n-points 2400 --frame ee --sim-device cpu

run=runs/results/hang-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/hang.toml \
  --set metrics.enabled=false
[ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes 12 --seeds 1 \
  --workers 2 --label "Hang-v0 GP2E" --json "$run/eval_best.json" | tee "$run/eval_best.txt"

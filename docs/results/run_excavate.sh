#!/usr/bin/env bash
# The Excavate-v0 measurement of docs/results.md: 10 scripted demos (the expert's unseen-seed check, seeds
# 7000-7009), their conversion at 1200 points in the end-effector frame, GP2E (Method III) for 3,000
# steps, 4 evaluation episodes.
# Usage: bash docs/results/run_excavate.sh   (reruns skip what is finished; the conversion resumes itself)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

[ -f data/excavate/demos/trajectory.h5 ] || $PY -m actors.generate --task Excavate-v0 --episodes 10 \
  --workers 2 --out data/excavate/demos --seed 7000 --sim-device cpu
$PY -m actors.convert --demos data/excavate/demos/trajectory.h5 \
  --out data/excavate/shards --workers 2 --task Excavate-v0 --n-points 1200 --frame ee --sim-device cpu

run=runs/results/excavate-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/excavate.toml \
  --set metrics.enabled=false

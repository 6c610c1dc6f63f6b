#!/usr/bin/env bash
# The Pour-v0 measurement of docs/results.md: the expert's unseen-seed check of docs/experts.md (seeds
# 8000-8009 in three generate runs, 8 successful), merged into one demo file by ManiSkill2's own
# merge_trajectory, converted with 2,400 points stored (the learner draws 1,200 per batch), GP2E
# (Method III) for 3,000 steps, 4 evaluation episodes.
# Usage: bash docs/results/run_pour.sh   (reruns skip what is finished; the conversion resumes only from
# written shards, and all of Pour's transitions fit in one, so let it run to its end: docs/experts.md)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

generate() {  # OUT SEED EPISODES WORKERS
  [ -f "$1/trajectory.h5" ] || $PY -m actors.generate --task Pour-v0 --episodes "$3" --workers "$4" \
    --seed "$2" --out "$1" --sim-device cpu
}
generate data/pour/demos 8000 2 2
generate data/pour/demos_8002 8002 7 1
generate data/pour/demos_8008 8008 2 1
[ -f data/pour/merged/trajectory.h5 ] || $PY -m mani_skill2.trajectory.merge_trajectory \
  -i data/pour/demos data/pour/demos_8002 data/pour/demos_8008 -o data/pour/merged/trajectory.h5
$PY -m actors.convert --demos data/pour/merged/trajectory.h5 \
  --out data/pour/shards --workers 2 --task Pour-v0 --n-points 2400 --frame ee --sim-device cpu

run=runs/results/pour-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/pour.toml \
  --set metrics.enabled=false

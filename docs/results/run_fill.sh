#!/usr/bin/env bash
# The Fill-v0 measurement of docs/results.md: 10 scripted demos, conversion, GP2E, 4 evaluation episodes.
# Usage: bash docs/results/run_fill.sh   (reruns skip what is finished and resume an interrupted run)
# Then the run is trained on from 1,500 to 3,000 steps in a copy (see the end).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

[ -f data/fill/demos/trajectory.h5 ] || $PY -m actors.generate --task Fill-v0 --episodes 10 --workers 2 \
  --out data/fill/demos --seed 100 --sim-device cpu
[ -f data/fill/shards/manifest.json ] || $PY -m actors.convert --demos data/fill/demos/trajectory.h5 \
  --out data/fill/shards --workers 2 --task Fill-v0 --n-points 1200 --frame ee --sim-device cpu

run=runs/results/fill-method_III-seed0
train_run "$run" --config configs/methods/method_III.toml --config configs/results/fill.toml \
  --set metrics.enabled=false

# The same run trained on to 3,000 steps: a copy, resumed with raised budgets, evaluated at its end.
long=runs/results/fill-3000-method_III-seed0
if [ ! -d "$long" ]; then
  cp -r "$run" "$long.tmp"
  mv "$long.tmp" "$long"
fi
if [ "$($PY -c "import json,sys; print(json.load(open(sys.argv[1]))['steps'])" "$long/summary.json")" -lt 3000 ]; then
  $PY -m learner.main --resume "$long" --set run.max_steps=3000 --set controller.stage_one_max_steps=3000
fi

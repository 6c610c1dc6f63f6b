#!/usr/bin/env bash
# Where the canary policies of docs/results.md fail: evaluator.diagnose on each finished seed-0 run's last
# checkpoint (5 demo seeds + 5 unseen seeds, closed loop, plus data/env parity and open-loop error).
# Usage: bash docs/results/diagnose_canary.sh   (after run_canary.sh)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
for run in runs/results/canary-method_*-seed0; do
  [ -f "$run/summary.json" ] && [ ! -f "$run/diagnose_latest.json" ] || continue
  .venv/bin/python -m evaluator.diagnose --checkpoint "$run/checkpoints/latest.pt" --shards data/canary/shards \
    --demos data/canary/demos/trajectory.h5 --episodes 5 --json "$run/diagnose_latest.json" \
    | tee "$run/diagnose_latest.txt"
done

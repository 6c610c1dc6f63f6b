#!/usr/bin/env bash
# What GP2E's attention learned in each finished canary run (docs/results.md): evaluator.diagnose's
# attention measurements on the run's last checkpoint, with the closed loop cut to one step.
# Usage: bash docs/results/attention_canary.sh   (after run_canary.sh)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
for run in runs/results/canary-*method_III-seed* runs/results/canary-*method_IV-seed*; do
  [ -f "$run/summary.json" ] && [ ! -f "$run/diagnose_attention.json" ] || continue
  .venv/bin/python -m evaluator.diagnose --checkpoint "$run/checkpoints/latest.pt" --shards data/canary/shards \
    --demos data/canary/demos/trajectory.h5 --episodes 1 --max-episode-steps 1 \
    --json "$run/diagnose_attention.json" | grep -A2 "^attention" | sed "s|^|$run: |"
done

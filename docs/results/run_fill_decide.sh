#!/usr/bin/env bash
# Issues 44 and 41: Fill-v0, Method IV with the trend rule (configs/results/fill_decide.toml). The expert
# recorded straight into shards (50 episodes, seeds 100-149), the run evaluated in-run on 8 episodes a
# version (seeds 100000-100007, top-ups from 100008), its chosen checkpoint then on 50 unseen episodes
# (seeds 200000-200049, as the committed Method III run).
# Usage: [SEED=0] bash docs/results/run_fill_decide.sh
# Reruns skip what is finished: the recording resumes per written shard, the training from its last
# checkpoint, the evaluation from the episodes evaluator.main kept.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh
seed=${SEED:-0}

$PY -m actors.record --task Fill-v0 --episodes 50 --seed 100 --out data/fill_decide/shards \
  --workers "${RECORD_WORKERS:-2}" --n-points 2400 --frame ee --sim-device cpu

run=runs/results/fill_decide-method_IV-seed${seed}
if recorded "$run"; then exit 0; fi
train_run "$run" --config configs/methods/method_IV.toml --config configs/results/fill_learn.toml \
  --config configs/results/fill_decide.toml --set "run.seed=${seed}" --set metrics.enabled=false
[ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes 50 \
  --seeds 1 --workers 2 --max-episode-steps 250 --label "Method IV, trend rule" --json "$run/eval_best.json" \
  | tee "$run/eval_best.txt"
keep_records "$run"

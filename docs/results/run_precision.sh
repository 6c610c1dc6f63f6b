#!/usr/bin/env bash
# The bf16-against-fp32 check of docs/results.md: the quickstart run (python -m learner.main's defaults,
# its PickCube-v0 data made when absent) with trainer.amp forced on (bf16) or off (fp32) and a training
# seed; each chosen checkpoint evaluated on the same unseen seeds (200000 onwards); then evaluator.curves
# over the loss curves and evaluator.table --ablation over the success, the first run the reference.
# Same seed, other precision, against same precision, other seed: is bf16 inside the seed-to-seed noise?
# Needs bf16 matrix units (AMX or AVX-512 BF16) or a GPU: elsewhere forced bf16 is emulated, far slower.
# Usage: [RUNS="fp32-seed0 bf16-seed0 fp32-seed1 bf16-seed1"] [EVAL_EPISODES=100] bash docs/results/run_precision.sh
# Reruns skip what is finished: a training resumes from its last checkpoint, an evaluation from the
# episodes evaluator.main kept.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh

runs=()
for name in ${RUNS:-fp32-seed0 bf16-seed0 fp32-seed1 bf16-seed1}; do
  precision=${name%-seed*}
  seed=${name#*-seed}
  case $precision in
    bf16) amp=true ;;
    fp32) amp=false ;;
    *) echo "error: run names are bf16-seedN or fp32-seedN, not $name" >&2; exit 2 ;;
  esac
  run=runs/precision/quickstart-$name
  train_run "$run" --set "trainer.amp=$amp" --set "run.seed=$seed"
  [ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" \
    --episodes "${EVAL_EPISODES:-100}" --seeds 1 --workers 2 --max-episode-steps 200 \
    --label "$precision, seed $seed" --json "$run/eval_best.json" | tee "$run/eval_best.txt"
  keep_records "$run"
  runs+=("$run")
done
$PY -m evaluator.curves "${runs[@]}" --out docs/results/precision_curves.png | tee runs/precision/curves.txt
$PY -m evaluator.table --ablation "${runs[@]}" | tee runs/precision/table.txt

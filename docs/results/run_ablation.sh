#!/usr/bin/env bash
# The canary ablation of docs/results.md: one row per learning option, each a short run from the same
# data (configs/results/canary_learn.toml; run docs/results/run_canary_learn.sh first to make it), trained
# for STEPS steps with one evaluation at the end, then its checkpoint evaluated on EPISODES unseen seeds;
# a GP2E row also gets evaluator.diagnose's attention measurements (diagnose_attention.json).
# Usage: bash docs/results/run_ablation.sh [ROWS...]   (default: every row; STEPS=3000 EPISODES=50)
# Reruns skip finished rows, and rows whose records are kept under docs/results/records (lib.sh).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source docs/results/lib.sh
STEPS=${STEPS:-3000}
EPISODES=${EPISODES:-50}

declare -A METHOD=(
  [I_full]=I [I_raw_state]=I [I_qvel_keep]=I [I_qvel_dropout]=I [I_goal_in_state]=I [I_gripper_0.3]=I
  [I_fixed_points]=I [I_baseline]=I [I_chunk]=I
  [III_full]=III [III_bias_none]=III [III_bias_strong]=III [III_ema]=III [III_chunk]=III
)
declare -A SETTINGS=(
  [I_full]=""
  [I_raw_state]="policy.state_standardize=false"
  [I_qvel_keep]="policy.qvel=keep"
  [I_qvel_dropout]="policy.qvel=dropout"
  [I_goal_in_state]="env.goal_points=0"
  [I_gripper_0.3]="trainer.gripper_loss_weight=0.3"
  [I_fixed_points]="data.resample_points=false"
  [I_baseline]="policy.state_standardize=false policy.qvel=keep env.goal_points=0"
  [I_chunk]="policy.action_chunk=10"
  [III_full]=""
  [III_bias_none]="policy.gp2e.position_bias=none"
  [III_bias_strong]="policy.gp2e.position_bias_init_std=0.3 policy.gp2e.position_bias_lr_scale=10"
  [III_ema]="trainer.ema_decay=0.999"
  [III_chunk]="policy.action_chunk=10"
)
ROWS=("${@:-I_full I_raw_state I_qvel_keep I_qvel_dropout I_goal_in_state I_gripper_0.3 I_fixed_points I_baseline I_chunk III_full III_bias_none III_bias_strong III_ema III_chunk}")
ROWS=(${ROWS[*]})

for row in "${ROWS[@]}"; do
  run=runs/ablation/${row}
  if recorded "$run"; then continue; fi
  if [ ! -f "$run/summary.json" ]; then
    rm -rf "$run"
    overrides=()
    for setting in ${SETTINGS[$row]}; do overrides+=(--set "$setting"); done
    $PY -m learner.main --run-dir "$run" \
      --config configs/results/canary_learn.toml --config "configs/methods/method_${METHOD[$row]}.toml" \
      --config configs/results/canary_cpu_trainer.toml --set metrics.enabled=false \
      --set run.max_steps="$STEPS" --set controller.stage_one_max_steps="$STEPS" \
      --set eval.eval_every=100000 --set eval.episodes=2 --set run.torch_threads="${TORCH_THREADS:-0}" \
      "${overrides[@]}"
  fi
  [ -f "$run/eval_best.json" ] || $PY -m evaluator.main --checkpoint "$run/best.pt" --episodes "$EPISODES" \
    --seeds 1 --workers 2 --max-episode-steps 200 --label "$row" --json "$run/eval_best.json" \
    | tee "$run/eval_best.txt"
  if [ "${METHOD[$row]}" = III ] && [ ! -f "$run/diagnose_attention.json" ]; then
    $PY -m evaluator.diagnose --checkpoint "$run/best.pt" --shards data/canary_v2/shards \
      --demos data/canary_v2/demos/trajectory.h5 --episodes 1 --max-episode-steps 1 \
      --json "$run/diagnose_attention.json" | grep -A2 "^attention" | sed "s|^|$row: |"
  fi
  keep_records "$run"
done

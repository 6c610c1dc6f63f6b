# Shared by the docs/results scripts (sourced, not run).
PY=.venv/bin/python

# train_run RUN_DIR LEARNER_ARGS...: start the learner run in RUN_DIR with the given arguments, resume it
# where an earlier call was interrupted (a config but no summary, or a summary of a Ctrl-C / SIGTERM
# stop), or do nothing once it has finished.
train_run() {
  local run=$1
  shift
  if [ -f "$run/config.json" ] && { [ ! -f "$run/summary.json" ] || stopped_by_signal "$run"; }; then
    $PY -m learner.main --resume "$run"
  elif [ ! -f "$run/summary.json" ]; then
    $PY -m learner.main --run-dir "$run" "$@"
  fi
}

# stopped_by_signal RUN: true when RUN's summary says a signal stopped it (it is resumable, not finished).
stopped_by_signal() {
  grep -q '"stopped_by_signal": "' "$1/summary.json"
}

# The small files of each finished, evaluated run (config, logs, summary, evaluation; no checkpoints)
# are copied under docs/results/records and committed, so a table over training seeds grows across
# sessions and machines: python -m evaluator.table reads only these files.
RECORDS=docs/results/records
KEPT_FILES=(config.json summary.json train.jsonl eval.jsonl controller.jsonl eval_best.json diagnose_attention.json)

# records_of RUN: where RUN's kept files go (runs/ablation/I_full -> docs/results/records/ablation/I_full).
records_of() {
  echo "$RECORDS/${1#runs/}"
}

# keep_records RUN: copy RUN's small files to records_of RUN, into a staging folder renamed into place
# at the end, so an interrupted copy leaves no record (and `recorded` stays false for the run).
keep_records() {
  local run=$1 kept staging
  kept=$(records_of "$run")
  staging="$kept.partial"
  rm -rf "$staging"
  mkdir -p "$staging"
  for file in "${KEPT_FILES[@]}"; do
    if [ -f "$run/$file" ]; then cp "$run/$file" "$staging/$file"; fi
  done
  rm -rf "$kept"
  mv "$staging" "$kept"
}

# recorded RUN: true once RUN's evaluation is kept (it finished in this or an earlier session).
recorded() {
  [ -f "$(records_of "$1")/eval_best.json" ]
}

# canary_v2_data: the canary demos (200, success held 10 steps) and their shards (512 points stored, 50
# goal points), made once; the issue-11 and issue-44 canary runs train on them.
canary_v2_data() {
  [ -f data/canary_v2/demos/trajectory.h5 ] || $PY -m actors.generate --task PickCube-v0 --episodes 200 \
    --workers 2 --out data/canary_v2/demos --seed 1000 --sim-device cpu
  [ -f data/canary_v2/shards/manifest.json ] || $PY -m actors.convert --demos data/canary_v2/demos/trajectory.h5 \
    --out data/canary_v2/shards --workers 2 --task PickCube-v0 --n-points 512 --goal-points 50 --frame ee \
    --sim-device cpu
}

# Shared by the docs/results scripts (sourced, not run).
PY=.venv/bin/python

# train_run RUN_DIR LEARNER_ARGS...: start the learner run in RUN_DIR with the given arguments, resume it
# where an earlier call was interrupted (a config but no summary), or do nothing once it has finished.
train_run() {
  local run=$1
  shift
  if [ -f "$run/config.json" ] && [ ! -f "$run/summary.json" ]; then
    $PY -m learner.main --resume "$run"
  elif [ ! -f "$run/summary.json" ]; then
    $PY -m learner.main --run-dir "$run" "$@"
  fi
}

# runtime_env for `ray job submit --runtime-env configs/ray_runtime_env.yaml`: keep the upload small.
# Shards, demos, runs and caches stay out of the job package (patterns are .gitignore-style; a leading
# "/" anchors at the repository root, so common/data/ is kept); real shards live on shared storage.
excludes:
  - "/.git"
  - "/.venv"
  - "/.cache"
  - "/runs"
  - "/data"
  - "/demos"
  - "/shards"
  - "__pycache__"
  - "*.pt"
  - "*.h5"
  - "*.msgpack"

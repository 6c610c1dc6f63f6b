# runtime_env for `ray job submit --runtime-env configs/ray_runtime_env.yaml`: keep the upload small.
# Shards, demos, runs and caches stay out of the job package (patterns are .gitignore-style; a leading
# "/" anchors at the repository root, so common/data/ is kept); real shards live on shared storage.
# The cluster token that deploy/prometheus/render.py suggests linking beside its config never ships.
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
  - "/deploy/prometheus/ray_auth_token"

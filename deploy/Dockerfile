# syntax=docker/dockerfile:1
# The GP2E service image: Debian 12 set up by the project's own deploy/setup.sh (system packages with
# software Vulkan and Prometheus, the .venv with this package, the ManiSkill2 CPU path), for the Ray
# cluster launcher (deploy/cluster/ray-cluster.yaml) and KubeRay (deploy/cluster/kuberay/).
# Build from the repository root (BuildKit reads deploy/Dockerfile.dockerignore):
#   docker build -f deploy/Dockerfile -t gp2e-service:latest .
# GPU nodes need the NVIDIA container toolkit on the host; the image itself is the same for CPU and GPU.
FROM debian:bookworm

# The project cache (the ManiSkill2 CPU path's kernels, shaders, native builds) lives in the image at a
# fixed path, whatever user or HOME Ray's workers later run with.
ENV DEBIAN_FRONTEND=noninteractive \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    GP2E_CACHE_DIR=/opt/gp2e/cache

# Not part of the project's setup but needed around it: KubeRay's health probes call wget, and the
# cluster launcher syncs files with rsync.
RUN apt-get update -q \
    && apt-get install -y -q --no-install-recommends ca-certificates wget rsync \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY . /app
RUN bash deploy/setup.sh && rm -rf /var/lib/apt/lists/*

# The virtualenv first on PATH: `python` and `ray` are the project's own, in login shells too (the
# cluster launcher's; Debian's /etc/profile resets PATH, deploy/venv-profile.sh sets it again).
ENV VIRTUAL_ENV=/app/.venv \
    PATH=/app/.venv/bin:$PATH
RUN install -m 644 deploy/venv-profile.sh /etc/profile.d/gp2e-venv.sh

CMD ["python", "-m", "learner.main", "--help"]

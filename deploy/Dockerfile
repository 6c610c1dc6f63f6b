# syntax=docker/dockerfile:1
# The GP2E service image: Debian 12 set up by the project's own deploy/setup.sh (system packages with
# software Vulkan and Prometheus, the .venv with this package, the ManiSkill2 CPU path), for the Ray
# cluster launcher (deploy/cluster/ray-cluster.yaml) and KubeRay (deploy/cluster/kuberay/).
# Build from the repository root (BuildKit reads deploy/Dockerfile.dockerignore):
#   docker build -f deploy/Dockerfile -t gp2e-service:latest .                           (CPU nodes)
#   docker build -f deploy/Dockerfile --build-arg GP2E_CUDA=1 -t gp2e-service:gpu .      (GPU nodes)
# torch from the package index is its CUDA 13.0 build on Linux in both; the GPU image adds ManiSkill2's
# Warp built with CUDA (sm_80 and sm_90 unless GP2E_CUDA_ARCHS says otherwise) and the NVIDIA Vulkan
# driver entry for SAPIEN's renderer. GPU nodes need the NVIDIA container toolkit and a driver for
# CUDA 13.0 (580 or later).
FROM debian:bookworm
ARG GP2E_CUDA=0
ARG GP2E_CUDA_ARCHS=80,90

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
RUN GP2E_CUDA=$GP2E_CUDA GP2E_CUDA_ARCHS=$GP2E_CUDA_ARCHS bash deploy/setup.sh && rm -rf /var/lib/apt/lists/*

# What the NVIDIA container toolkit mounts: the CUDA driver, and its graphics libraries for Vulkan. The
# loader finds NVIDIA's Vulkan driver through this entry when the toolkit does not write one itself.
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
RUN if [ "$GP2E_CUDA" = 1 ] && [ ! -e /etc/vulkan/icd.d/nvidia_icd.json ]; then \
      mkdir -p /etc/vulkan/icd.d \
      && printf '%s\n' '{"file_format_version": "1.0.0",' \
        '"ICD": {"library_path": "libGLX_nvidia.so.0", "api_version": "1.3"}}' \
        > /etc/vulkan/icd.d/nvidia_icd.json; \
    fi

# The virtualenv first on PATH: `python` and `ray` are the project's own, in login shells too (the
# cluster launcher's; Debian's /etc/profile resets PATH, deploy/venv-profile.sh sets it again).
ENV VIRTUAL_ENV=/app/.venv \
    PATH=/app/.venv/bin:$PATH
RUN install -m 644 deploy/venv-profile.sh /etc/profile.d/gp2e-venv.sh

CMD ["python", "-m", "learner.main", "--help"]

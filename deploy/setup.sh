#!/usr/bin/env bash
# One-command setup on Debian 12 (bookworm), as root, with or without a GPU:
#   system packages (software Vulkan from bookworm-backports, Vulkan headers, compilers, Prometheus),
#   the virtualenv .venv with this package, and the ManiSkill2 CPU path in the project cache.
#   GP2E_CUDA=1 also builds ManiSkill2's Warp for GPUs (GP2E_CUDA_ARCHS, default 80,90: A100 and H100).
# Safe to run again: finished steps are skipped.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PYTHON="${PYTHON:-python3.11}"
VENV="${VENV:-.venv}"
BACKPORTS_LIST=/etc/apt/sources.list.d/gp2e-bookworm-backports.sources
APT_PACKAGES=(libvulkan-dev vulkan-tools build-essential prometheus git)
BACKPORTS_PACKAGES=(mesa-vulkan-drivers)

log() { echo "[setup] $*"; }
die() { echo "[setup] error: $*" >&2; exit 1; }

[ "$(id -u)" -eq 0 ] || die "run as root (system packages are installed with apt-get)"
command -v apt-get >/dev/null || die "this script needs Debian 12 (apt-get not found)"

mesa_is_new_enough() {
  local version
  version=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$version" ] && dpkg --compare-versions "$version" ge 25
}

packages_missing() {
  local package
  for package in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || return 0
  done
  command -v "$PYTHON" >/dev/null || return 0
  "$PYTHON" -c "import venv, ensurepip" 2>/dev/null || return 0
  mesa_is_new_enough || return 0
  return 1
}

if packages_missing; then
  log "installing system packages"
  apt-get update -q
  extra=()
  command -v "$PYTHON" >/dev/null || extra+=(python3 python3-dev)
  "$PYTHON" -c "import venv, ensurepip" 2>/dev/null || extra+=(python3-venv)
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
    "${APT_PACKAGES[@]}" "${extra[@]}"
  if [ ! -f "$BACKPORTS_LIST" ]; then
    log "adding bookworm-backports (same mirror as the configured bookworm source)"
    python3 deploy/apt_backports.py > "$BACKPORTS_LIST.partial"
    mv "$BACKPORTS_LIST.partial" "$BACKPORTS_LIST"
    apt-get update -q
  fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
    -t bookworm-backports "${BACKPORTS_PACKAGES[@]}"
  mesa_is_new_enough || die "mesa-vulkan-drivers from bookworm-backports (>= 25) did not install"
else
  log "system packages already installed"
fi

# Debian's prometheus package enables a service of its own that listens on every interface without auth;
# the project starts Prometheus itself, bound to 127.0.0.1 (deploy/README.md), so that one is disabled.
if [ -e /lib/systemd/system/prometheus.service ] && command -v systemctl >/dev/null \
    && [ "$(systemctl is-enabled prometheus.service 2>/dev/null)" = enabled ]; then
  if [ -d /run/systemd/system ]; then
    systemctl disable --now prometheus.service
  else
    systemctl disable prometheus.service  # edits the unit links; no running systemd needed
  fi
  log "disabled Debian's prometheus service (0.0.0.0:9090, no auth)"
fi

command -v "$PYTHON" >/dev/null || PYTHON=python3
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11)' \
  || die "Python 3.11 is required ($PYTHON is $("$PYTHON" --version 2>&1))"

if [ ! -x "$VENV/bin/python" ]; then
  log "creating virtualenv $VENV"
  "$PYTHON" -m venv "$VENV"
fi
log "installing the package and its dependencies into $VENV (versions from deploy/constraints.txt;"
log "  with NVIDIA's CUDA 13 compiler wheels, about 500 MB, which build ManiSkill2's Warp for GPUs)"
"$VENV/bin/python" -m pip install -q -c deploy/constraints.txt -e ".[dev,cuda-build]" 2>&1 \
  | { grep -v "^WARNING: Location" || true; } \
  || die "pip could not install the package; see its output above"
"$VENV/bin/python" -m pip check || die "the installed Python packages conflict; see the list above"
"$VENV/bin/python" -c "import mani_skill2, sapien, torch, ray" \
  || die "the Python dependencies did not install; see the pip output above"

log "building the ManiSkill2 CPU path (Vulkan shim layer, CPU Warp) and the bf16 LayerNorm+ReLU CPU kernel"
"$VENV/bin/python" -m common.envs.prepare
if [ "${GP2E_CUDA:-0}" = 1 ]; then
  log "building ManiSkill2's Warp for GPUs (CUDA, sm_${GP2E_CUDA_ARCHS:-80,90})"
  "$VENV/bin/python" -m common.envs.prepare --cuda --cuda-archs "${GP2E_CUDA_ARCHS:-80,90}"
fi

if vulkaninfo --summary 2>/dev/null | grep -q "deviceName"; then
  log "Vulkan devices: $(vulkaninfo --summary 2>/dev/null | grep deviceName | sed 's/.*= //' | paste -sd ', ')"
else
  die "no Vulkan device found (vulkaninfo --summary)"
fi
log "done. Test with: $VENV/bin/python -m pytest"

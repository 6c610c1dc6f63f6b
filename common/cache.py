"""Where the project keeps what it builds on a machine: kernels, shaders, SDFs, native libraries."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """Project cache (kernels, shaders, SDFs, native builds): $GP2E_CACHE_DIR or ~/.cache/gp2e."""
    configured = os.environ.get("GP2E_CACHE_DIR")
    if configured:
        return Path(configured).expanduser().resolve()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gp2e"

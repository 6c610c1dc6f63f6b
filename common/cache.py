"""Where the project keeps what it builds on a machine (kernels, shaders, SDFs, native libraries), and
the one way it runs a compiler for them."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def cache_root() -> Path:
    """Project cache (kernels, shaders, SDFs, native builds): $GP2E_CACHE_DIR or ~/.cache/gp2e."""
    configured = os.environ.get("GP2E_CACHE_DIR")
    if configured:
        return Path(configured).expanduser().resolve()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gp2e"


def run_build_step(cmd: list[str], error: type[Exception]) -> None:
    """Run one compiler or linker command of a native build; ``error`` with its output's tail if it fails."""
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise error(f"{Path(cmd[0]).name} failed:\n{(result.stderr or result.stdout)[-4000:]}")

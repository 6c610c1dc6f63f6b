"""What ``/proc/cpuinfo`` says about this machine's CPU: native builds key on its feature flags, and
benchmarks name the CPU they ran on."""

from __future__ import annotations

import platform
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")


def cpuinfo_field(name: str, cpuinfo: Path = CPUINFO) -> str:
    """The first processor's value of ``name`` (e.g. "flags", "model name"); '' where there is none."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == name:
            return value.strip()
    return ""


def cpu_name() -> str:
    return cpuinfo_field("model name") or platform.processor() or "unknown CPU"

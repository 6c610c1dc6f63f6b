"""Compiler flags for the CPU path's Warp kernel modules, chosen per CPU, bit for bit the portable build.

The portable flags build for baseline x86-64 (SSE2). Where the CPU has the x86-64-v3 set (AVX2, FMA,
BMI, ...), the kernels build for it, with three guards that keep every result the portable build's:
``-ffp-contract=off`` (no fused multiply-add: FMA rounds once where the portable code rounds twice,
and Fill's particles drifted 0.34 mm in 5 steps with it), and no errno or trap semantics (they only
let ``sqrtf`` become one instruction). Raised inline limits let GCC inline Warp's small helpers
(``_svd``, ``dense_volume_sample``, ``transform_point``) into the large always-inline kernel bodies,
where its defaults stop. ``-march=native`` is not used: on AVX-512 CPUs it made g2p 1.5x slower.

``GP2E_CPU_KERNELS`` overrides the choice: ``portable`` (the benchmark's and the exactness test's
reference) or ``x86-64-v3``; ``auto`` or unset chooses by the CPU.
"""

from __future__ import annotations

import os
from pathlib import Path

from common.cpu_info import CPUINFO, cpuinfo_field
from common.envs.errors import EnvError

PORTABLE_FLAGS = ("-O3", "-DNDEBUG", "-DWP_CPU", "-DWP_DISABLE_CUDA=1", "-fPIC", "--std=c++14")
X86_64_V3_FEATURES = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"})
"""/proc/cpuinfo names of what -march=x86-64-v3 may use (abm is how Linux names LZCNT)."""
X86_64_V3_FLAGS = PORTABLE_FLAGS + (
    "-march=x86-64-v3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
    "--param", "max-inline-insns-single=4000", "--param", "max-inline-insns-auto=400",
    "--param", "large-function-growth=10000", "--param", "inline-unit-growth=10000",
    "--param", "large-stack-frame-growth=10000",
)
BUILDS = {"portable": PORTABLE_FLAGS, "x86-64-v3": X86_64_V3_FLAGS}
BUILD_VARIABLE = "GP2E_CPU_KERNELS"


def cpu_features(cpuinfo: Path = CPUINFO) -> frozenset[str]:
    """The first processor's feature flags, or none where the file is missing (then: portable)."""
    return frozenset(cpuinfo_field("flags", cpuinfo).split())


def choose_build(features: frozenset[str], requested: str | None = None) -> str:
    """The build for a CPU with ``features``: ``requested`` (one of BUILDS, or ``auto``/None)."""
    if requested in (None, "", "auto"):
        return "x86-64-v3" if X86_64_V3_FEATURES <= features else "portable"
    if requested not in BUILDS:
        raise EnvError(f"{BUILD_VARIABLE}={requested!r} is not a kernel build; use one of: auto, "
                       f"{', '.join(BUILDS)}")
    if requested == "x86-64-v3" and not X86_64_V3_FEATURES <= features:
        missing = ", ".join(sorted(X86_64_V3_FEATURES - features))
        raise EnvError(f"{BUILD_VARIABLE}=x86-64-v3 but this CPU lacks {missing}; unset it or use portable")
    return requested


def kernel_build() -> str:
    """The build this process's kernels use (the CPU's, unless ``GP2E_CPU_KERNELS`` says otherwise)."""
    return choose_build(cpu_features(), os.environ.get(BUILD_VARIABLE))


def kernel_compile_flags() -> tuple[str, ...]:
    return BUILDS[kernel_build()]

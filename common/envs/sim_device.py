"""Which simulator a process runs the soft-body tasks on: the CUDA path or this project's CPU path.

The choice is made once per process (``activate``), since Warp and ManiSkill2's modules are shared.
"""

from __future__ import annotations

import ctypes

from common.envs import cpu_path, gpu_path
from common.envs.cpu_path import CpuPathError
from common.envs.sdf_cache import redirect_sdf_cache


def cuda_available() -> bool:
    """True when a CUDA driver with at least one device is present (torch may be a CPU build)."""
    try:
        import torch

        if torch.cuda.is_available():
            return True
    except ImportError:
        pass
    try:
        libcuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return False
    count = ctypes.c_int(0)
    if libcuda.cuInit(0) != 0 or libcuda.cuDeviceGetCount(ctypes.byref(count)) != 0:
        return False
    return count.value > 0


def resolve_sim_device(sim_device: str) -> str:
    """Map ``cuda`` | ``cpu`` | ``auto`` to the device the simulator will use."""
    if sim_device not in ("cuda", "cpu", "auto"):
        raise ValueError(f"sim_device must be 'cuda', 'cpu' or 'auto', got {sim_device!r}")
    if sim_device == "auto":
        return "cuda" if cuda_available() else "cpu"
    if sim_device == "cuda" and not cuda_available():
        raise CpuPathError("sim_device='cuda' was asked for but this machine has no CUDA GPU; "
                           "use sim_device='cpu' (or 'auto')")
    return sim_device


_active_device: str | None = None


def active_device() -> str | None:
    return _active_device


def activate(sim_device: str) -> str:
    """Prepare this process for soft-body envs on ``sim_device``; returns the resolved device.

    The choice is per process: Warp and ManiSkill2's modules are shared, so a second call asking for
    another device is refused rather than silently mixing GPU and CPU simulators.
    """
    global _active_device
    device = resolve_sim_device(sim_device)
    if _active_device is not None:
        if _active_device != device:
            raise CpuPathError(f"this process already simulates on {_active_device}; "
                               f"start another process for sim_device={device!r}")
        return device
    redirect_sdf_cache()
    if device == "cpu":
        cpu_path.activate_cpu()
    else:
        gpu_path.activate_cuda()
    _active_device = device
    return device

"""ReLU(LayerNorm(x)) for bf16 on a CPU as one native kernel each way (``native/layer_norm_relu.c``).

Why not PyTorch's two ops: its CPU LayerNorm backward sums the weight and bias gradients of bf16 inputs
in bf16, so at a training batch's 76,800 rows (64 clouds of 1,200 points) they come out 15-30 % off
fp32 (measured in docs/results.md); and LayerNorm and ReLU each read and write activations far larger
than the caches, twice forward and twice backward. The kernel sums those gradients in fp32, reads each
row once per pass, and recomputes the ReLU mask from x in the backward instead of reading the output.

The library is compiled with gcc for this machine's CPU (``-march=native``) into the project cache on
first use (``python -m common.envs.prepare`` builds it ahead), keyed by the source, the flags and the
CPU's feature flags, so machines sharing a home directory each get their own. Without gcc, off x86-64,
or when the build fails, ``fused_layer_norm_relu_applies`` is False and PyTorch's ops run, after one
warning. The kernel's OpenMP threads are PyTorch's own (it links the libgomp PyTorch has loaded), so
``torch.set_num_threads`` applies to it too.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import tempfile
from pathlib import Path

import torch

from common.cache import cache_root, run_build_step
from common.cpu_info import cpuinfo_field

logger = logging.getLogger(__name__)

SOURCE = Path(__file__).parent / "native" / "layer_norm_relu.c"
COMPILE_FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fopenmp", "-shared", "-fPIC")
_POINTER, _SIZE, _FLOAT, _INT = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float, ctypes.c_int


class LayerNormReLUBuildError(RuntimeError):
    """The native kernel could not be compiled or loaded; the message says why."""


def cpu_feature_flags() -> str:
    """The CPU's feature flags from /proc/cpuinfo ('' where there is none): what -march=native sees."""
    return cpuinfo_field("flags")


def library_path() -> Path:
    """Where this machine's build lives in the project cache."""
    key = hashlib.sha256(
        SOURCE.read_bytes() + " ".join(COMPILE_FLAGS).encode() + cpu_feature_flags().encode()
    ).hexdigest()[:16]
    return cache_root() / "kernels" / f"layer_norm_relu-{key}.so"


def build_library(force: bool = False) -> Path:
    """Compile the kernel into the cache unless this machine's build is there; returns its path."""
    target = library_path()
    if target.is_file() and not force:
        return target
    if platform.machine() not in ("x86_64", "AMD64"):
        raise LayerNormReLUBuildError(f"the kernel is built for x86-64 only, not {platform.machine()}")
    if shutil.which("gcc") is None:
        raise LayerNormReLUBuildError("gcc is missing; run bash deploy/setup.sh (installs build-essential)")
    target.parent.mkdir(parents=True, exist_ok=True)
    descriptor, staging = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(descriptor)
    try:
        run_build_step(["gcc", *COMPILE_FLAGS, "-o", staging, str(SOURCE)], LayerNormReLUBuildError)
        os.replace(staging, target)  # concurrent builders write identical files; the last rename wins
    finally:
        Path(staging).unlink(missing_ok=True)
    return target


def load_library(path: Path) -> ctypes.CDLL:
    library = ctypes.CDLL(str(path))
    library.layer_norm_relu_forward.argtypes = [*[_POINTER] * 3, _SIZE, _SIZE, _FLOAT, *[_POINTER] * 3, _INT]
    library.layer_norm_relu_backward.argtypes = [*[_POINTER] * 6, _SIZE, _SIZE, *[_POINTER] * 3, _INT]
    for function in (library.layer_norm_relu_forward, library.layer_norm_relu_backward):
        function.restype = ctypes.c_int
    return library


@functools.cache
def native_library() -> ctypes.CDLL | None:
    """This machine's kernel, built on first use; None (after one warning) where it cannot be."""
    try:
        return load_library(build_library())
    except (LayerNormReLUBuildError, OSError) as error:
        logger.warning("fused LayerNorm+ReLU kernel unavailable, using PyTorch's ops (bf16 LayerNorm "
                       "weight and bias gradients are then summed in bf16): %s", error)
        return None


def fused_layer_norm_relu_applies(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> bool:
    """Whether ``LayerNormReLU`` takes this input: bf16 on a CPU, fp32 affine parameters, kernel built."""
    return (x.device.type == "cpu" and x.dtype == torch.bfloat16 and weight.dtype == torch.float32
            and bias.dtype == torch.float32 and native_library() is not None)


def _check(status: int) -> None:
    if status != 0:
        raise MemoryError("the LayerNorm+ReLU kernel could not allocate its scratch buffers")


class LayerNormReLU(torch.autograd.Function):
    """relu(layer_norm(x, weight, bias, eps)) over the last axis; x bf16 on a CPU, weight and bias fp32."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float) -> torch.Tensor:
        library = native_library()
        x = x.contiguous()
        channels = x.shape[-1]
        rows = x.numel() // channels
        weight, bias = weight.detach().contiguous(), bias.detach().contiguous()
        out = torch.empty_like(x)
        mean = torch.empty(rows, dtype=torch.float32)
        rstd = torch.empty(rows, dtype=torch.float32)
        _check(library.layer_norm_relu_forward(
            x.data_ptr(), weight.data_ptr(), bias.data_ptr(), rows, channels, eps,
            out.data_ptr(), mean.data_ptr(), rstd.data_ptr(), torch.get_num_threads(),
        ))
        ctx.save_for_backward(x, weight, bias, mean, rstd)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        x, weight, bias, mean, rstd = ctx.saved_tensors
        library = native_library()
        grad_out = grad_out.to(torch.bfloat16).contiguous()
        channels = x.shape[-1]
        rows = x.numel() // channels
        grad_x = torch.empty_like(x)
        grad_weight, grad_bias = torch.empty_like(weight), torch.empty_like(bias)
        _check(library.layer_norm_relu_backward(
            grad_out.data_ptr(), x.data_ptr(), mean.data_ptr(), rstd.data_ptr(), weight.data_ptr(),
            bias.data_ptr(), rows, channels, grad_x.data_ptr(), grad_weight.data_ptr(), grad_bias.data_ptr(),
            torch.get_num_threads(),
        ))
        return grad_x, grad_weight, grad_bias, None

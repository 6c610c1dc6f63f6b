"""bf16 LayerNorm + ReLU on a CPU: the fused kernel (``common.policy.layer_norm_relu``) against PyTorch's
two ops, side by side in one run, forward and backward, and how far each one's gradients are from fp32.

Each repeat times both, alternately, on the same tensors (one pointwise block's activations: by default
P4's at batch 64 and 1,200 points, 76,800 rows x 512 channels); the fastest repeat counts, the median is
printed beside it (other jobs share this machine). The backward includes ReLU's. The errors are
relative norms against PyTorch's fp32 ops on the same bf16-valued numbers. Targets: the kernel faster
both ways, its weight and bias gradients within 1 % of fp32's. This is a benchmark: it prints PASS
or MISS, it does not fail.

    python -m benchmarks.layer_norm_relu [--rows 76800] [--channels 512] [--threads 2] [--repeats 10]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from common.policy.layer_norm_relu import LayerNormReLU, native_library
from common.policy.pointnet import LAYER_NORM_EPS
from learner.trainer import keep_host_memory

GRADIENT_ERROR_TARGET = 1e-2


def pytorch_ops(x, weight, bias):
    return F.relu(F.layer_norm(x, x.shape[-1:], weight, bias, LAYER_NORM_EPS))


def fused_kernel(x, weight, bias):
    return LayerNormReLU.apply(x, weight, bias, LAYER_NORM_EPS)


def timed_step(function, x, weight, bias, grad):
    """Forward and backward seconds, and the gradients of x, weight and bias."""
    x = x.detach().requires_grad_()
    weight, bias = weight.detach().requires_grad_(), bias.detach().requires_grad_()
    start = time.perf_counter()
    out = function(x, weight, bias)
    forward_done = time.perf_counter()
    out.backward(grad)
    backward_done = time.perf_counter()
    return forward_done - start, backward_done - forward_done, (x.grad, weight.grad, bias.grad)


def relative_error(value: torch.Tensor, reference: torch.Tensor) -> float:
    return ((value.float() - reference.float()).norm() / reference.float().norm()).item()


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.layer_norm_relu",
                                     description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("--rows", type=int, default=76_800, help="points x clouds; default %(default)s")
    parser.add_argument("--channels", type=int, default=512, help="channels; default %(default)s")
    parser.add_argument("--threads", type=int, default=2, help="torch threads; default %(default)s")
    parser.add_argument("--repeats", type=int, default=10, help="timed repeats of each; default %(default)s")
    args = parser.parse_args()
    if native_library() is None:
        raise SystemExit("the fused kernel is unavailable here (see the warning above); nothing to compare")
    torch.set_num_threads(args.threads)
    keep_host_memory()  # as the trainer does: no page faults on every fresh activation
    generator = torch.Generator().manual_seed(0)
    x = (torch.randn(args.rows, args.channels, generator=generator) + 0.3).bfloat16()
    weight = torch.rand(args.channels, generator=generator) + 0.5
    bias = torch.randn(args.channels, generator=generator) * 0.1
    grad = torch.randn(args.rows, args.channels, generator=generator).bfloat16()

    _, _, reference = timed_step(pytorch_ops, x.float(), weight, bias, grad.float())
    functions = {"PyTorch's ops": pytorch_ops, "fused kernel": fused_kernel}
    times = {name: {"forward": [], "backward": []} for name in functions}
    last_grads = {}
    for repeat in range(args.repeats + 1):
        for name, function in functions.items():
            forward, backward, last_grads[name] = timed_step(function, x, weight, bias, grad)
            if repeat:  # the first is a warm-up
                times[name]["forward"].append(forward)
                times[name]["backward"].append(backward)
    errors = {name: [relative_error(g, r) for g, r in zip(grads, reference, strict=True)]
              for name, grads in last_grads.items()}

    print(f"bf16 LayerNorm + ReLU, {args.rows} x {args.channels}, {args.threads} threads, "
          f"{args.repeats} repeats, torch {torch.__version__}")
    print(f"{'':14s} {'forward ms':>11s} {'median':>7s} {'backward ms':>12s} {'median':>7s}   "
          "gradient error vs fp32: x, weight, bias")
    for name, kinds in times.items():
        forward, backward = (1e3 * min(kinds[k]) for k in ("forward", "backward"))
        medians = (1e3 * statistics.median(kinds[k]) for k in ("forward", "backward"))
        dx, dweight, dbias = errors[name]
        print(f"{name:14s} {forward:11.1f} {next(medians):7.1f} {backward:12.1f} {next(medians):7.1f}   "
              f"{dx:.4f}, {dweight:.4f}, {dbias:.4f}")
    ops, kernel = times["PyTorch's ops"], times["fused kernel"]
    for kind in ("forward", "backward"):
        speedup = min(ops[kind]) / min(kernel[kind])
        print(f"{kind}: PyTorch's ops / fused kernel = {speedup:.2f}x  target > 1x: {verdict(speedup > 1)}")
    worst = max(errors["fused kernel"][1:])
    print(f"fused kernel's weight and bias gradients vs fp32: {worst:.5f}  "
          f"target <= {GRADIENT_ERROR_TARGET}: {verdict(worst <= GRADIENT_ERROR_TARGET)}")


def verdict(passed: bool) -> str:
    return "PASS" if passed else "MISS"


if __name__ == "__main__":
    main()

"""Throughput of one BC training step (forward, MSE, backward, Adam) for PointNet and GP2E.

For each backbone and precision (fp32, and bf16 autocast where the hardware has bf16 matrix units):
samples/s at N points (batch 256 unless it does not fit; the batch used is printed), the analytic FLOPs
of the step, and the achieved FLOP/s as a fraction of large fp32 and bf16 matmuls timed in the same run.
Targets (from the issues): GP2E >= 0.3 of the matmul peak of the precision it trains in, GP2E's bf16
step >= 2.5x faster than its fp32 step, and a GP2E step at most 3x a PointNet step (in the precision
training uses). This is a benchmark: it prints PASS or MISS, it does not fail.

FLOP counting: a multiply-add is 2 FLOPs. Forward = pointwise layers + LayerNorm (8 per element) + ReLU
(1) + max pooling (1) + Q/K/V projections + the Fourier bias columns (or the pairwise bias MLP) + QK^T
and AV at the widths the kernel really runs (after zero-padding) + softmax (5 per logit) + head. A step
is counted as the work it does: forward, backward = 2 x forward, and 12 FLOPs per parameter for Adam,
except for GP2E's attention with the Fourier bias or none: its backward recomputes only the rows that
hold a channel's max over points (three matmuls of value_dim x N x width per head and their softmax,
common.policy.gp2e.AttentionMaxOverPoints), not the N x N of the full backward.

Timing: each backbone runs ``--rounds`` times, alternating with the other, and the fastest of its timed
steps counts (the median is printed beside it): on a machine shared with other jobs the fastest step is
the best estimate of the step itself. ``cpu s`` is the process CPU time of that step; with one thread it
is the steadiest number on a busy machine.

Memory: on CPU each backbone runs in its own process and reports that process's peak resident set
(getrusage ru_maxrss) and its rise during the timed steps (activations, gradients, optimizer state);
on CUDA it reports torch.cuda.max_memory_allocated.

    python -m benchmarks.train_step                                  # N = 1200, batch 256
    python -m benchmarks.train_step --points 256 --batch 64 --threads 2  # the canary's settings
    python -m benchmarks.train_step --quick                          # small smoke run
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.data.source import InMemoryBatchSource
from common.policy import GP2EConfig, PolicyConfig
from common.policy.gp2e import FUSED_CHANNELS, P2_CHANNELS, P3_CHANNELS, P4_CHANNELS
from common.policy.layer_norm_relu import native_library
from common.policy.pointnet import POINT_CHANNELS
from learner.trainer import Trainer, TrainerConfig, bf16_is_fast

REPO = Path(__file__).resolve().parents[1]
STATE_DIM, ACTION_DIM = 25, 8
LAYER_NORM_FLOPS, SOFTMAX_FLOPS, ADAM_FLOPS = 8, 5, 12
GP2E_TARGET_OF_PEAK, STEP_RATIO_TARGET, BF16_SPEEDUP_TARGET = 0.3, 3.0, 2.5
PRECISIONS = ("fp32", "bf16")
SLOW_BF16_MATMUL_SIZE = 512


def forward_flops(config: PolicyConfig, points: int, state_dim: int, action_dim: int) -> dict[str, float]:
    """Analytic forward FLOPs per sample, by component."""
    n = points
    widths = [POINT_CHANNELS, P2_CHANNELS, P3_CHANNELS, P4_CHANNELS]
    flops = {
        "pointwise layers": 2.0 * n * sum(a * b for a, b in zip(widths[:-1], widths[1:], strict=True)),
        "layernorm+relu": (LAYER_NORM_FLOPS + 1.0) * n * sum(widths[1:]),
        "max pool": float(n * P4_CHANNELS),
    }
    feature = P4_CHANNELS
    if config.backbone == "gp2e":
        g = config.gp2e
        fused = FUSED_CHANNELS[g.fusion]
        heads, value_head = g.num_heads, g.value_dim // g.num_heads
        kernel_width = max(query_head_width(g), value_head)  # the kernel runs q, k, v at one width
        flops["q/k/v projections"] = (
            2.0 * n * (fused * g.key_dim + P4_CHANNELS * g.key_dim + fused * g.value_dim)
        )
        if g.position_bias == "fourier":
            flops["position bias"] = n * (
                2.0 * 3 * g.fourier_frequencies
                + 2 * g.fourier_frequencies
                + 8 * heads * g.fourier_frequencies
            )
        elif g.position_bias == "mlp":
            flops["position bias"] = 4.0 * n * 3 * g.mlp_hidden + n * n * g.mlp_hidden * (3 + 2 * heads)
        flops["attention QK^T"] = 2.0 * heads * n * n * kernel_width
        flops["attention AV"] = 2.0 * heads * n * n * kernel_width
        flops["softmax"] = float(SOFTMAX_FLOPS * heads * n * n)
        flops["max pool"] += n * g.value_dim
        feature += g.value_dim
    head_widths = [feature + state_dim, *config.head_hidden, action_dim]
    flops["head"] = 2.0 * sum(a * b for a, b in zip(head_widths[:-1], head_widths[1:], strict=True))
    return flops


ATTENTION_PARTS = ("attention QK^T", "attention AV", "softmax")


def query_head_width(g: GP2EConfig) -> int:
    """Columns of a head's queries and keys: d_k, plus the Fourier bias's 2M."""
    return g.key_dim // g.num_heads + (2 * g.fourier_frequencies if g.position_bias == "fourier" else 0)


def sample_step_flops(config: PolicyConfig, forward: dict[str, float], points: int) -> float:
    """Forward and backward FLOPs per sample; the backward of GP2E's attention as it really runs."""
    if config.backbone != "gp2e" or config.gp2e.position_bias == "mlp":
        return 3 * sum(forward.values())
    g = config.gp2e
    attention = sum(forward[part] for part in ATTENTION_PARTS)
    rows = g.value_dim  # one row per channel, over all heads
    attention_backward = rows * points * (3 * 2.0 * query_head_width(g) + SOFTMAX_FLOPS)
    return 3 * (sum(forward.values()) - attention) + attention + attention_backward


def matmul_peak(size: int, repeats: int, device: torch.device, dtype: torch.dtype) -> float:
    """Best FLOP/s of a size x size x size matmul in ``dtype``."""
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    best = math.inf
    for _ in range(repeats + 1):
        synchronize(device)
        start = time.perf_counter()
        a @ b
        synchronize(device)
        best = min(best, time.perf_counter() - start)
    return 2.0 * size**3 / best


def matmul_sizes(size: int, device: torch.device) -> dict[str, int]:
    """Matmul sizes for the peaks: without bf16 matrix units (an AVX2-only CPU) a bf16 matmul runs at
    well under 1 GFLOP/s, so a 4096^3 one would take minutes; a small one shows the same peak."""
    return {"fp32": size, "bf16": size if bf16_is_fast(device) else min(size, SLOW_BF16_MATMUL_SIZE)}


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def max_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def run_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Time ``spec['repeats']`` training steps of one backbone on a fixed synthetic batch."""
    device = torch.device(spec["device"])
    if spec["threads"]:
        torch.set_num_threads(spec["threads"])
    policy_config = PolicyConfig(backbone=spec["backbone"], gp2e=GP2EConfig(**spec["gp2e"]))
    batch_size, points = spec["batch"], spec["points"]
    rng = np.random.default_rng(0)
    arrays = {
        "xyz": rng.normal(scale=0.3, size=(batch_size, points, 3)).astype(np.float32),
        "rgb": rng.random((batch_size, points, 3), dtype=np.float32),
        "state": rng.normal(size=(batch_size, STATE_DIM)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(batch_size, ACTION_DIM)).astype(np.float32),
    }
    source = InMemoryBatchSource(arrays, np.arange(batch_size), val_fraction=0.0)
    config = TrainerConfig(
        batch_size=batch_size,
        amp=spec["precision"] == "bf16",
        compile=spec["compile"],
        keep_host_memory=spec["keep_host_memory"],
    )
    trainer = Trainer(config, policy_config, source, device)
    batch = trainer.to_device(source.train_batch(batch_size, 0))
    peaks = {name: matmul_peak(spec["matmul_sizes"][name], 2, device, dtype)
             for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16))}
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    rss_before = max_rss_bytes()
    wall, cpu = [], []
    for index in range(spec["warmup"] + spec["repeats"]):
        synchronize(device)
        start, start_cpu = time.perf_counter(), time.process_time()
        trainer.update(batch)
        synchronize(device)
        if index >= spec["warmup"]:
            wall.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
    if device.type == "cuda":
        memory = {"peak_bytes": torch.cuda.max_memory_allocated(device), "kind": "cuda max_memory_allocated"}
    else:
        memory = {"peak_bytes": max_rss_bytes(), "rise_bytes": max_rss_bytes() - rss_before, "kind": "maxrss"}
    parameters = sum(p.numel() for p in trainer.policy.parameters())
    return {
        "step_seconds": min(wall),
        "median_step_seconds": statistics.median(wall),
        "cpu_seconds": min(cpu),
        "matmul_peaks": peaks,
        "parameters": parameters,
        **memory,
    }


def measure(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one backbone in a child process (its own memory peak); halve the batch until it fits."""
    while True:
        child = subprocess.run(
            [sys.executable, "-m", "benchmarks.train_step", "--worker", json.dumps(spec)],
            capture_output=True, text=True, cwd=REPO,  # this checkout's code, not an installed copy's
        )
        if child.returncode == 0:
            return {**spec, **json.loads(child.stdout.strip().splitlines()[-1])}
        if spec["batch"] == 1:
            raise RuntimeError(f"{spec['backbone']} does not run even at batch 1:\n{child.stderr[-2000:]}")
        reason = (child.stderr.strip().splitlines() or [f"exit status {child.returncode}"])[-1]
        print(f"{spec['backbone']}: batch {spec['batch']} failed ({reason}); halving")
        spec = {**spec, "batch": spec["batch"] // 2}


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="batch 32, small matmul, few steps")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--points", type=int, default=1200)
    parser.add_argument("--repeats", type=int, default=3, help="timed steps per run (the fastest counts)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument(
        "--rounds",
        type=int,
        default=2,
        help="alternating runs per backbone (the fastest counts; noisy neighbours)",
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--precision", choices=["auto", "fp32", "bf16", "both"], default="auto",
                        help="training precision(s) to time; auto: both where bf16 is fast here, else fp32")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast only (--precision bf16)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the forward (GPU)")
    parser.add_argument(
        "--gp2e", default="{}", help="GP2EConfig overrides as JSON, e.g. '{\"value_dim\": 128}'"
    )
    parser.add_argument(
        "--no-keep-host-memory", action="store_true", help="leave glibc's mmap-per-large-tensor default"
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(run_worker(json.loads(args.worker))))
        return

    device = torch.device(args.device)
    precision = "bf16" if args.amp else args.precision
    if precision == "auto":
        precision = "both" if bf16_is_fast(device) else "fp32"
    precisions = PRECISIONS if precision == "both" else (precision,)
    base = {
        "device": args.device,
        "batch": 32 if args.quick else args.batch,
        "points": args.points,
        "warmup": 1,
        "repeats": 2 if args.quick else args.repeats,
        "matmul_sizes": matmul_sizes(1024 if args.quick else 4096, device),
        "compile": args.compile,
        "keep_host_memory": not args.no_keep_host_memory,
        "threads": args.threads,
        "gp2e": json.loads(args.gp2e),
    }
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    rounds = 1 if args.quick else args.rounds
    kinds = [(name, p) for p in precisions for name in ("pointnet", "gp2e")]
    runs = [measure({**base, "backbone": name, "precision": p}) for _ in range(rounds) for name, p in kinds]
    peaks = {p: max(r["matmul_peaks"][p] for r in runs) for p in PRECISIONS}
    results = {
        (name, p): min((r for r in runs if (r["backbone"], r["precision"]) == (name, p)),
                       key=lambda r: r["step_seconds"])
        for name, p in kinds
    }

    threads = args.threads or torch.get_num_threads()
    print(f"device {args.device}, {threads} threads, torch {torch.__version__}, N = {args.points}")
    print(f"load average before the run (other processes compete for the cores): {load}")
    if args.device == "cpu":
        kernel = "the fused CPU kernel" if native_library() is not None else "PyTorch's ops (no kernel)"
        print(f"LayerNorm + ReLU in bf16: {kernel} (common.policy.layer_norm_relu); in fp32: PyTorch's ops")
    sizes = base["matmul_sizes"]
    print(f"matmul peaks (best over all runs): fp32 {peaks['fp32'] / 1e9:.1f} at {sizes['fp32']}^3, "
          f"bf16 {peaks['bf16'] / 1e9:.1f} GFLOP/s at {sizes['bf16']}^3 "
          f"(bf16 / fp32 = {peaks['bf16'] / peaks['fp32']:.2f}x)")
    print(
        f"{'backbone':<9} {'prec':>4} {'batch':>5} {'step ms':>9} {'samples/s':>10} {'GFLOP/step':>11} "
        f"{'GFLOP/s':>8} {'of fp32':>8} {'of bf16':>8} {'median ms':>9} {'cpu s':>6} {'peak mem':>9} "
        f"{'step rise':>9}"
    )
    for r in results.values():
        config = PolicyConfig(backbone=r["backbone"], gp2e=GP2EConfig(**r["gp2e"]))
        forward = forward_flops(config, r["points"], STATE_DIM, ACTION_DIM)
        r["step_flops"] = r["batch"] * sample_step_flops(config, forward, r["points"]) \
            + ADAM_FLOPS * r["parameters"]
        r["achieved"] = r["step_flops"] / r["step_seconds"]
        rise = f"{r['rise_bytes'] / 2**30:.2f} GiB" if "rise_bytes" in r else "-"
        print(
            f"{r['backbone']:<9} {r['precision']:>4} {r['batch']:>5} {1e3 * r['step_seconds']:>9.1f} "
            f"{r['batch'] / r['step_seconds']:>10.1f} {r['step_flops'] / 1e9:>11.1f} "
            f"{r['achieved'] / 1e9:>8.1f} {r['achieved'] / peaks['fp32']:>8.2f} "
            f"{r['achieved'] / peaks['bf16']:>8.2f} {1e3 * r['median_step_seconds']:>9.1f} "
            f"{r['cpu_seconds']:>6.2f} {r['peak_bytes'] / 2**30:>5.2f} GiB {rise:>9}"
        )
        shares = ", ".join(f"{k} {v / sum(forward.values()):.0%}" for k, v in forward.items())
        print(f"    forward FLOPs: {shares}")
    print(f"memory: {next(iter(results.values()))['kind']}")

    trained = precisions[-1]  # the precision training runs in here: bf16 where it was timed
    pointnet, gp2e = results[("pointnet", trained)], results[("gp2e", trained)]
    ratio = per_sample(gp2e) / per_sample(pointnet)
    of_peak = gp2e["achieved"] / peaks[trained]
    same_batch = "" if gp2e["batch"] == pointnet["batch"] else " (per sample, batches differ)"
    print(
        f"GP2E / PointNet step time, {trained}{same_batch}: {ratio:.2f}x  target <= {STEP_RATIO_TARGET}x: "
        f"{verdict(ratio <= STEP_RATIO_TARGET)}"
    )
    print(
        f"GP2E achieved / {trained} matmul peak: {of_peak:.2f}  target >= {GP2E_TARGET_OF_PEAK}: "
        f"{verdict(of_peak >= GP2E_TARGET_OF_PEAK)}"
    )
    if len(precisions) == 2:
        for name in ("pointnet", "gp2e"):
            speedup = per_sample(results[(name, "fp32")]) / per_sample(results[(name, "bf16")])
            target = f"  target >= {BF16_SPEEDUP_TARGET}x: {verdict(speedup >= BF16_SPEEDUP_TARGET)}" \
                if name == "gp2e" else ""
            print(f"{name} bf16 / fp32 speed-up: {speedup:.2f}x{target}")


def per_sample(result: dict[str, Any]) -> float:
    return result["step_seconds"] / result["batch"]


if __name__ == "__main__":
    main()

"""The MPM particle kernels (p2g and g2p) of each soft-body task against their serial scalar floor.

The floor is the work divided by what one core does with scalar float32 multiply-adds: particles x
substeps x (p2g + g2p flops per particle) / the scalar rate. The flops per particle are issue 40's count
of the two kernels' arithmetic (quadratic B-spline weights, the 27-cell stencil, the stress update and
its SVD in p2g; the gathered velocity and affine matrix in g2p). The scalar rate is measured here: a
small C++ loop of twelve independent multiply-add chains in registers, compiled with ``-O2 -fno-tree-
vectorize -ffp-contract=off`` (no SIMD, no FMA, as the kernels' arithmetic is), run on one core. Both
sides are timed in CPU time (the kernels in this thread's), so other jobs on the machine count little.
The kernels are timed in this process with every CPU-path speedup on, over the given steps after one
warm-up step. Target (issue 40): the two kernels within 1.3x of the floor. A benchmark: it prints, it
does not assert.

    python -m benchmarks.mpm_floor [--tasks Fill-v0 Hang-v0] [--steps 3]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.envs.factory import SOFT_BODY_TASKS
from common.envs.levels import synthetic_level_dir

P2G_FLOPS, G2P_FLOPS = 2450, 1150
"""Floating-point operations per particle and substep (issue 40's count)."""
TARGET_RATIO = 1.3
SCALAR_PROBE = r"""
#include <cstdio>
#include <ctime>
#define EACH(F) F(0) F(1) F(2) F(3) F(4) F(5) F(6) F(7) F(8) F(9) F(10) F(11)
#define START(k) float x##k = 1.f + k * 0.01f;
#define STEP(k) x##k = x##k * a + b;
#define SUM(k) + x##k
int main() {
    EACH(START)
    const float a = 0.999999f, b = 1e-7f;
    const long n = 100000000;
    std::clock_t start = std::clock();  // CPU time: other jobs on the machine do not count
    for (long i = 0; i < n; ++i) { EACH(STEP) }
    double seconds = double(std::clock() - start) / CLOCKS_PER_SEC;
    std::printf("%.6f %.9g\n", 24.0 * n / seconds, 0.f EACH(SUM));
}
"""


def scalar_rate() -> float:
    """FLOP/s of scalar float32 multiply-adds on one core (the best of three runs)."""
    with tempfile.TemporaryDirectory() as folder:
        source, binary = Path(folder) / "probe.cpp", Path(folder) / "probe"
        source.write_text(SCALAR_PROBE)
        subprocess.run(["g++", "-O2", "-fno-tree-vectorize", "-ffp-contract=off", "-o", str(binary),
                        str(source)], check=True)
        return max(float(subprocess.run([str(binary)], capture_output=True, text=True, check=True)
                         .stdout.split()[0]) for _ in range(3))


def kernel_seconds(task: str, steps: int, level_dir: str | None) -> tuple[float, float, int, int]:
    """(p2g, g2p) seconds per step, particles, substeps per step, with every speedup on."""
    from common.envs import EnvConfig, make_env

    env = make_env(EnvConfig(task=task, sim_device="cpu", n_points=256, level_dir=level_dir))
    simulator = sys.modules["warp_maniskill.mpm.mpm_simulator"]
    packed = simulator.wp.launch._launch._launch  # grid -> contacts -> packed launches
    inner = packed.__call__
    seconds = {"p2g": 0.0, "g2p": 0.0}
    counts = {"p2g": 0, "g2p": 0}

    def timed(kernel, *args, **kwargs):
        started = time.thread_time()  # the kernels run on this thread; waiting for a core does not count
        result = inner(kernel, *args, **kwargs)
        if kernel.key in seconds:
            seconds[kernel.key] += time.thread_time() - started
            counts[kernel.key] += 1
        return result

    contacts = simulator.wp.launch._launch
    contacts._launch = timed
    try:
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, np.float32)
        env.step(zero)
        seconds.update(p2g=0.0, g2p=0.0)
        counts.update(p2g=0, g2p=0)
        for _ in range(steps):
            env.step(zero)
        particles = int(env.unwrapped.mpm_model.struct.n_particles)
    finally:
        contacts._launch = packed
        env.close()
    return seconds["p2g"] / steps, seconds["g2p"] / steps, particles, counts["p2g"] // steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(SOFT_BODY_TASKS), choices=SOFT_BODY_TASKS)
    parser.add_argument("--steps", type=int, default=3, help="timed env steps per task (default 3)")
    args = parser.parse_args()
    rate = scalar_rate()
    print(f"scalar float32 multiply-add rate, one core: {rate / 1e9:.2f} GFLOP/s")
    print(f"\n{'task':<12} {'particles':>9} {'substeps':>8} {'p2g ms':>7} {'g2p ms':>7} {'floor ms':>8} "
          f"{'ratio':>6}")
    with tempfile.TemporaryDirectory() as levels:
        for task in args.tasks:
            level_dir = synthetic_level_dir(task, f"{levels}/{task}")
            p2g, g2p, particles, substeps = kernel_seconds(task, args.steps, level_dir)
            floor = particles * substeps * (P2G_FLOPS + G2P_FLOPS) / rate
            ratio = (p2g + g2p) / floor
            verdict = "PASS" if ratio <= TARGET_RATIO else "MISS"
            print(f"{task:<12} {particles:9d} {substeps:8d} {p2g * 1e3:7.1f} {g2p * 1e3:7.1f} "
                  f"{floor * 1e3:8.1f} {ratio:6.2f}  {verdict} (target <= {TARGET_RATIO})")


if __name__ == "__main__":
    main()

"""Seconds per env step for every task on this machine (CPU path), against the spec's reference figures.

Reference: shared/spec/maniskill2-cpu.md, measured on a 2-core CPU with zero actions after all fixes.
Target: no task slower than 1.2x its reference. This is a benchmark: it prints, it does not assert.

    .venv/bin/python benchmarks/env_step.py [--tasks Fill-v0 PickCube-v0] [--steps 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from common.envs import TASKS, EnvConfig, make_env
from common.envs.levels import write_synthetic_pinch_levels, write_synthetic_write_levels

REFERENCE_SECONDS = {"Excavate-v0": 5.4, "Fill-v0": 2.1, "Hang-v0": 2.4, "Pour-v0": 7.4, "Pinch-v0": 0.95,
                     "Write-v0": 6.2, "PickCube-v0": 0.09}
TARGET_RATIO = 1.2


def time_task(task: str, steps: int, level_dir: str | None) -> tuple[float, float]:
    """(make seconds, median seconds per step) with zero actions after one warm-up step."""
    started = time.perf_counter()
    env = make_env(EnvConfig(task=task, sim_device="cpu", level_dir=level_dir))
    make_seconds = time.perf_counter() - started
    try:
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, dtype=np.float32)
        env.step(zero)
        durations = []
        for _ in range(steps):
            started = time.perf_counter()
            env.step(zero)
            durations.append(time.perf_counter() - started)
    finally:
        env.close()
    return make_seconds, float(np.median(durations))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per soft-body task (canary: x10)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as levels:
        level_dirs = {}
        if "Pinch-v0" in args.tasks:
            level_dirs["Pinch-v0"] = str(write_synthetic_pinch_levels(f"{levels}/pinch", count=1))
        if "Write-v0" in args.tasks:
            level_dirs["Write-v0"] = str(write_synthetic_write_levels(f"{levels}/write", count=1))
        rows = []
        for task in args.tasks:
            steps = args.steps * 10 if task == "PickCube-v0" else args.steps
            make_seconds, step_seconds = time_task(task, steps, level_dirs.get(task))
            rows.append((task, make_seconds, step_seconds, step_seconds / REFERENCE_SECONDS[task]))
    header = f"{'task':<13} {'make s':>7} {'step s':>8} {'reference s':>12} {'ratio':>6}"
    print(f"\n{header}  target <= {TARGET_RATIO}")
    for task, make_seconds, step_seconds, ratio in rows:
        verdict = "PASS" if ratio <= TARGET_RATIO else "MISS"
        print(f"{task:<13} {make_seconds:7.1f} {step_seconds:8.3f} {REFERENCE_SECONDS[task]:12.2f} "
              f"{ratio:6.2f}  {verdict}")
    worst = max(rows, key=lambda row: row[3])
    print(f"worst ratio: {worst[3]:.2f} ({worst[0]}); Pinch/Write run on synthetic levels")


if __name__ == "__main__":
    main()

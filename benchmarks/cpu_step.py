"""Seconds per soft-body step on the CPU path, today's setup against each speedup added in turn, with
the physics checked bit for bit, side by side in one run.

Each configuration runs in its own process (a process builds and loads its kernels once) through
``python -m common.envs.physics_trace``: the same seeded reset and random actions, a digest of the whole
simulator state after every step. Configurations, each adding one piece to the one before:

    today      portable kernel build, MPM grid kernels over the reached cells (the setup before issue 40)
    +build     the kernel build chosen for this CPU (x86-64-v3 where it has AVX2 and FMA)
    +contacts  particle-shape contacts made only for the pairs that can touch
    +launch    kernel launches without Warp's Python cost
    +sync      body poses written into the MPM states in place (everything on: the default)
    -shadows   and no shadow in the pictures (env.render_shadows = false): the same physics, but the
               clouds' colours change, so it is an option, not the default

Rounds alternate the order of the configurations, and the fastest round of each counts (other jobs
share these machines). Printed per task and configuration: median wall and process CPU seconds per
step (the first step, which may compile kernels, left out), the ratio today / this, and whether every
step's digest equals today's (the physics; pictures are not in it). The last line per task checks the
target whole-step ratio with shadows, as today. This is a
benchmark: it prints, it does not assert (``tests/test_cpu_speedups.py`` checks the equality).

    python -m benchmarks.cpu_step [--tasks Fill-v0 Hang-v0] [--steps 6] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile

import numpy as np

from common.envs.cpu_path import SPEEDUPS_OFF_VARIABLE
from common.envs.factory import SOFT_BODY_TASKS
from common.envs.kernel_flags import BUILD_VARIABLE, choose_build, cpu_features
from common.envs.levels import write_synthetic_pinch_levels, write_synthetic_write_levels

CONFIGURATIONS = {  # name: (kernel build, speedups off, shadows)
    "today": ("portable", "contacts,launch,sync", True),
    "+build": ("auto", "contacts,launch,sync", True),
    "+contacts": ("auto", "launch,sync", True),
    "+launch": ("auto", "sync", True),
    "+sync": ("auto", "", True),
    "-shadows": ("auto", "", False),
}
TARGETS = {"Fill-v0": 1.5, "Hang-v0": 1.7, "Excavate-v0": 1.5, "Pour-v0": 1.5}
"""Issue 40's whole-step targets (today / everything on); Pinch-v0 and Write-v0 have none."""
SYNTHETIC_LEVELS = {"Pinch-v0": write_synthetic_pinch_levels, "Write-v0": write_synthetic_write_levels}


def traced(task: str, configuration: str, steps: int, level_dir: str | None) -> dict:
    build, off, shadows = CONFIGURATIONS[configuration]
    command = [sys.executable, "-m", "common.envs.physics_trace", "--task", task, "--steps", str(steps)]
    if level_dir:
        command += ["--level-dir", level_dir]
    if not shadows:
        command.append("--no-shadows")
    variables = {**os.environ, BUILD_VARIABLE: build, SPEEDUPS_OFF_VARIABLE: off, "LP_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, env=variables)
    if result.returncode != 0:
        raise SystemExit(f"{task} {configuration} failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(SOFT_BODY_TASKS), choices=SOFT_BODY_TASKS)
    parser.add_argument("--steps", type=int, default=6,
                        help="env steps per run (100 MPM substeps each; default 6, the first not timed)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of every configuration (default 2)")
    args = parser.parse_args()
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; kernel build chosen here: "
          f"{choose_build(cpu_features())}")
    names = list(CONFIGURATIONS)
    with tempfile.TemporaryDirectory() as levels:
        for task in args.tasks:
            level_dir = str(SYNTHETIC_LEVELS[task](f"{levels}/{task}", count=1)) if task in SYNTHETIC_LEVELS \
                else None
            best: dict[str, tuple[float, float]] = {}
            digests: dict[str, list[str]] = {}
            for round_index in range(args.rounds):
                order = names if round_index % 2 == 0 else names[::-1]
                for name in order:
                    trace = traced(task, name, args.steps, level_dir)
                    timing = (float(np.median(trace["wall_seconds"][1:])),
                              float(np.median(trace["cpu_seconds"][1:])))
                    if name not in best or timing[0] < best[name][0]:
                        best[name] = timing
                    digests.setdefault(name, trace["digests"])
                    if trace["digests"] != digests[name]:
                        digests[name] = []  # a configuration that is not even repeatable
            print(f"\n{task} ({args.steps} steps, {args.rounds} rounds)")
            print(f"{'configuration':<13} {'wall s/step':>11} {'cpu s/step':>10} {'today/this':>10}  physics")
            for name in names:
                wall, cpu = best[name]
                same = "bit-identical" if digests[name] and digests[name] == digests["today"] else "DIFFERS"
                print(f"{name:<13} {wall:11.3f} {cpu:10.3f} {best['today'][0] / wall:10.2f}  {same}")
            if task in TARGETS:
                ratio = best["today"][0] / best["+sync"][0]
                exact = all(digests[name] == digests["today"] for name in names)  # shadows: not physics
                verdict = "PASS" if ratio >= TARGETS[task] and exact else "MISS"
                print(f"whole step {ratio:.2f}x faster, target >= {TARGETS[task]}x, bit-identical: {exact}  "
                      f"{verdict}; without shadows {best['today'][0] / best['-shadows'][0]:.2f}x")


if __name__ == "__main__":
    main()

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

Rounds alternate the order of the configurations, and the fastest round of each counts (other jobs share
these machines; on a busy machine the process CPU time, which counts the render thread too, is the
steadier of the two ratios, and the verdict takes the smaller). Printed per task and configuration:
median wall and process CPU seconds per step (the first step, which may compile kernels, left out), the
ratio today / this, and whether every step's digest equals today's (the physics; pictures are not in
it). The last line per task checks the target whole-step ratio with shadows, as today. Last, in this
process, the Python cost of one kernel launch (g2p over one particle, its native call subtracted)
through Warp's ``launch`` and through the CPU path's (``common/envs/fast_launch.py``). This is a
benchmark: it prints, it does not assert (``tests/test_cpu_speedups.py`` checks the equality).

    python -m benchmarks.cpu_step [--tasks Fill-v0 Hang-v0] [--steps 6] [--rounds 2]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from common.cpu_info import cpu_name
from common.envs.cpu_path import SPEEDUPS_OFF_VARIABLE
from common.envs.factory import SOFT_BODY_TASKS
from common.envs.kernel_flags import BUILD_VARIABLE, choose_build, cpu_features
from common.envs.levels import synthetic_level_dir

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


LAUNCH_TARGET_US = 5.0
"""Issue 40's target for the Python cost of a kernel launch."""


def launch_overhead(launches: int = 3000) -> dict[str, float]:
    """Microseconds of Python per launch of g2p over one particle, Warp's launch and ours, each less the
    bare native call with the same packed arguments."""
    from common.envs import EnvConfig, make_env

    env = make_env(EnvConfig(task="Fill-v0", sim_device="cpu", n_points=256))
    import warp  # ManiSkill2's bundled fork, importable once an env has loaded it

    try:
        env.reset(seed=0)
        env.step(np.zeros(env.action_space.shape, np.float32))  # g2p reads the grid bounds a step sets
        raw = env.unwrapped
        from mpm.mpm_integrator import g2p

        arguments = [raw.mpm_model.struct, raw.mpm_states[0].struct, raw.mpm_states[1].struct, 1e-4]
        ours = sys.modules["warp_maniskill.mpm.mpm_simulator"].wp.launch._launch._launch
        timings = {}
        for name, launch in (("warp.launch", warp.launch), ("fast_launch", ours)):
            for _ in range(100):
                launch(g2p, dim=1, inputs=arguments, device="cpu")
            started = time.perf_counter()
            for _ in range(launches):
                launch(g2p, dim=1, inputs=arguments, device="cpu")
            timings[name] = (time.perf_counter() - started) / launches * 1e6
        packed = [warp.types.launch_bounds_t(1), *(value._c_struct_ for value in arguments[:3]),
                  ctypes.c_float(1e-4)]
        started = time.perf_counter()
        for _ in range(launches):
            g2p.forward_cpu(*packed)
        native = (time.perf_counter() - started) / launches * 1e6
    finally:
        env.close()
    return {name: value - native for name, value in timings.items()}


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
            level_dir = synthetic_level_dir(task, f"{levels}/{task}")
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
            print(f"{'configuration':<13} {'wall s/step':>11} {'cpu s/step':>10} {'today/this wall':>15} "
                  f"{'cpu':>5}  physics")
            today_wall, today_cpu = best["today"]
            for name in names:
                wall, cpu = best[name]
                same = "bit-identical" if digests[name] and digests[name] == digests["today"] else "DIFFERS"
                print(f"{name:<13} {wall:11.3f} {cpu:10.3f} {today_wall / wall:15.2f} "
                      f"{today_cpu / cpu:5.2f}  {same}")
            if task in TARGETS:
                wall_ratio, cpu_ratio = today_wall / best["+sync"][0], today_cpu / best["+sync"][1]
                exact = all(digests[name] == digests["today"] for name in names)  # shadows: not physics
                verdict = "PASS" if min(wall_ratio, cpu_ratio) >= TARGETS[task] and exact else "MISS"
                print(f"whole step {wall_ratio:.2f}x faster in wall time, {cpu_ratio:.2f}x in CPU time, "
                      f"target >= {TARGETS[task]}x, bit-identical: {exact}  {verdict}; without shadows "
                      f"{today_wall / best['-shadows'][0]:.2f}x / {today_cpu / best['-shadows'][1]:.2f}x")
    overhead = launch_overhead()
    print("\nPython cost per kernel launch (native call subtracted): " +
          ", ".join(f"{name} {value:.1f} us" for name, value in overhead.items()) +
          f"; target <= {LAUNCH_TARGET_US} us  "
          f"{'PASS' if overhead['fast_launch'] <= LAUNCH_TARGET_US else 'MISS'}")


if __name__ == "__main__":
    main()

"""A soft-body task's SDF cache built in-process (the CPU path's way) against ManiSkill2's forking Pool(8).

ManiSkill2 builds a task's SDF cache the first time an env of the task is made on a machine, with a
``multiprocessing.Pool(8)`` that forks the process; forked from a Ray actor it hung, so the CPU and GPU
paths build it in-process (``common.envs.sdf_cache``). Each build here runs in a fresh plain process on an
empty cache folder, where forking is safe: the build time is env creation on the empty cache minus env
creation on the cache just built. The two ways alternate, ``--rounds`` times each, the fastest of each
counts (the machine is shared with other work), and their ratio is printed. It prints, it does not assert.

    python -m benchmarks.sdf_cache                       # Hang-v0, the largest cache, 2 rounds
    python -m benchmarks.sdf_cache --task Pour-v0 --rounds 1
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WAYS = ("in-process", "forked")


def build_seconds(task: str, way: str) -> float:
    """In this process: the SDF build's share of making ``task``'s env, built ``way``."""
    from mani_skill2.envs.mpm.base_env import MPMBaseEnv

    from common.envs import EnvConfig, make_env, sdf_cache, sim_device

    sim_device.activate("cpu")
    if way == "forked":
        MPMBaseEnv._setup_mpm_bodies = MPMBaseEnv._setup_mpm_bodies.__wrapped__
    with tempfile.TemporaryDirectory(prefix="sdf-bench-") as scratch:
        sdf_cache.sdf_cache_dir = lambda: Path(scratch)
        times = []
        for _ in range(2):
            started = time.perf_counter()
            make_env(EnvConfig(task=task, sim_device="cpu", n_points=64)).close()
            times.append(time.perf_counter() - started)
    return times[0] - times[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Hang-v0", help="a soft-body task (default Hang-v0)")
    parser.add_argument("--rounds", type=int, default=2, help="builds of each way (the fastest counts)")
    parser.add_argument("--way", choices=WAYS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.way:
        print(f"{build_seconds(args.task, args.way):.3f}", flush=True)
        return
    best = {way: float("inf") for way in WAYS}
    for index in range(args.rounds):
        for way in WAYS if index % 2 == 0 else WAYS[::-1]:
            result = subprocess.run([sys.executable, "-m", "benchmarks.sdf_cache", "--task", args.task,
                                     "--way", way], capture_output=True, text=True, check=True)
            seconds = float(result.stdout.strip().splitlines()[-1])
            print(f"round {index + 1}: {way} build {seconds:.1f} s", flush=True)
            best[way] = min(best[way], seconds)
    print(f"{args.task} SDF cache build, fastest of {args.rounds}: in-process {best['in-process']:.1f} s, "
          f"forked {best['forked']:.1f} s; in-process / forked = {best['in-process'] / best['forked']:.2f}")


if __name__ == "__main__":
    main()

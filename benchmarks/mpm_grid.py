"""Seconds per soft-body step with the MPM grid kernels launched over the cells the particles reach
(``common/envs/mpm_grid.py``) against the full grid, side by side in one process.

One env is made; each round plays the same seeded episode prefix with a fixed sequence of random
actions, trimmed then full, and the fastest round of each counts (other jobs share this machine).
Printed per mode: seconds per step, of which in the two grid kernels; the ratio full / trimmed; and
whether every observation, reward and particle state matched bit for bit. This is a benchmark: it
prints, it does not assert (``tests/test_mpm_grid.py`` checks the equality).

    python -m benchmarks.mpm_grid [--task Fill-v0] [--steps 10] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("LP_NUM_THREADS", "1")  # as in the env actors: one software-rendering thread each

from common.envs import EnvConfig, make_env  # noqa: E402
from common.envs.levels import write_synthetic_pinch_levels, write_synthetic_write_levels  # noqa: E402
from common.envs.mpm_grid import CLEAR_KERNEL, GRID_KERNELS  # noqa: E402

SEED = 5
SYNTHETIC_LEVELS = {"Pinch-v0": write_synthetic_pinch_levels, "Write-v0": write_synthetic_write_levels}


def play(env, launch, actions: np.ndarray) -> dict:
    """Seconds per step, grid-kernel seconds per step, and what the steps gave, from a seeded reset."""
    grid_seconds = 0.0
    inner = launch._launch

    def timed(kernel, *args, **kwargs):
        nonlocal grid_seconds
        started = time.perf_counter()
        result = inner(kernel, *args, **kwargs)
        if kernel.key in GRID_KERNELS or kernel.key == CLEAR_KERNEL:
            grid_seconds += time.perf_counter() - started
        return result

    launch._launch = timed
    try:
        env.reset(seed=SEED)
        frames = []
        started = time.perf_counter()
        for action in actions:
            obs, reward, *_ = env.step(action)
            frames.append((obs, reward, env.unwrapped.get_mpm_state()))
        seconds = time.perf_counter() - started
    finally:
        launch._launch = inner
    return {"step": seconds / len(actions), "grid": grid_seconds / len(actions), "frames": frames}


def same(first: list, second: list) -> bool:
    for (obs_a, reward_a, state_a), (obs_b, reward_b, state_b) in zip(first, second, strict=True):
        if reward_a != reward_b:
            return False
        for a, b in ((obs_a, obs_b), (state_a, state_b)):
            if a.keys() != b.keys() or any(not np.array_equal(a[key], b[key]) for key in a):
                return False
    return True


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Fill-v0", help="a soft-body task (default Fill-v0)")
    parser.add_argument("--steps", type=int, default=10, help="steps per episode prefix (default 10)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of both modes (default 2)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:  # Pinch-v0 and Write-v0 play a synthetic level
        make_level = SYNTHETIC_LEVELS.get(args.task)
        level_dir = str(make_level(Path(scratch) / "levels", count=1)) if make_level else None
        compare(args, level_dir)


def compare(args: argparse.Namespace, level_dir: str | None) -> None:
    env = make_env(EnvConfig(task=args.task, sim_device="cpu", level_dir=level_dir))
    launch = sys.modules["warp_maniskill.mpm.mpm_simulator"].wp.launch
    shape = (args.steps, *env.action_space.shape)
    actions = np.random.default_rng(0).uniform(-1, 1, shape).astype(np.float32)
    best: dict[bool, dict] = {}
    try:
        for _ in range(args.rounds):
            for trimmed in (True, False):
                launch.enabled = trimmed
                result = play(env, launch, actions)
                if trimmed not in best or result["step"] < best[trimmed]["step"]:
                    best[trimmed] = result
    finally:
        launch.enabled = True
        env.close()
    for trimmed, name in ((False, "full grid"), (True, "reached cells")):
        print(f"{args.task} {name:>14}: {best[trimmed]['step']:.3f} s/step, of which grid kernels "
              f"{best[trimmed]['grid']:.3f} s")
    print(f"ratio full / trimmed: {best[False]['step'] / best[True]['step']:.2f}x per step, "
          f"{best[False]['grid'] / max(best[True]['grid'], 1e-9):.1f}x in the grid kernels")
    identical = same(best[True]["frames"], best[False]["frames"])
    print(f"bit-identical observations, rewards and particles: {identical}")


if __name__ == "__main__":
    main()

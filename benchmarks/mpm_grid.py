"""Seconds per soft-body step with the MPM grid kernels launched over the cells the particles reach
(``common/envs/mpm_grid.py``) against the full grid, side by side in one process.

For each task one env is made; each round plays the same seeded episode prefix with a fixed sequence
of random actions, trimmed then full, and the fastest round of each counts (other jobs share this
machine). Printed per task and mode: seconds per step, of which in the two grid kernels; the ratio
full / trimmed; whether every observation, reward and particle state matched bit for bit; and PASS
where both hold the target (bit-identical, never slower). This is a benchmark: it prints, it does not
assert (``tests/test_mpm_grid.py`` checks the equality).

    python -m benchmarks.mpm_grid [--tasks Fill-v0 Hang-v0] [--steps 5] [--rounds 2]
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
from common.envs.factory import SOFT_BODY_TASKS  # noqa: E402
from common.envs.levels import synthetic_level_dir  # noqa: E402
from common.envs.mpm_grid import CLEAR_KERNEL, GRID_KERNELS  # noqa: E402

SEED = 5
TARGET_RATIO = 1.0  # never slower than the full grid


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
    parser.add_argument("--tasks", nargs="+", default=list(SOFT_BODY_TASKS), choices=SOFT_BODY_TASKS,
                        help="soft-body tasks (default: all six)")
    parser.add_argument("--steps", type=int, default=5, help="steps per episode prefix (default 5)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of both modes (default 2)")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as scratch:  # Pinch-v0 and Write-v0 play a synthetic level
        for task in args.tasks:
            level_dir = synthetic_level_dir(task, Path(scratch) / task)
            rows.append((task, *compare(task, args.steps, args.rounds, level_dir)))
    print(f"\n{'task':<12} {'full s/step':>11} {'grid s':>7} {'trimmed s/step':>14} {'grid s':>7} "
          f"{'ratio':>6} {'bit-identical':>13}  target: bit-identical, ratio >= {TARGET_RATIO}")
    for task, full, trimmed, identical in rows:
        ratio = full["step"] / trimmed["step"]
        verdict = "PASS" if identical and ratio >= TARGET_RATIO else "MISS"
        print(f"{task:<12} {full['step']:>11.3f} {full['grid']:>7.3f} {trimmed['step']:>14.3f} "
              f"{trimmed['grid']:>7.3f} {ratio:>5.2f}x {str(identical):>13}  {verdict}")


def compare(task: str, steps: int, rounds: int, level_dir: str | None) -> tuple[dict, dict, bool]:
    """The fastest round of the full and the trimmed launches, and whether they played the same."""
    env = make_env(EnvConfig(task=task, sim_device="cpu", level_dir=level_dir))
    launch = sys.modules["warp_maniskill.mpm.mpm_simulator"].wp.launch
    shape = (steps, *env.action_space.shape)
    actions = np.random.default_rng(0).uniform(-1, 1, shape).astype(np.float32)
    best: dict[bool, dict] = {}
    try:
        for _ in range(rounds):
            for trimmed in (True, False):
                launch.enabled = trimmed
                result = play(env, launch, actions)
                if trimmed not in best or result["step"] < best[trimmed]["step"]:
                    best[trimmed] = result
    finally:
        launch.enabled = True
        env.close()
    return best[False], best[True], same(best[True]["frames"], best[False]["frames"])


if __name__ == "__main__":
    main()

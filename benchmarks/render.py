"""Seconds per PickCube-v0 step with ManiSkill2's stock robot meshes against shared-vertex ones
(``common/envs/robot_meshes.py``), side by side in one run, and how far their observations differ.

Each round makes both envs and plays the same seeded episode in both, alternately, with a fixed
sequence of random actions; the fastest round of each counts (other jobs share this machine). Printed:
camera seconds per step (both cameras' pictures), whole step seconds, the ratio stock / shared, the
robot's vertex count in each, the largest difference in the processed observations (xyz in metres,
rgb in [0, 1]) over every step, and how many points changed colour. This is a benchmark: it prints,
it does not assert.

    python -m benchmarks.render [--steps 40] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("LP_NUM_THREADS", "1")  # as in the env actors: one software-rendering thread each

from common.envs import EnvConfig  # noqa: E402
from common.envs.factory import ProcessedEnv, make_raw_env  # noqa: E402
from common.envs.robot_meshes import robot_vertex_count  # noqa: E402

TASK, SEED = "PickCube-v0", 123


def play(shared: bool, actions: np.ndarray) -> dict:
    """One episode: per-step camera and total seconds, and every processed observation."""
    config = EnvConfig(task=TASK, sim_device="cpu")
    env = ProcessedEnv(make_raw_env(config, shared_vertex_robot=shared), config)
    raw = env.unwrapped
    camera_seconds = 0.0
    get_pictures = raw._get_obs_images

    def timed_get_pictures(*args, **kwargs):
        nonlocal camera_seconds
        started = time.perf_counter()
        pictures = get_pictures(*args, **kwargs)
        camera_seconds += time.perf_counter() - started
        return pictures

    try:
        observations = [env.reset(seed=SEED)[0]]
        raw._get_obs_images = timed_get_pictures
        started = time.perf_counter()
        for action in actions:
            observations.append(env.step(action)[0])
        step_seconds = (time.perf_counter() - started) / len(actions)
        vertices = robot_vertex_count(env)
    finally:
        env.close()
    return {"camera": camera_seconds / len(actions), "step": step_seconds, "vertices": vertices,
            "observations": observations}


def largest_difference(first: list[dict], second: list[dict], key: str) -> float:
    return max(float(np.abs(a[key] - b[key]).max()) for a, b in zip(first, second, strict=True))


def recoloured_points(first: list[dict], second: list[dict]) -> tuple[int, int]:
    """(points whose colour differs by more than one 8-bit level, all points) over the episode."""
    changed = sum(int((np.abs(a["rgb"] - b["rgb"]).max(axis=1) > 1.5 / 255).sum())
                  for a, b in zip(first, second, strict=True))
    return changed, sum(len(a["rgb"]) for a in first)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(args.steps, 8)).astype(np.float32)
    best: dict[bool, dict] = {}
    for _ in range(args.rounds):
        for shared in (False, True):
            result = play(shared, actions)
            if shared not in best or result["step"] < best[shared]["step"]:
                best[shared] = result
    stock, shared = best[False], best[True]
    print(f"{TASK}, {args.steps} steps, fastest of {args.rounds} rounds, "
          f"LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}")
    print(f"{'robot meshes':<14}{'vertices':>10}{'camera ms':>11}{'step ms':>9}")
    for name, result in (("stock", stock), ("shared-vertex", shared)):
        print(f"{name:<14}{result['vertices']:>10}{result['camera'] * 1e3:>11.1f}"
              f"{result['step'] * 1e3:>9.1f}")
    print(f"stock / shared-vertex: camera {stock['camera'] / shared['camera']:.2f}x, "
          f"step {stock['step'] / shared['step']:.2f}x")
    print("largest observation difference over the episode: "
          f"xyz {largest_difference(stock['observations'], shared['observations'], 'xyz'):.2e} m, "
          f"rgb {largest_difference(stock['observations'], shared['observations'], 'rgb'):.2e}, "
          f"state {largest_difference(stock['observations'], shared['observations'], 'state'):.2e}")
    changed, points = recoloured_points(stock["observations"], shared["observations"])
    print(f"points whose colour differs by more than one 8-bit level: {changed} of {points}")


if __name__ == "__main__":
    main()

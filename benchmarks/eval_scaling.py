"""Evaluation throughput (episodes/s) of the evaluator with 2 env actors vs 1, in one run.

PickCube-v0 on the CPU path, fixed-length episodes, the same seeds for both. Target: ratio >= 1.8.
On a 2-core machine each actor gets one core and the driver shares them, so the ratio is bounded by
the cores. A benchmark: it prints, it does not assert.

    .venv/bin/python -m benchmarks.eval_scaling [--episodes 8] [--steps 50]
"""

from __future__ import annotations

import argparse
import os

import ray

from benchmarks._canary import canary_policy
from common.contracts import WeightsVersion
from evaluator.config import EvalConfig
from evaluator.service import Evaluator

TARGET = 1.8


def episodes_per_second(actors: int, episodes: int, steps: int, spec: dict, weights: dict) -> float:
    config = EvalConfig(episodes=episodes, num_actors=actors, max_episode_steps=steps)
    evaluator = Evaluator(config, {"task": "PickCube-v0", "sim_device": "cpu", "n_points": 256}, spec)
    try:
        evaluator.submit(WeightsVersion(0, 0, 1), weights, seeds=[10_000 + i for i in range(actors)])
        evaluator.wait()
        evaluator.submit(WeightsVersion(1, 0, 1), weights)
        (summary,) = evaluator.wait()
    finally:
        evaluator.close()
    return summary.episodes_per_second


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=50, help="steps per episode")
    args = parser.parse_args()
    spec, weights = canary_policy()
    ray.init(num_cpus=max(2, os.cpu_count() or 2), include_dashboard=False, log_to_driver=False)
    one = episodes_per_second(1, args.episodes, args.steps, spec, weights)
    two = episodes_per_second(2, args.episodes, args.steps, spec, weights)
    ray.shutdown()
    ratio = two / one
    print(f"1 actor : {one:.3f} episodes/s")
    print(f"2 actors: {two:.3f} episodes/s")
    print(f"ratio 2/1: {ratio:.2f} (target >= {TARGET}) {'PASS' if ratio >= TARGET else 'MISS'} "
          f"on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()

"""Seconds per env step through a Ray env actor vs the same worker stepped in this process.

Both run the same EvalWorker (PickCube-v0, CPU path, policy forward included) on the same seeds, one
after the other in one run. Target: ratio <= 1.05. A benchmark: it prints, it does not assert.

    .venv/bin/python -m benchmarks.actor_overhead [--episodes 4] [--steps 50]
"""

from __future__ import annotations

import argparse
import time

import ray

from actors.env_actor import ActorResources, EvalWorker, make_eval_actor
from benchmarks._canary import canary_policy

TARGET = 1.05


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=50, help="steps per episode")
    args = parser.parse_args()
    env_config = {"task": "PickCube-v0", "sim_device": "cpu", "n_points": 256}
    spec, weights = canary_policy()
    seeds = list(range(args.episodes))

    direct = EvalWorker(env_config, spec, torch_threads=1, max_episode_steps=args.steps)
    direct.start()
    direct.run_episode(0, [weights], 999)
    started = time.perf_counter()
    direct_steps = sum(direct.run_episode(0, [weights], seed)["steps"] for seed in seeds)
    direct_seconds = (time.perf_counter() - started) / direct_steps
    direct.close()

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    actor = make_eval_actor(env_config, spec, ActorResources(num_cpus=1), max_episode_steps=args.steps)
    reference = ray.put(weights)
    ray.get(actor.start.remote())
    ray.get(actor.run_episode.remote(0, [reference], 999))
    started = time.perf_counter()
    actor_steps = sum(ray.get(actor.run_episode.remote(0, [reference], seed))["steps"] for seed in seeds)
    actor_seconds = (time.perf_counter() - started) / actor_steps
    ray.shutdown()

    ratio = actor_seconds / direct_seconds
    print(f"direct: {direct_seconds * 1000:.2f} ms/step over {direct_steps} steps")
    print(f"actor : {actor_seconds * 1000:.2f} ms/step over {actor_steps} steps")
    print(f"ratio actor/direct: {ratio:.3f} (target <= {TARGET}) {'PASS' if ratio <= TARGET else 'MISS'}")


if __name__ == "__main__":
    main()

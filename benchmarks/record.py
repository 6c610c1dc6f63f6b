"""Expert demos to shards in one simulation (``actors.record``) against two (generate, then convert).

Both paths run the same expert on the same seeds with the same workers and write shards of the same
transitions. The two are timed alternately, ``--rounds`` times each, and the fastest of each counts (the
machine is shared with other work); the ratio of the two is printed, with each part of the two-pass time.
This is a benchmark: it prints, it does not assert.

    python -m benchmarks.record                                  # PickCube-v0, 10 episodes, 2 workers
    python -m benchmarks.record --task Fill-v0 --episodes 2 --rounds 1 --n-points 1200
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PickCube-v0")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=500, help="first seed (default 500)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--n-points", type=int, default=512)
    parser.add_argument("--goal-points", type=int, default=50, help="used where the task has a goal_pos")
    parser.add_argument("--rounds", type=int, default=2, help="timed runs of each path (the fastest counts)")
    args = parser.parse_args()

    import ray

    from actors import generate
    from actors.convert import convert
    from actors.record import record
    from common.envs import EnvConfig

    goal_points = args.goal_points if args.task == "PickCube-v0" else 0
    env = EnvConfig(task=args.task, n_points=args.n_points, goal_points=goal_points, sim_device="cpu")
    ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
    two_pass, one_pass = [], []
    try:
        with tempfile.TemporaryDirectory(prefix="record-bench-") as scratch:
            for index in range(args.rounds):
                root = Path(scratch) / f"round-{index}"
                for path in ("direct", "pipeline") if index % 2 else ("pipeline", "direct"):
                    started = time.perf_counter()
                    if path == "direct":
                        summary = record(env, root / "recorded", args.episodes, seed=args.seed,
                                         workers=args.workers, progress=False)
                        one_pass.append((time.perf_counter() - started, summary.n_transitions))
                        continue
                    code = generate.main(["--task", args.task, "--episodes", str(args.episodes),
                                          "--workers", str(args.workers), "--out", str(root / "demos"),
                                          "--seed", str(args.seed), "--sim-device", "cpu"])
                    if code != 0:
                        raise SystemExit("expert demo generation failed")
                    generated = time.perf_counter() - started
                    summary = convert(root / "demos" / "trajectory.h5", root / "converted", env,
                                      workers=args.workers, progress=False)
                    two_pass.append((time.perf_counter() - started, generated, summary.n_transitions))
    finally:
        ray.shutdown()

    best_two, generate_s, converted = min(two_pass)
    best_one, recorded = min(one_pass)
    print(f"\n{args.task}, {args.episodes} episodes from seed {args.seed}, {args.workers} workers, "
          f"{args.n_points} points; load average {os.getloadavg()[0]:.1f} at the end (shared cores)")
    print(f"generate + convert: {best_two:.1f} s (generate {generate_s:.1f} s, "
          f"convert {best_two - generate_s:.1f} s), {converted} transitions")
    print(f"record:             {best_one:.1f} s, {recorded} transitions")
    print(f"time saved: {best_two - best_one:.1f} s = {1 - best_one / best_two:.0%}; "
          f"speed-up {best_two / best_one:.2f}x")


if __name__ == "__main__":
    main()

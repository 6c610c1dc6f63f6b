"""Demo conversion throughput: transitions/s with 1 and 2 Ray workers on the canary (PickCube-v0), one run.

Target: 2 workers >= 1.8x the transitions/s of 1 worker. Throughput is counted once the workers' simulators
are up (start-up is a fixed cost per conversion, reported separately). Each worker needs a core of its
own, so the ratio is only meaningful on a machine with two cores free. This is a benchmark: it prints,
it does not assert.

    .venv/bin/python benchmarks/convert.py [--episodes 8] [--demos PATH/trajectory.h5]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

TARGET_RATIO = 1.8
TASK = "PickCube-v0"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="expert demos to generate (default 8)")
    parser.add_argument("--demos", default=None, help=f"convert these {TASK} demos instead of generating")
    args = parser.parse_args()

    import ray

    from actors import generate
    from actors.convert import convert
    from common.envs import EnvConfig

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with tempfile.TemporaryDirectory(prefix="convert-bench-") as scratch:
            demos = Path(args.demos) if args.demos else Path(scratch) / "demos" / "trajectory.h5"
            if args.demos is None:
                code = generate.main(["--task", TASK, "--episodes", str(args.episodes), "--workers", "2",
                                      "--out", str(demos.parent), "--sim-device", "cpu"])
                if code != 0:
                    raise SystemExit("expert demo generation failed")
            rows = []
            env = EnvConfig(task=TASK, sim_device="cpu")
            for workers in (1, 2):
                summary = convert(demos, Path(scratch) / f"shards-{workers}", env, workers=workers,
                                  progress=False)
                rows.append((workers, summary))
    finally:
        ray.shutdown()

    cores = os.cpu_count()
    load = os.getloadavg()[0]
    print(f"\nmachine: {cores} CPU cores, load average {load:.1f} at the end (other work shares these cores);"
          f" the 2-worker figure needs 2 free cores")
    print(f"{'workers':>7} {'episodes':>8} {'transitions':>11} {'start-up s':>10} {'wall s':>7} "
          f"{'trans/s':>8} {'trans/s end-to-end':>18}")
    for workers, summary in rows:
        print(f"{workers:>7} {summary.n_converted:>8} {summary.n_transitions:>11} "
              f"{summary.startup_seconds:>10.1f} {summary.wall_seconds:>7.1f} "
              f"{summary.replay_transitions_per_second:>8.2f} {summary.transitions_per_second:>18.2f}")
    one, two = rows[0][1], rows[1][1]
    ratio = two.replay_transitions_per_second / one.replay_transitions_per_second
    end_to_end = two.transitions_per_second / one.transitions_per_second
    verdict = "PASS" if ratio >= TARGET_RATIO else "MISS"
    print(f"ratio 2 workers / 1 worker: {ratio:.2f} (end-to-end {end_to_end:.2f}); "
          f"target >= {TARGET_RATIO}: {verdict}")


if __name__ == "__main__":
    main()

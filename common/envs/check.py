"""``python -m common.envs.check``: create a task's env, reset and step it, print what it produced.

The quickest way to see that the simulator, rendering and observation processing work on a machine.
"""

from __future__ import annotations

import argparse
import sys
import time

from common.cli import run_cli
from common.envs.factory import TASKS, EnvConfig, make_env


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m common.envs.check", description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PickCube-v0", help=f"one of: {', '.join(TASKS)}")
    parser.add_argument("--sim-device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--steps", type=int, default=2, help="random-action steps after reset (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-points", type=int, default=1200)
    parser.add_argument("--frame", default="ee", choices=["ee", "base", "world"])
    parser.add_argument("--level-dir", default=None, help="Pinch/Write level files (default: ManiSkill2's)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    config = EnvConfig(task=args.task, sim_device=args.sim_device, n_points=args.n_points,
                       obs_frame=args.frame, level_dir=args.level_dir)
    started = time.perf_counter()
    env = make_env(config)
    print(f"{args.task}: make {time.perf_counter() - started:.1f} s", flush=True)
    try:
        started = time.perf_counter()
        obs, _ = env.reset(seed=args.seed)
        print(f"reset {time.perf_counter() - started:.2f} s; " +
              ", ".join(f"{key} {value.shape} {value.dtype}" for key, value in obs.items()), flush=True)
        env.action_space.seed(args.seed)
        for step in range(args.steps):
            started = time.perf_counter()
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            print(f"step {step}: {time.perf_counter() - started:.2f} s, reward {reward:.3f}, "
                  f"success {bool(info.get('success', False))}", flush=True)
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""A soft-body episode's physics as digests, for checking that a faster CPU path is the same simulation.

``python -m common.envs.physics_trace --task Hang-v0 --steps 5`` resets the task on a seed, steps it
with seeded random actions and prints one JSON line: a SHA-256 of the whole simulator state
(``get_sim_state()``: SAPIEN's bodies and the particles' x, v, F, C and volume correction) after every
step, and each step's wall and process CPU seconds. Two builds or settings (``GP2E_CPU_KERNELS``,
``GP2E_CPU_PATH_OFF``) simulate alike bit for bit exactly when their digests are equal; the exactness
test and ``benchmarks.cpu_step`` run one process per setting, since a process loads its kernels once.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

ACTION_SCALE = 0.5
"""Random actions span this fraction of the action space, so the tools move and touch the material."""


@dataclass
class Trace:
    task: str
    seed: int
    digests: list[str] = field(default_factory=list)
    wall_seconds: list[float] = field(default_factory=list)
    cpu_seconds: list[float] = field(default_factory=list)


def state_digest(env) -> str:
    """SHA-256 over every array of the simulator state, in ManiSkill2's order."""
    digest = hashlib.sha256()
    state = env.unwrapped.get_sim_state()
    for part in state.values():
        arrays = part.values() if isinstance(part, dict) else [part]
        for array in arrays:
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def trace(task: str, steps: int, seed: int = 0, level_dir: str | None = None,
          render_shadows: bool = True) -> Trace:
    from common.envs import EnvConfig, make_env

    env = make_env(EnvConfig(task=task, sim_device="cpu", level_dir=level_dir, render_shadows=render_shadows))
    try:
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        low, high = env.action_space.low, env.action_space.high
        result = Trace(task=task, seed=seed, digests=[state_digest(env)])
        for _ in range(steps):
            action = (rng.uniform(low, high) * ACTION_SCALE).astype(np.float32)
            wall, cpu = time.perf_counter(), time.process_time()
            env.step(action)
            result.wall_seconds.append(time.perf_counter() - wall)
            result.cpu_seconds.append(time.process_time() - cpu)
            result.digests.append(state_digest(env))
    finally:
        env.close()
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, help="a soft-body task, e.g. Fill-v0")
    parser.add_argument("--steps", type=int, default=5, help="env steps after the reset (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="reset and action seed (default 0)")
    parser.add_argument("--level-dir", default=None, help="levels for Pinch-v0 / Write-v0")
    parser.add_argument("--no-shadows", action="store_true",
                        help="render without the light's shadow (env.render_shadows = false)")
    args = parser.parse_args(argv)
    print(json.dumps(asdict(trace(args.task, args.steps, args.seed, args.level_dir, not args.no_shadows))))


if __name__ == "__main__":
    main()

"""Expert demo generation per step against the env's own step cost, side by side in one process.

For each task, one expert episode is recorded exactly as ``actors.generate`` records it (RecordEpisode,
``pd_joint_pos``, no observations), then the same env steps ``--plain-steps`` times from the same reset
with the arm held still, which costs the simulation alone. The ratio is what the expert's planning (IK,
reading particles) and the recorder add. Target (issue 14): generation within 2x the env's step cost.
This is a benchmark: it prints, it does not assert.

    .venv/bin/python -m benchmarks.expert_generation [--tasks Hang-v0] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from actors.experts import EXPERT_TASKS
from actors.generate import ExpertWorker

TARGET_RATIO = 2.0


def time_task(task: str, seed: int, plain_steps: int) -> tuple[int, bool, float, float]:
    """(episode steps, success, generation seconds per step, plain env seconds per step)."""
    worker = ExpertWorker(task, "cpu", max_steps=None, keep_failed=False)
    _, error = worker.start()
    if error:
        raise SystemExit(f"error: {error}")
    env = worker.env
    try:
        outcome = worker.run(seed).outcome
        env.reset(seed=seed)
        held = _hold_still(env)
        started = time.perf_counter()
        for _ in range(plain_steps):
            env.step(held)
        plain = (time.perf_counter() - started) / plain_steps
    finally:
        env.close()
    return outcome.n_steps, outcome.success, outcome.seconds / outcome.n_steps, plain


def _hold_still(env) -> np.ndarray:
    """The pd_joint_pos action that keeps the arm where it is (and an open gripper, where there is one)."""
    agent = env.unwrapped.agent
    arm = agent.robot.get_qpos()[agent.controller.controllers["arm"].joint_indices]
    held = np.ones(env.action_space.shape, dtype=np.float32)
    held[: len(arm)] = arm
    return held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(EXPERT_TASKS), choices=EXPERT_TASKS)
    parser.add_argument("--seed", type=int, default=0, help="the episode's seed")
    parser.add_argument("--plain-steps", type=int, default=30, help="steps timed without the expert")
    args = parser.parse_args()
    rows = [(task, *time_task(task, args.seed, args.plain_steps)) for task in args.tasks]
    print(f"\n{'task':<13} {'steps':>5} {'success':>7} {'generate s/step':>15} {'env s/step':>10} "
          f"{'ratio':>6}  target <= {TARGET_RATIO}")
    for task, steps, success, generate, plain in rows:
        ratio = generate / plain
        verdict = "PASS" if ratio <= TARGET_RATIO else "MISS"
        print(f"{task:<13} {steps:5d} {success!s:>7} {generate:15.3f} {plain:10.3f} {ratio:6.2f}  "
              f"{verdict}")


if __name__ == "__main__":
    main()

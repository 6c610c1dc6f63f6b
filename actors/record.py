"""``python -m actors.record``: scripted-expert episodes recorded straight into training shards.

``actors.generate`` + ``actors.convert`` simulate every demo twice: once without observations in the
experts' ``pd_joint_pos``, then again in the training control mode while rendering the clouds. Here each
worker hosts the training env with point-cloud observations and runs the expert in it: every joint
target the expert plans becomes a training-mode action on the spot, exactly as the converter would turn
the recorded target (one step, or two where the first is clipped), and the cloud before each step is
kept. One simulation per episode, the same transitions (``tests/test_record.py`` compares them).

Episode ids are the reset seeds. An episode whose expert fails is excluded, with the reason, in the
manifest, as the converter excludes a failed replay; ``--keep-failed`` keeps it (not a crashed one),
e.g. the first ``--max-steps`` steps of a long soft-body plan, to check a task's path in minutes.
There is no ``trajectory.h5``: use ``actors.generate`` where the official demo format is wanted, e.g.
for other control modes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from actors.convert import (
    JOINT_TARGET_MODES,
    ConversionPlan,
    ConversionSummary,
    ConvertedEpisode,
    StepRecorder,
    add_env_arguments,
    env_from_arguments,
    joint_target_conversion,
    print_summary,
    recorded_episode,
    resume_writer,
    step_to_joint_target,
    write_episodes,
)
from actors.experts import EXPERT_TASKS, check_expert_run, make_expert
from actors.experts.base import SOURCE_CONTROL_MODE, SUCCESS_HOLD_STEPS, run_episode
from actors.pool import (
    DEFAULT_TIME_LIMIT_S,
    PoolWorker,
    WorkItemError,
    add_episode_time_limit_argument,
    episode_time_limit,
)
from common.cli import run_cli
from common.config import ConfigError
from common.envs import EnvConfig, EnvError, make_env


class JointTargetEnv(gym.Wrapper):
    """The training-mode env as the expert sees it: it takes ``pd_joint_pos`` targets, and records every
    training-mode step they become."""

    def __init__(self, env, target_mode: str):
        super().__init__(env)
        self.to_target_mode = joint_target_conversion(target_mode)
        self.recorder: StepRecorder | None = None
        self.n_clipped = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        # Rendered again as the converter does after restoring a demo's initial state: both paths then
        # draw the same point subsets, so a seed gives the same shards whichever path recorded it.
        obs = self.env.observe()
        self.recorder = StepRecorder(self.env, obs)
        self.n_clipped = 0
        return obs, info

    def step(self, action):
        (obs, reward, terminated, truncated, info), n_clipped = step_to_joint_target(
            self.recorder, self.to_target_mode, np.asarray(action, dtype=np.float32)
        )
        self.n_clipped += n_clipped
        return obs, reward, terminated, truncated, {**info, "crashed": self.recorder.crashed}


class RecordingWorker(PoolWorker):
    """Hosts one training env and the task's expert; ``record(seed)`` runs one episode (a Ray actor)."""

    def __init__(self, plan: ConversionPlan, max_steps: int | None, success_hold: int, keep_failed: bool):
        self.plan = plan
        self.max_steps = max_steps
        self.success_hold = success_hold
        self.keep_failed = keep_failed
        self.env = None

    def start(self) -> tuple[int, str | None]:
        plan = self.plan
        try:
            env = make_env(plan.env)
        except EnvError as exc:
            return os.getpid(), str(exc)
        self.env = JointTargetEnv(env, plan.target_mode)
        self.expert = make_expert(plan.env.task)
        return os.getpid(), None

    def record(self, seed: int) -> ConvertedEpisode:
        started = time.perf_counter()
        outcome = run_episode(self.env, self.expert, seed, self.max_steps, self.success_hold)
        recorder = self.env.recorder
        success = outcome.success and not recorder.crashed
        reason = outcome.reason or ("the simulation crashed" if recorder.crashed else "")
        return recorded_episode(self.env.env, recorder, seed, success, reason, self.env.n_clipped,
                                time.perf_counter() - started, self.plan.env.goal_points,
                                keep_unsuccessful=self.keep_failed and not recorder.crashed)


def record_source(task: str, max_steps: int | None, success_hold: int, keep_failed: bool = False) -> str:
    """Names where the episodes came from, for the split and the resume check (ids are the seeds)."""
    limit = "the task's time limit" if max_steps is None else f"max {max_steps} steps"
    kept = ", unsuccessful episodes kept" if keep_failed else ""
    return f"actors.record:{task} expert, success held {success_hold} steps, {limit}{kept}"


def record(
    env: EnvConfig,
    out_dir: str | Path,
    episodes: int,
    *,
    seed: int = 0,
    workers: int = 2,
    max_steps: int | None = None,
    success_hold: int = SUCCESS_HOLD_STEPS,
    keep_failed: bool = False,
    address: str | None = None,
    transitions_per_shard: int = 4096,
    progress: bool = True,
    time_limit: float | None = DEFAULT_TIME_LIMIT_S,
) -> ConversionSummary:
    """Record ``env.task``'s expert episodes with seeds ``seed .. seed + episodes - 1`` into shards in
    ``out_dir``, rendered and controlled as ``env`` says; ``keep_failed`` also keeps the episodes whose
    expert did not succeed (not those whose simulation crashed). An episode still running after
    ``time_limit`` seconds has its worker killed and runs again.

    Raises ConfigError / ShardError / EnvError for bad input, before writing anything. A rerun with the
    same arguments skips the seeds already recorded.
    """
    started = time.perf_counter()
    task = env.task
    check_expert_run(task, episodes, workers, seed, max_steps, success_hold)
    if env.control_mode not in JOINT_TARGET_MODES:
        raise ConfigError(f"--control-mode {env.control_mode}: the experts' {SOURCE_CONTROL_MODE} targets "
                          f"record directly only into {', '.join(JOINT_TARGET_MODES)}; use actors.generate "
                          "and actors.convert for other modes")
    plan = ConversionPlan(env, source_mode=SOURCE_CONTROL_MODE)
    out_dir = Path(out_dir)
    source = record_source(task, max_steps, success_hold, keep_failed)
    writer = resume_writer(out_dir, plan, source, transitions_per_shard)
    finished = writer.finished_episode_ids() if writer is not None else set()
    seeds = range(seed, seed + episodes)
    todo = [s for s in seeds if s not in finished]
    summary = ConversionSummary(out_dir, n_episodes=episodes, n_skipped=episodes - len(todo))
    if todo:
        write_episodes(RecordingWorker, (plan, max_steps, success_hold, keep_failed), "record", todo, None,
                       plan, source, writer, summary, workers=workers, address=address,
                       transitions_per_shard=transitions_per_shard, progress=progress, on_start=None,
                       time_limit=time_limit)
    elif writer is not None:
        writer.close()
    summary.wall_seconds = time.perf_counter() - started
    return summary


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m actors.record",
        description="Run a scripted expert on parallel Ray workers in the training control mode and record "
        "its episodes, with processed point clouds, straight into msgpack shards: one simulation per "
        "episode instead of actors.generate + actors.convert. Episodes whose expert fails are excluded and "
        "listed in the manifest. Rerun the same command to resume.",
        epilog="Ray: joins --address or $RAY_ADDRESS if given, else starts a local Ray (token auth on). "
        "Then train: python -m learner.main --set data.shards=OUT",
    )
    parser.add_argument("--task", required=True, help=f"a task with an expert: {', '.join(EXPERT_TASKS)}")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="first episode's seed; episode k uses seed+k")
    parser.add_argument("--out", required=True, help="output folder for the shards and manifest.json")
    parser.add_argument("--workers", type=int, default=2, help="parallel workers, one simulator each")
    add_env_arguments(parser, control_modes=JOINT_TARGET_MODES)
    parser.add_argument("--max-steps", type=int, default=None,
                        help="cut episodes after this many expert steps (default: the task's time limit)")
    parser.add_argument("--success-hold", type=int, default=SUCCESS_HOLD_STEPS,
                        help="end an episode once success has held this many steps "
                        f"(default {SUCCESS_HOLD_STEPS})")
    parser.add_argument("--keep-failed", action="store_true",
                        help="keep unsuccessful episodes too (not crashed ones), e.g. with --max-steps the "
                        "first steps of a long plan, to check a task's path through the service in minutes; "
                        "they are not demos of success, so leave this off for training data")
    add_episode_time_limit_argument(parser)
    parser.add_argument("--address", default=None, help="Ray cluster (default $RAY_ADDRESS, else local)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        summary = record(env_from_arguments(args, args.task), args.out, args.episodes, seed=args.seed,
                         workers=args.workers, max_steps=args.max_steps, success_hold=args.success_hold,
                         keep_failed=args.keep_failed, address=args.address,
                         time_limit=episode_time_limit(args.episode_time_limit))
    except WorkItemError as exc:
        print(f"error: recording of seed {exc}; nothing kept for it, rerun to resume", file=sys.stderr)
        return 1
    print_summary(summary, done="recorded")
    if summary.n_converted == 0 and summary.n_skipped == 0:
        print(f"error: the expert succeeded in none of the {summary.n_episodes} episodes", file=sys.stderr)
        return 1
    return 1 if summary.lost_episodes else 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

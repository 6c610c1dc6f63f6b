"""``python -m actors.convert``: replay ManiSkill2 demos on Ray workers into training shards.

Each worker (a Ray actor) hosts the simulator in the training control mode with point-cloud
observations, and replays one episode at a time: reset with the episode's seed, restore its recorded
initial state (soft-body demos store only that, and CPU and GPU physics differ, so replaying from the
seed alone is not enough), then turn each recorded action into the training control mode step by step,
as ManiSkill2's ``replay_trajectory`` does (its conversion functions are reused; a step the target
controller cannot make in one go is clipped and followed by a second one). Every target-env step yields
a transition: the processed cloud before it (n_points, frame), the converted action, the success flag.

From ``pd_joint_pos`` to the joint-space modes the converted action depends only on the recorded joint
target and the target env's own controller, so no twin is simulated (ManiSkill2's tool steps one anyway,
doubling the cost of every soft-body step). For the other conversions a twin env in the source mode
runs alongside, as in ManiSkill2.

Episodes whose converted replay does not end in success, or whose demo holds an action outside the
source control mode's range, are excluded, with the reason, in the manifest. Shards are written
through ``common.data.shards`` in episode-id order, so a conversion resumed after a hard kill produces
the same bytes as a clean one; a run that stops on an error or Ctrl-C first writes every finished
episode (then shard boundaries and order may differ from a clean run's, the transitions do not). A rerun
skips finished episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from actors.pool import (
    DEFAULT_TIME_LIMIT_S,
    ActorPool,
    PoolWorker,
    WorkItemError,
    add_episode_time_limit_argument,
    episode_time_limit,
    run_episodes,
)
from actors.ray_work import connect_ray
from common.cli import run_cli
from common.config import ConfigError
from common.data.demos import DemoError, Episode, open_demos
from common.data.shards import (
    MANIFEST_NAME,
    DatasetMeta,
    DatasetWriter,
    ShardError,
    decode_shard,
    open_dataset,
)
from common.envs import TASKS, EnvConfig, EnvError, make_env, make_raw_env

DEFAULT_CONTROL_MODE = EnvConfig.control_mode
JOINT_TARGET_MODES = ("pd_joint_delta_pos", "pd_joint_target_delta_pos", "pd_joint_vel")
TWIN_CONVERSIONS = {
    "pd_joint_pos": (
        "pd_ee_delta_pos", "pd_ee_delta_pose", "pd_ee_target_delta_pos", "pd_ee_target_delta_pose"
    ),
    "pd_joint_delta_pos": ("pd_joint_pos",),
}
ACTION_RANGE_SLACK = 0.05  # of each action dimension's range: beyond it a demo action is refused
MAX_TRIES_PER_STEP = 2  # as ManiSkill2's replay_trajectory: a clipped step is followed by one more
# Demo env_kwargs the conversion sets itself (level_dir is a path on the recording machine).
_OWN_ENV_KWARGS = ("obs_mode", "control_mode", "render_mode", "level_dir", "bg_name")


@dataclass(frozen=True)
class ConversionPlan:
    """What a worker needs to build its simulators; identical for every worker of a conversion.

    ``env`` is the training env the transitions are recorded in (its control mode is the target); the
    twin, where one is needed, is the same env in ``source_mode`` without observations.
    """

    env: EnvConfig
    source_mode: str
    always_twin: bool = False  # run ManiSkill2's own conversion with its twin even where nothing reads it

    @property
    def target_mode(self) -> str:
        return self.env.control_mode

    @property
    def needs_twin(self) -> bool:
        if self.source_mode == self.target_mode:
            return False
        return self.always_twin or not (
            self.source_mode == "pd_joint_pos" and self.target_mode in JOINT_TARGET_MODES
        )


def check_conversion(source_mode: str | None, target_mode: str) -> None:
    """ConfigError unless ManiSkill2's conversions (or plain replay) can go from source to target."""
    if source_mode is None:
        raise ConfigError("the demo file does not say which control mode its actions are in")
    if source_mode == target_mode:
        return
    if source_mode == "pd_joint_pos" and target_mode in JOINT_TARGET_MODES:
        return
    if target_mode in TWIN_CONVERSIONS.get(source_mode, ()):
        return
    targets = sorted({source_mode, *TWIN_CONVERSIONS.get(source_mode, ())} | (
        set(JOINT_TARGET_MODES) if source_mode == "pd_joint_pos" else set()))
    raise ConfigError(
        f"--control-mode {target_mode}: demos recorded in {source_mode} convert only to {', '.join(targets)}"
    )


@dataclass
class ConvertedEpisode:
    """One replayed episode: its transitions if the replay succeeded, else why it is excluded."""

    episode_id: int
    success: bool
    reason: str
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    step_success: np.ndarray
    n_clipped: int
    seconds: float
    state_dim: int
    points_per_obs: int
    action_low: np.ndarray
    action_high: np.ndarray
    goal_cloud: bool = False
    goal_points: int = 0  # goal-marker points the cloud actually carries (0 where the task has no goal_pos)
    state_layout: tuple[tuple[str, int], ...] = ()
    action_layout: tuple[tuple[str, int], ...] = ()
    kept_unsuccessful: bool = False  # actors.record --keep-failed: kept although the expert did not succeed

    @property
    def kept(self) -> bool:
        return self.success or self.kept_unsuccessful

    @property
    def n_transitions(self) -> int:
        return int(self.actions.shape[0])


class StepRecorder:
    """Stands in for the target env inside ManiSkill2's conversion functions and records each step."""

    def __init__(self, env, first_obs: dict[str, np.ndarray]):
        self.env = env
        self.agent = env.unwrapped.agent
        self.obs = first_obs
        self.observations: list[dict[str, np.ndarray]] = []
        self.actions: list[np.ndarray] = []
        self.success: list[bool] = []
        self.crashed = False

    def step(self, action: np.ndarray):
        self.observations.append(self.obs)
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.success.append(bool(info.get("success", False)))
        self.crashed = self.crashed or bool(info.get("crashed", False))
        return self.obs, reward, terminated, truncated, info


class _Twin:
    """The source-mode env as ManiSkill2's conversion functions use it: its agent and its step."""

    def __init__(self, env):
        self.env = env
        self.agent = env.unwrapped.agent

    def step(self, action: np.ndarray):
        return self.env.step(action)


class ConversionWorker(PoolWorker):
    """Hosts the target env (and the twin where the conversion needs one); a Ray actor in ``convert``."""

    def __init__(self, plan: ConversionPlan):
        self.plan = plan
        self.env = None
        self.twin = None

    def start(self) -> tuple[int, str | None]:
        plan = self.plan
        try:
            self.env = make_env(plan.env)
            if plan.needs_twin:
                self.twin = make_raw_env(dataclasses.replace(plan.env, control_mode=plan.source_mode),
                                         obs_mode="none")
                self._warm_up(self.twin)
        except EnvError as exc:
            return os.getpid(), str(exc)
        return os.getpid(), None

    def convert(self, episode: Episode) -> ConvertedEpisode:
        started = time.perf_counter()
        self._restore(self.env, episode)
        recorder = StepRecorder(self.env, self.env.observe())
        problem = self.action_range_problem(episode.actions)
        if problem is not None:
            return recorded_episode(self.env, recorder, episode.episode_id, False, problem, 0,
                                    time.perf_counter() - started, self.plan.env.goal_points)
        if self.twin is not None:
            self._restore(self.twin, episode)
        n_clipped = self._replay(recorder, episode.actions)
        success = bool(recorder.success and recorder.success[-1]) and not recorder.crashed
        reason = "" if success else _failure_reason(recorder, episode)
        return recorded_episode(self.env, recorder, episode.episode_id, success, reason, n_clipped,
                                time.perf_counter() - started, self.plan.env.goal_points)

    def action_range_problem(self, actions: np.ndarray) -> str | None:
        """The first demo action outside the source control mode's range by more than
        ``ACTION_RANGE_SLACK`` of it, or None. The env would clip such an action silently; a demo that
        holds one was not recorded by this env (a damaged or foreign file), so it is excluded instead."""
        mode = self.plan.source_mode
        space = self.env.unwrapped.agent.controllers[mode].action_space
        low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
        slack = ACTION_RANGE_SLACK * (high - low)
        outside = (actions < low - slack) | (actions > high + slack)
        if not outside.any():
            return None
        step, dim = (int(index) for index in np.argwhere(outside)[0])
        return (f"demo action {actions[step, dim]:.4g} at step {step} (dimension {dim}) lies outside the "
                f"{mode} range [{low[dim]:.4g}, {high[dim]:.4g}] ({int(outside.any(axis=1).sum())} steps "
                "out of range); the demo was not recorded by this env")

    @staticmethod
    def _warm_up(env) -> None:
        """Step a new twin once before any episode.

        Measured: a fresh twin's first steps, interleaved with the target env's, shift the target's
        physics (by ~1e-4 rad on PickCube), so without this the first episode a worker converts would
        differ from the same episode converted later; after one step they agree exactly.
        """
        env.reset(seed=0)
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))

    @staticmethod
    def _restore(env, episode: Episode) -> None:
        """Reset with the episode's seed, then put the recorded initial state back exactly."""
        seed, options = episode.reset_args()
        env.reset(seed=seed, options=options)
        base = env.unwrapped
        base.set_state(np.asarray(episode.initial_state))
        base.agent.controller.reset()

    def _replay(self, recorder: StepRecorder, actions: np.ndarray) -> int:
        """Step the target env through the converted actions; returns how many steps were clipped."""
        plan = self.plan
        if plan.source_mode == plan.target_mode:
            for action in actions:
                recorder.step(action)
            return 0
        from mani_skill2.trajectory import replay_trajectory

        if self.twin is None:
            return self._replay_joint_targets(recorder, actions)
        convert = {
            "pd_joint_pos": replay_trajectory.from_pd_joint_pos,
            "pd_joint_delta_pos": replay_trajectory.from_pd_joint_delta_pos,
        }[plan.source_mode]
        convert(plan.target_mode, actions, _Twin(self.twin), recorder)
        return max(0, len(recorder.actions) - len(actions))

    def _replay_joint_targets(self, recorder: StepRecorder, actions: np.ndarray) -> int:
        """ManiSkill2's from_pd_joint_pos for joint-space targets, minus the twin it does not read."""
        to_target_mode = joint_target_conversion(self.plan.target_mode)
        return sum(step_to_joint_target(recorder, to_target_mode, action)[1] for action in actions)


def joint_target_conversion(target_mode: str) -> Callable:
    """ManiSkill2's function that turns an absolute arm joint target into a ``target_mode`` arm action."""
    from mani_skill2.trajectory import replay_trajectory

    return {
        "pd_joint_delta_pos": replay_trajectory.qpos_to_pd_joint_delta_pos,
        "pd_joint_target_delta_pos": replay_trajectory.qpos_to_pd_joint_target_delta_pos,
        "pd_joint_vel": replay_trajectory.qpos_to_pd_joint_vel,
    }[target_mode]


def step_to_joint_target(recorder: StepRecorder, to_target_mode: Callable, source_action: np.ndarray):
    """Reach one ``pd_joint_pos`` action's joint target in the target mode: one step, or a second one
    where the first had to be clipped (as ManiSkill2's from_pd_joint_pos). Returns the last step's
    result and how many steps were clipped."""
    controller = recorder.agent.controller
    parts = controller.to_action_dict(source_action)
    n_clipped = 0
    for _ in range(MAX_TRIES_PER_STEP):
        arm = to_target_mode(controller.controllers["arm"], parts["arm"])
        clipped = bool(np.max(np.abs(arm)) > 1 + 1e-3)
        result = recorder.step(controller.from_action_dict({**parts, "arm": np.clip(arm, -1, 1)}))
        if not clipped:
            break
        n_clipped += 1
    return result, n_clipped


def recorded_episode(env, recorder: StepRecorder, episode_id: int, success: bool, reason: str,
                     n_clipped: int, seconds: float, goal_points: int,
                     keep_unsuccessful: bool = False) -> ConvertedEpisode:
    """What a worker sends back for one episode recorded in ``env``; only kept episodes carry clouds."""
    extra = env.last_raw_obs.get("extra", {})
    first_obs = recorder.observations[0] if recorder.observations else recorder.obs
    keep = (success or keep_unsuccessful) and bool(recorder.observations)
    obs = {key: np.stack([o[key] for o in recorder.observations]) for key in ("xyz", "rgb", "state")} \
        if keep else {}
    return ConvertedEpisode(
        episode_id=episode_id,
        success=success,
        reason=reason,
        obs=obs,
        actions=np.stack(recorder.actions) if recorder.actions else np.zeros((0, 0), np.float32),
        step_success=np.asarray(recorder.success, dtype=bool),
        n_clipped=n_clipped,
        seconds=seconds,
        state_dim=int(first_obs["state"].shape[0]),
        points_per_obs=int(first_obs["xyz"].shape[0]),
        action_low=np.asarray(env.action_space.low, dtype=np.float32),
        action_high=np.asarray(env.action_space.high, dtype=np.float32),
        goal_cloud="target_points" in extra,
        goal_points=goal_points if "goal_pos" in extra else 0,
        state_layout=tuple(env.state_layout()),
        action_layout=tuple(env.action_layout()),
        kept_unsuccessful=keep and not success,
    )


def _failure_reason(recorder: StepRecorder, episode: Episode) -> str:
    if recorder.crashed:
        return "the simulation crashed during the converted replay"
    steps = np.flatnonzero(recorder.success)
    recorded = "the recorded demo succeeded" if episode.succeeded else "the recorded demo failed too"
    if len(steps) == 0:
        return f"converted replay never succeeds in {len(recorder.success)} steps ({recorded})"
    return (
        f"converted replay succeeds at step {steps[0]} but not at its last step "
        f"{len(recorder.success) - 1} ({recorded})"
    )


@dataclass
class ConversionSummary:
    """What a conversion did; printed by the CLI and returned to callers (tests, benchmark)."""

    out_dir: Path
    n_episodes: int = 0  # in the demo file
    n_converted: int = 0  # this run
    n_excluded: int = 0  # this run
    n_skipped: int = 0  # finished by an earlier run
    n_transitions: int = 0  # this run
    n_clipped_steps: int = 0
    worker_restarts: int = 0
    worker_crashes: list[str] = field(default_factory=list)
    lost_episodes: list[int] = field(default_factory=list)
    excluded: dict[int, str] = field(default_factory=dict)
    kept_unsuccessful: dict[int, str] = field(default_factory=dict)  # actors.record --keep-failed; why
    wall_seconds: float = 0.0
    startup_seconds: float = 0.0  # starting the workers' simulators, part of wall_seconds

    @property
    def transitions_per_second(self) -> float:
        return self.n_transitions / self.wall_seconds if self.wall_seconds > 0 else 0.0

    @property
    def replay_transitions_per_second(self) -> float:
        """Throughput once the workers are up: what more episodes would run at."""
        replay = self.wall_seconds - self.startup_seconds
        return self.n_transitions / replay if replay > 0 else 0.0


def source_name(h5_path: Path) -> str:
    """Names the demo file by content, so the split and the mixing check survive moving or renaming it."""
    digest = hashlib.sha256()
    with open(h5_path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return f"{h5_path.name}@sha256:{digest.hexdigest()[:16]}"


def convert(
    demos_path: str | Path,
    out_dir: str | Path,
    env: EnvConfig,
    *,
    workers: int = 2,
    address: str | None = None,
    transitions_per_shard: int = 4096,
    progress: bool = True,
    on_start: Callable[[int, int], None] | None = None,
    time_limit: float | None = DEFAULT_TIME_LIMIT_S,
) -> ConversionSummary:
    """Convert ``demos_path`` into shards in ``out_dir``, rendered and controlled as ``env`` says (demos
    of a task other than ``env.task`` are refused); see the module docstring.

    ``on_start(episode_id, worker_pid)`` is called as each episode is handed to a worker; a replay still
    running after ``time_limit`` seconds has its worker killed and runs again.
    Raises DemoError / ShardError / ConfigError / EnvError for bad input, before writing anything.
    """
    started = time.perf_counter()
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    out_dir = Path(out_dir)
    demos = open_demos(demos_path, expect_env_id=env.task)
    try:
        demos.validate()
        check_conversion(demos.control_mode, env.control_mode)
        env = dataclasses.replace(
            env, env_kwargs={k: v for k, v in demos.env_kwargs.items() if k not in _OWN_ENV_KWARGS})
        plan = ConversionPlan(env, source_mode=demos.control_mode)
        source = source_name(demos.h5_path)
        writer = resume_writer(out_dir, plan, source, transitions_per_shard)
        finished = writer.finished_episode_ids() if writer is not None else set()
        todo = sorted(e for e in demos.episode_ids if e not in finished)
        summary = ConversionSummary(out_dir, n_episodes=len(demos), n_skipped=len(demos) - len(todo))
        if todo:
            write_episodes(ConversionWorker, (plan,), "convert", todo, demos.episode, plan, source, writer,
                           summary, workers=workers, address=address,
                           transitions_per_shard=transitions_per_shard, progress=progress, on_start=on_start,
                           time_limit=time_limit)
        elif writer is not None:
            writer.close()  # nothing left: the manifest is marked complete (a run may have died at the end)
    finally:
        demos.close()
    summary.wall_seconds = time.perf_counter() - started
    return summary


def resume_writer(
    out_dir: Path, plan: ConversionPlan, source: str, transitions_per_shard: int
) -> DatasetWriter | None:
    """The writer of an earlier, possibly interrupted run in ``out_dir``, or None for a fresh folder.

    ShardError up front if that run used other settings. A shard renamed into place just before a crash,
    before any manifest was written, still says what it holds.
    """
    if (out_dir / MANIFEST_NAME).is_file():
        meta = open_dataset(out_dir, allow_incomplete=True).meta
    else:
        orphans = sorted(out_dir.glob("shard-*.msgpack")) if out_dir.is_dir() else []
        if not orphans:
            return None
        meta = DatasetMeta.from_dict(decode_shard(orphans[0].read_bytes(), orphans[0])[0]["meta"])
    asked = {"task": plan.env.task, "control_mode": plan.target_mode, "obs_frame": plan.env.obs_frame,
             "n_points": plan.env.n_points, "source": source}
    differing = [key for key, value in asked.items() if getattr(meta, key) != value]
    if (meta.goal_points > 0) != (plan.env.goal_points > 0):
        differing.append("goal_points")
    if differing:
        raise ShardError(
            f"{out_dir} already holds a conversion with other settings ({', '.join(differing)} differ); "
            "use another --out folder or delete it",
            out_dir / MANIFEST_NAME,
        )
    return DatasetWriter(out_dir, meta, transitions_per_shard=transitions_per_shard)


def write_episodes(worker_type: type, worker_args: tuple, method: str, todo: list[int],
                   payload: Callable[[int], Any] | None, plan: ConversionPlan, source: str,
                   writer: DatasetWriter | None, summary: ConversionSummary, *, workers: int,
                   address: str | None, transitions_per_shard: int, progress: bool,
                   on_start: Callable[[int, int], None] | None, time_limit: float | None) -> None:
    """Run ``method`` of ``worker_type`` actors on the episode ids ``todo`` and write what comes back.
    An episode still running after ``time_limit`` seconds has its worker killed and runs again.

    ``payload(episode_id)`` is what the method receives (the id itself without one). Episodes are
    written in id order, whatever order the workers finish in, so a run resumed after a hard kill gives
    the same bytes; one that stops on an error writes the finished episodes behind a gap too.
    """
    import ray
    from tqdm import tqdm

    connect_ray(address, num_cpus=workers)
    # Workers are the unit of parallelism: one software-rendering thread each (lavapipe would start one
    # per core in every worker; one thread gave 1.45x the throughput per worker on a loaded 2-core box).
    threads = {"LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
    worker_class = ray.remote(num_cpus=1, runtime_env={"env_vars": threads})(worker_type)
    pool = ActorPool(lambda: worker_class.remote(*worker_args), method, on_start=on_start,
                     item_time_limit=time_limit)
    out_dir = summary.out_dir
    waiting: dict[int, ConvertedEpisode] = {}
    order = iter(todo)
    next_id = next(order)
    bar = tqdm(total=summary.n_episodes, initial=summary.n_skipped, unit="episode",
               desc=f"{plan.env.task} -> {plan.target_mode}", disable=not progress)

    writing = False  # inside write(): a stop there leaves the writer in a state not to reuse

    def write(result: ConvertedEpisode) -> None:
        nonlocal writer, writing
        writing = True
        if writer is None:
            meta = DatasetMeta(
                task=plan.env.task, control_mode=plan.target_mode, obs_frame=plan.env.obs_frame,
                n_points=plan.env.n_points, state_dim=result.state_dim, action_dim=len(result.action_low),
                action_low=tuple(result.action_low), action_high=tuple(result.action_high),
                goal_cloud=result.goal_cloud, source=source, goal_points=result.goal_points,
                state_layout=result.state_layout, action_layout=result.action_layout,
            )
            writer = DatasetWriter(out_dir, meta, transitions_per_shard=transitions_per_shard)
        if result.kept:
            writer.add_episode(result.episode_id, result.obs, result.actions, result.step_success)
            summary.n_converted += 1
            summary.n_transitions += result.n_transitions
            if not result.success:
                summary.kept_unsuccessful[result.episode_id] = result.reason
        else:
            writer.exclude_episode(result.episode_id, result.reason)
            summary.excluded[result.episode_id] = result.reason
            summary.n_excluded += 1
        summary.n_clipped_steps += result.n_clipped
        writing = False

    def on_result(episode_id: int, result: ConvertedEpisode) -> None:
        nonlocal next_id
        waiting[episode_id] = result
        while next_id in waiting:
            write(waiting.pop(next_id))
            next_id = next(order, None)
        bar.set_postfix(kept=summary.n_converted, excluded=summary.n_excluded,
                        restarts=pool.report.restarts, transitions=summary.n_transitions, refresh=False)
        bar.update()

    def keep_finished(complete: bool) -> None:
        report = pool.report
        summary.worker_restarts = report.restarts
        summary.startup_seconds = report.startup_seconds
        summary.worker_crashes = list(report.crashes)
        summary.lost_episodes = sorted(report.gave_up)
        if writer is None:
            return
        for result in sorted(waiting.values(), key=lambda r: r.episode_id):  # behind a lost or unfinished one
            write(result)
        if complete and not summary.lost_episodes:
            writer.close()
        else:
            writer.flush()  # the manifest stays incomplete: a rerun does what is missing

    try:
        try:
            run_episodes(pool, workers, todo, on_result, payload=payload)
        finally:
            bar.close()
            pool.shutdown()
    except BaseException as stop:  # the pool failed, an error, Ctrl-C: keep every finished episode
        if not writing:
            try:
                keep_finished(complete=False)
            except Exception as exc:  # noqa: BLE001 - the stop's own error is the one to report
                stop.add_note(f"the finished episodes could not all be written: {exc}")
        raise
    keep_finished(complete=True)


def add_env_arguments(parser: argparse.ArgumentParser, control_modes: tuple[str, ...] | None = None) -> None:
    """The flags that say how training clouds are rendered and actions controlled, with EnvConfig's
    defaults (shared by actors.convert and actors.record)."""
    defaults = EnvConfig()
    parser.add_argument("--n-points", type=int, default=defaults.n_points,
                        help=f"points stored per cloud (default {defaults.n_points}); store more than the "
                        "policy uses (env.n_points) and the loader draws a fresh subset for every batch")
    parser.add_argument("--goal-points", type=int, default=defaults.goal_points,
                        help="points marking the goal position, appended to each cloud on tasks with a "
                        f"goal_pos (PickCube-v0); default {defaults.goal_points}")
    parser.add_argument("--frame", default=defaults.obs_frame, choices=["ee", "base", "world"],
                        help=f"observation frame of the clouds (default {defaults.obs_frame})")
    parser.add_argument("--control-mode", default=defaults.control_mode, choices=control_modes,
                        help=f"training control mode (default {defaults.control_mode})")
    parser.add_argument("--sim-device", default=defaults.sim_device, choices=["auto", "cpu", "cuda"],
                        help="simulator device (default auto: cuda if usable, else the CPU path)")


def env_from_arguments(args: argparse.Namespace, task: str) -> EnvConfig:
    """The EnvConfig of ``add_env_arguments``' flags for ``task``."""
    return EnvConfig(task=task, control_mode=args.control_mode, sim_device=args.sim_device,
                     n_points=args.n_points, obs_frame=args.frame, goal_points=args.goal_points,
                     level_dir=getattr(args, "level_dir", None))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m actors.convert",
        description="Replay ManiSkill2 demos (trajectory.h5 + .json, official or from actors.generate) on "
        "parallel Ray workers, converting actions into the training control mode and re-rendering processed "
        "point clouds, into msgpack shards with a manifest. Episodes whose converted replay fails are "
        "excluded and listed in the manifest. Rerun the same command to resume.",
        epilog="Ray: joins --address or $RAY_ADDRESS if given, else starts a local Ray (token auth on).",
    )
    parser.add_argument("--demos", required=True, help="demo file PATH/trajectory.h5 (its .json beside it)")
    parser.add_argument("--out", required=True, help="output folder for the shards and manifest.json")
    parser.add_argument("--workers", type=int, default=2, help="parallel workers, one simulator each")
    parser.add_argument("--task", default=None, help="expected env id; demos of another task are refused "
                        "(default: the demo file's env id)")
    add_env_arguments(parser)
    parser.add_argument("--level-dir", default=None, help="Pinch/Write level files (default: ManiSkill2's)")
    add_episode_time_limit_argument(parser)
    parser.add_argument("--address", default=None, help="Ray cluster (default $RAY_ADDRESS, else local)")
    return parser.parse_args(argv)


def demo_task(demos_path: str | Path) -> str:
    """The task the demos were recorded for, refused with a one-line error if this service cannot train it."""
    demos = open_demos(demos_path)
    try:
        if demos.env_id not in TASKS:
            raise ConfigError(f"{demos.h5_path}: demos of {demos.env_id}, which this service does not train")
        return demos.env_id
    finally:
        demos.close()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        env = env_from_arguments(args, args.task if args.task is not None else demo_task(args.demos))
        summary = convert(args.demos, args.out, env, workers=args.workers, address=args.address,
                          time_limit=episode_time_limit(args.episode_time_limit))
    except (DemoError, ShardError) as exc:
        raise ConfigError(str(exc)) from None
    except WorkItemError as exc:
        print(f"error: replay of episode {exc}; nothing recorded for it, rerun to resume", file=sys.stderr)
        return 1
    print_summary(summary)
    return 1 if summary.lost_episodes else 0


def print_summary(summary: ConversionSummary, done: str = "converted") -> None:
    print(
        f"{done} {summary.n_converted} episodes ({summary.n_transitions} transitions, "
        f"{summary.transitions_per_second:.1f}/s), excluded {summary.n_excluded}, skipped "
        f"{summary.n_skipped} finished earlier, of {summary.n_episodes}; clipped steps "
        f"{summary.n_clipped_steps}; worker restarts {summary.worker_restarts}; "
        f"{summary.wall_seconds:.0f} s -> {summary.out_dir}",
        flush=True,
    )
    for episode_id, reason in sorted(summary.excluded.items()):
        print(f"  excluded episode {episode_id}: {reason}", flush=True)
    for episode_id, reason in sorted(summary.kept_unsuccessful.items()):
        print(f"  kept unsuccessful episode {episode_id} (--keep-failed): {reason}", flush=True)
    for crash in summary.worker_crashes:
        print(f"  restarted after: {crash}", flush=True)
    if summary.lost_episodes:
        print(f"error: episodes {summary.lost_episodes} lost their worker on every attempt; the dataset is "
              "incomplete, rerun the same command to retry them", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(run_cli(main))

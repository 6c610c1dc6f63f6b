"""Training data for a run: open existing shards, or make them (generate demos, convert) when missing."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from common.config import ConfigError
from common.data.loader import LoaderConfig, ShardBatchSource
from common.data.shards import open_dataset
from common.envs import EnvConfig

if TYPE_CHECKING:
    from learner.config import DataSection

logger = logging.getLogger(__name__)


def _run_step(description: str, command: list[str]) -> None:
    logger.info("%s: %s", description, " ".join(command))
    print(f"[learner] {description}", flush=True)
    result = subprocess.run(command)
    if result.returncode != 0:
        raise RuntimeError(f"{description} failed (exit code {result.returncode}): {' '.join(command)}")


def ensure_shards(env: EnvConfig, shards: str, demos: str, generate_episodes: int, workers: int,
                  ray_address: str | None, stored_points_factor: int = 1) -> Path:
    """Shards for ``env`` at ``shards``; converted from ``demos`` (generated first if allowed) if absent."""
    shard_dir = Path(shards)
    if (shard_dir / "manifest.json").is_file():
        return shard_dir
    demo_path = Path(demos)
    address = ["--address", ray_address] if ray_address else []
    if not demo_path.is_file():
        if demo_path.name != "trajectory.h5":
            raise ConfigError(f"data.demos: {demo_path} must be named trajectory.h5 (what actors.generate "
                              "writes) to be generated; point it at DIR/trajectory.h5")
        if generate_episodes <= 0:
            raise ConfigError(f"data.shards: {shard_dir} has no manifest.json and data.demos {demo_path} "
                              "does not exist; convert demos first or set data.generate_episodes > 0")
        _run_step(f"generating {generate_episodes} scripted {env.task} demos into {demo_path.parent}", [
            sys.executable, "-m", "actors.generate", "--task", env.task, "--episodes", str(generate_episodes),
            "--workers", str(workers), "--out", str(demo_path.parent), "--sim-device", env.sim_device,
            *address])
    _run_step(f"converting {demo_path} into shards at {shard_dir}", [
        sys.executable, "-m", "actors.convert", "--demos", str(demo_path), "--out", str(shard_dir),
        "--workers", str(workers), "--task", env.task, "--n-points", str(env.n_points * stored_points_factor),
        "--goal-points", str(env.goal_points), "--frame", env.obs_frame, "--control-mode", env.control_mode,
        *address])
    return shard_dir


def check_training_shards(env: EnvConfig, shard_dir: Path, verify: bool = False) -> None:
    """ConfigError unless the shards were made for this env's task, mode, frame and points; with
    ``verify``, ShardError unless every shard reads back intact (run before a run directory is made).

    Shards may store more points per cloud than env.n_points (the loader resamples), and goal points
    the env does not ask for (the loader drops them).
    """
    dataset = open_dataset(shard_dir)
    meta = dataset.meta
    expected = {"task": env.task, "control_mode": env.control_mode, "obs_frame": env.obs_frame}
    for key, value in expected.items():
        if getattr(meta, key) != value:
            raise ConfigError(f"env.{key}: {value!r} does not match the shards "
                              f"in {shard_dir} ({key} = {getattr(meta, key)!r}); convert demos for this "
                              "setting or point data.shards elsewhere")
    if meta.n_points < env.n_points:
        raise ConfigError(f"env.n_points: {env.n_points} is more than the shards in {shard_dir} store "
                          f"({meta.n_points}); convert with --n-points {env.n_points} or more")
    goal_points = env.effective_goal_points
    if goal_points and goal_points != meta.goal_points:
        raise ConfigError(f"env.goal_points: {goal_points} does not match the shards in {shard_dir} "
                          f"(goal_points = {meta.goal_points}); convert with --goal-points {goal_points}, "
                          "or set env.goal_points=0")
    if verify:
        dataset.verify()


def open_training_source(env: EnvConfig, shard_dir: Path, seed: int, data: DataSection) -> ShardBatchSource:
    """The loader over shards that ``check_training_shards`` accepts for this env."""
    check_training_shards(env, shard_dir)
    goal_points = env.effective_goal_points
    config = LoaderConfig(val_fraction=data.val_fraction, split_seed=data.split_seed,
                          max_resident_transitions=data.max_resident_transitions, points=env.n_points,
                          goal_points=goal_points > 0, xyz_jitter=data.xyz_jitter)
    return ShardBatchSource([shard_dir], seed=seed, config=config)

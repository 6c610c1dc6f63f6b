"""Training data for a run: open existing shards, or make them (generate demos, convert) when missing."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from common.config import ConfigError
from common.data.loader import LoaderConfig, ShardBatchSource
from common.data.shards import MANIFEST_NAME, open_dataset
from common.envs import EnvConfig

if TYPE_CHECKING:
    from learner.config import DataSection

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShardRecipe:
    """How a run makes its missing shards: convert ``demos``, generating them first where
    ``generate_episodes`` says so."""

    env: EnvConfig
    shard_dir: Path
    demos: Path
    generate_episodes: int
    stored_points: int
    generate_seed: int = 0


def missing_shards(env: EnvConfig, shards: str, demos: str, generate_episodes: int,
                   stored_points_factor: int = 1, generate_seed: int = 0,
                   evaluation_seeds: range = range(0)) -> ShardRecipe | None:
    """None where ``shards`` holds a dataset; else how to make it, after checking that it can be made
    (nothing is started or written here, so a refusal comes before Ray and the run directory). Demos to
    generate must not share a seed with ``evaluation_seeds``: the policy would be scored on its own
    training episodes."""
    shard_dir = Path(shards)
    if (shard_dir / MANIFEST_NAME).is_file():
        return None
    demo_path = Path(demos)
    if not demo_path.is_file():
        if demo_path.name != "trajectory.h5":
            raise ConfigError(f"data.demos: {demo_path} must be named trajectory.h5 (what actors.generate "
                              "writes) to be generated; point it at DIR/trajectory.h5")
        if generate_episodes <= 0:
            raise ConfigError(f"data.shards: {shard_dir} has no {MANIFEST_NAME} and data.demos {demo_path} "
                              "does not exist; convert demos first or set data.generate_episodes > 0")
    to_generate = generate_episodes if not demo_path.is_file() else 0
    demo_seeds = range(generate_seed, generate_seed + to_generate)
    if max(demo_seeds.start, evaluation_seeds.start) < min(demo_seeds.stop, evaluation_seeds.stop):
        raise ConfigError(f"data.generate_seed: demo seeds {demo_seeds.start}-{demo_seeds.stop - 1} overlap "
                          f"the evaluation seeds {evaluation_seeds.start}-{evaluation_seeds.stop - 1} "
                          "(eval.seed_base); move one of them")
    return ShardRecipe(env, shard_dir, demo_path, to_generate, env.n_points * stored_points_factor,
                       generate_seed)


def make_shards(recipe: ShardRecipe, workers: int, ray_address: str | None) -> None:
    """Generate (where asked) and convert in this process, on the Ray cluster it is connected to."""
    from actors.convert import convert, print_summary
    from actors.generate import generate

    env = recipe.env
    if recipe.generate_episodes:
        first, last = recipe.generate_seed, recipe.generate_seed + recipe.generate_episodes - 1
        print(f"[learner] generating {recipe.generate_episodes} scripted {env.task} demos (seeds "
              f"{first}-{last}) into {recipe.demos.parent}", flush=True)
        report = generate(env.task, recipe.generate_episodes, recipe.demos.parent, seed=first,
                          workers=workers, sim_device=env.sim_device, address=ray_address)
        if report["gave_up"]:
            raise RuntimeError(f"generating demos into {recipe.demos.parent}: the workers of seeds "
                               f"{report['gave_up']} kept dying; rerun to resume")
        if not report["n_kept"]:
            raise RuntimeError(f"generating demos into {recipe.demos.parent}: the expert succeeded in no "
                               "episode, so there is nothing to train on")
        print(f"[learner] expert success {report['n_success']}/{report['n_episodes']}", flush=True)
    print(f"[learner] converting {recipe.demos} into shards at {recipe.shard_dir}", flush=True)
    summary = convert(recipe.demos, recipe.shard_dir, replace(env, n_points=recipe.stored_points),
                      workers=workers, address=ray_address)
    print_summary(summary)
    if summary.lost_episodes:
        raise RuntimeError(f"converting {recipe.demos} lost episodes {summary.lost_episodes}; rerun to "
                           "resume")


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


def open_training_source(env: EnvConfig, shard_dir: Path, seed: int, data: DataSection,
                         action_chunk: int = 1) -> ShardBatchSource:
    """The loader over shards that ``check_training_shards`` accepts for this env, with the policy's
    action chunk."""
    check_training_shards(env, shard_dir)
    goal_points = env.effective_goal_points
    config = LoaderConfig(val_fraction=data.val_fraction, split_seed=data.split_seed,
                          max_resident_transitions=data.max_resident_transitions, points=env.n_points,
                          goal_points=goal_points > 0, xyz_jitter=data.xyz_jitter,
                          resample_points=data.resample_points, action_chunk=action_chunk)
    return ShardBatchSource([shard_dir], seed=seed, config=config)

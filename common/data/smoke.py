"""Shards of random-action episodes from the real simulator, for smoke tests and benchmarks.

They go through the same env, observation processing and shard writer as converted demos, so they
exercise the loader, trainer, evaluator and controller end to end; they teach a policy nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.data.shards import DatasetMeta, DatasetWriter, stack_observations
from common.envs import EnvConfig, make_env


def write_random_action_shards(out_dir: str | Path, env_config: EnvConfig, episodes: int = 4,
                               steps: int = 20) -> Path:
    """Roll ``episodes`` seeded random-action episodes of ``steps`` steps into a dataset at ``out_dir``."""
    env = make_env(env_config)
    writer = None
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=episode)
            env.action_space.seed(episode)
            observations, actions, successes = [], [], []
            for _ in range(steps):
                action = env.action_space.sample()
                observations.append(obs)
                actions.append(action)
                obs, _, _, _, info = env.step(action)
                successes.append(bool(info["success"]))
            if writer is None:
                goal_points = env_config.effective_goal_points
                meta = DatasetMeta(task=env_config.task, control_mode=env_config.control_mode,
                                   obs_frame=env_config.obs_frame, n_points=env_config.n_points,
                                   state_dim=obs["state"].shape[0], action_dim=env.action_space.shape[0],
                                   action_low=tuple(float(x) for x in env.action_space.low),
                                   action_high=tuple(float(x) for x in env.action_space.high),
                                   goal_cloud=obs["xyz"].shape[0] - goal_points > env_config.n_points,
                                   source="random-actions", goal_points=goal_points,
                                   state_layout=tuple(env.state_layout()),
                                   action_layout=tuple(env.action_layout()))
                writer = DatasetWriter(out_dir, meta)
            writer.add_episode(episode, stack_observations(observations), np.array(actions),
                               np.array(successes))
        writer.close()
    finally:
        env.close()
    return Path(out_dir)

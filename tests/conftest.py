"""Shared fixtures: one real local Ray cluster per test session (token auth on, as Ray 2.61 defaults)."""

import pytest


@pytest.fixture(scope="session")
def ray_cluster():
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def canary_shards(tmp_path_factory):
    """Shards of PickCube-v0 random-action episodes, processed like real demos (256 points, ee frame).

    They exercise the service (loader, trainer, evaluator, controller), not learning.
    """
    import numpy as np

    from common.data.shards import DatasetMeta, DatasetWriter, stack_observations
    from common.envs import make_env

    out = tmp_path_factory.mktemp("canary") / "shards"
    env = make_env(task="PickCube-v0", sim_device="cpu", n_points=256)
    writer = None
    try:
        for episode in range(4):
            obs, _ = env.reset(seed=episode)
            env.action_space.seed(episode)
            observations, actions, successes = [], [], []
            for _ in range(20):
                action = env.action_space.sample()
                observations.append(obs)
                actions.append(action)
                obs, _, _, _, info = env.step(action)
                successes.append(bool(info["success"]))
            if writer is None:
                meta = DatasetMeta(task="PickCube-v0", control_mode="pd_joint_delta_pos", obs_frame="ee",
                                   n_points=256, state_dim=obs["state"].shape[0], action_dim=8,
                                   action_low=tuple(float(x) for x in env.action_space.low),
                                   action_high=tuple(float(x) for x in env.action_space.high),
                                   source="random-actions")
                writer = DatasetWriter(out, meta)
            writer.add_episode(episode, stack_observations(observations), np.array(actions),
                               np.array(successes))
        writer.close()
    finally:
        env.close()
    return out

"""Shared fixtures: one real local Ray cluster per test session (token auth on, as Ray 2.61 defaults)."""

import pytest


@pytest.fixture(scope="session")
def ray_cluster():
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()

"""Connecting to Ray, the same way for generation, conversion, evaluation and the learner.

The actor pool that runs episodes on the cluster is ``actors.pool``.
"""

from __future__ import annotations

import os

WORKER_NICENESS_VARIABLE = "RAY_worker_niceness"  # read by the raylet when it starts workers


def connect_ray(address: str | None, num_cpus: int | None = None, dashboard: bool = False,
                log_to_driver: bool = False) -> None:
    """Join ``address`` (or $RAY_ADDRESS), else start a local Ray; token authentication stays on.

    Reuses a Ray already initialised in this process (tests, a caller that connected itself). A local
    Ray started with ``dashboard`` serves it on 127.0.0.1; its dashboard process also writes Ray's
    metrics service-discovery file for Prometheus.

    A local Ray's workers run at the driver's priority (Ray's default is niceness 15): on a small CPU
    machine the learner's torch threads otherwise starve the env actors, measured on 2 cores as 5 % of a
    core each against two learners, and evaluations arrive only after training ends. A cluster's nodes
    keep their own setting; ``RAY_worker_niceness`` set by the user wins.
    """
    import ray

    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    cache = os.environ.get("GP2E_CACHE_DIR")
    runtime_env = {"env_vars": {"GP2E_CACHE_DIR": cache}} if cache else None
    if address:
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=log_to_driver)
    else:
        os.environ.setdefault(WORKER_NICENESS_VARIABLE, "0")
        ray.init(num_cpus=num_cpus, include_dashboard=dashboard, dashboard_host="127.0.0.1",
                 runtime_env=runtime_env, log_to_driver=log_to_driver)

"""Shared fixtures: one real local Ray cluster per test session (token auth on, as Ray 2.61 defaults),
the canary shards, and single-threaded torch for modules of tiny tensors."""

import os

import pytest

ALONGSIDE_FILES = ("tests/test_data_parallel.py", "tests/test_soft_body_tasks.py", "tests/test_gpu_path.py")


def pytest_xdist_make_scheduler(config, log):
    """Two pytest workers (``-n 2`` in pyproject.toml): the files in ALONGSIDE_FILES run on one, every
    other test runs on the other in its usual order, one at a time as before.

    Those files hold the soft-body tasks through learner.main (an expert demo per task recorded into
    shards: Hang-v0 160 steps, Excavate-v0 156, Pour-v0 230, at 2.5-7 s a step), the data-parallel runs
    (three short learner runs, each on a Ray of its own) and the CUDA build check (about 1.5 minutes):
    beside the rest they do not add their length to the suite's, and the rest keeps its
    one-test-at-a-time load on its Ray cluster. The Fill-v0 expert test (a single-core simulation of
    about 10 minutes) runs on the other side to even the two out. The Hang-v0 test generated its demo and
    then converted it, two simulations, until the Pour-v0 test came: recording it instead pays for most
    of Pour's one simulation.
    (xdist's own ``loadgroup`` cannot do this under pytest 9, whose node ids it can no longer rename.)
    """
    from xdist.scheduler import LoadScopeScheduling

    class AlongsideScheduling(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return "alongside" if nodeid.split("::")[0] in ALONGSIDE_FILES else "in-order"

    return AlongsideScheduling(config, log)


@pytest.fixture(scope="module")
def single_thread():
    """Tiny tensors gain nothing from threads, and a busy machine makes OpenMP barriers very slow.
    A module opts in with ``pytestmark = pytest.mark.usefixtures("single_thread")``."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def ray_cluster():
    """Its workers run at the test's priority, as ``connect_ray`` starts them: at Ray's default niceness 15
    an env actor beside another CPU-heavy job got a few percent of a core and a 300 s wait timed out."""
    import ray

    from actors.ray_work import WORKER_NICENESS_VARIABLE

    if not ray.is_initialized():
        # Read by the raylet as it starts; set only for that, so no later test's subprocess inherits it.
        before = os.environ.get(WORKER_NICENESS_VARIABLE)
        os.environ.setdefault(WORKER_NICENESS_VARIABLE, "0")
        try:
            ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False)
        finally:
            if before is None:
                del os.environ[WORKER_NICENESS_VARIABLE]
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def canary_shards(tmp_path_factory):
    """Shards of PickCube-v0 random-action episodes, processed like real demos with the quickstart's env
    (256 points, ee frame, 50 goal points; state and action layouts, so qvel can be dropped).

    They exercise the service (loader, trainer, evaluator, controller), not learning.
    """
    import dataclasses

    from common.data.smoke import write_random_action_shards
    from learner.config import RunConfig

    out = tmp_path_factory.mktemp("canary") / "shards"
    return write_random_action_shards(out, dataclasses.replace(RunConfig().env, sim_device="cpu"))

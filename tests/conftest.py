"""Shared fixtures: one real local Ray cluster per test session (token auth on, as Ray 2.61 defaults),
the canary shards, and single-threaded torch for modules of tiny tensors."""

import os

import pytest

RECORDED_DEMO_TEST = "tests/test_soft_body_tasks.py::test_a_soft_body_task_trains_from_a_recorded_expert_demo"
# Work units that may run beside the in-order tests, longest first (seconds in a suite run on 2 cores,
# whose in-order tests took about 2,100 s): the Fill-v0 demo generated and converted (474), the first 30
# steps of the Pour-v0, Excavate-v0 and Hang-v0 demos recorded into shards and trained through
# learner.main (387, 284, about 250), the data-parallel runs between them (300, three short learner runs,
# each on a Ray of its own), the env checks of every task (about 160), the CUDA build check (95) and the
# rest of the soft-body file (18, IK plans, no physics). A node id belongs to the first unit it starts
# with.
ALONGSIDE_UNITS = (
    "tests/test_fill_expert.py", f"{RECORDED_DEMO_TEST}[Pour-v0]", "tests/test_data_parallel.py",
    f"{RECORDED_DEMO_TEST}[Excavate-v0]", f"{RECORDED_DEMO_TEST}[Hang-v0]", "tests/test_envs.py",
    "tests/test_gpu_path.py", "tests/test_soft_body_tasks.py",
)
IN_ORDER = "in-order"
UNIT_RANK = {unit: rank for rank, unit in enumerate((IN_ORDER, *ALONGSIDE_UNITS))}


def pytest_xdist_make_scheduler(config, log):
    """Two pytest workers (``-n 2`` in pyproject.toml): every test outside ALONGSIDE_UNITS runs in its
    usual order on the first, one at a time on its Ray cluster as before; the second takes the
    alongside units longest first, and the first takes whatever units are left once its own tests are
    done.

    The units are one test each, or one file, and a worker holds at most one test queued behind the
    one it runs (xdist's own scope scheduling queues up to three), so the side that finishes early
    still finds work. Long units first, short ones last, so the two sides end close together.
    (xdist's own ``loadgroup`` cannot do this under pytest 9, whose node ids it can no longer rename.)
    """
    from xdist.scheduler import LoadScopeScheduling

    class AlongsideScheduling(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return next((unit for unit in ALONGSIDE_UNITS if nodeid.startswith(unit)), IN_ORDER)

        def _assign_work_unit(self, node) -> None:
            """The in-order unit goes first (to the first worker), then the alongside units longest
            first, whatever order collection put them in."""
            self.workqueue.move_to_end(min(self.workqueue, key=UNIT_RANK.__getitem__), last=False)
            super()._assign_work_unit(node)

        def _reschedule(self, node) -> None:
            if node.shutting_down:
                return
            if not self.workqueue:
                node.shutdown()
            elif self._pending_of(self.assigned_work[node]) <= 1:
                self._assign_work_unit(node)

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

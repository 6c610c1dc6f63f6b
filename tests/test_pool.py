"""The actor pool's fault model, and the evaluator on it, with the in-process backend (no Ray).

The same code runs on real Ray actors in test_convert.py (a killed conversion worker) and
test_evaluator.py (killed env actors); here each rule gets a fast test of its own.
"""

from __future__ import annotations

import math
import time

import pytest

from actors.pool import (
    ActorPool,
    InProcessBackend,
    PoolWorker,
    RayBackend,
    WorkerDied,
    WorkersKeepDying,
    WorkerStartError,
    WorkItemError,
    run_episodes,
)
from common.contracts import WeightsVersion
from evaluator.config import EvalConfig
from evaluator.service import Evaluator, EvaluatorError


class Crashes:
    """How often each item kills the worker that runs it, how often starts die, after which items the
    worker dies while idle, and from which worker on every new one dies right after starting."""

    def __init__(self, items=None, starts=0, idle_after=(), dead_from_worker=math.inf):
        self.items = dict(items or {})
        self.starts = starts
        self.dead_from_worker = dead_from_worker
        self.idle_after = set(idle_after)
        self.runs = []
        self.created = 0


class FlakyWorker(PoolWorker):
    """A worker whose process "dies" (raises WorkerDied) as ``crashes`` says."""

    def __init__(self, crashes: Crashes, start_error: str | None = None):
        self.crashes = crashes
        self.start_error = start_error
        crashes.created += 1
        self.process = 1000 + crashes.created
        self.dead = False

    def start(self):
        if self.crashes.starts > 0:
            self.crashes.starts -= 1
            raise WorkerDied("killed while starting")
        if self.process - 1000 >= self.crashes.dead_from_worker:
            self.dead = True  # came up, then died before its first item
        return self.process, self.start_error

    def pid(self):
        self._raise_if_dead()
        return self.process

    def _raise_if_dead(self):
        if self.dead:
            raise WorkerDied("the process is gone")

    def run(self, item):
        self._raise_if_dead()
        self.crashes.runs.append(item)
        if item in self.crashes.idle_after:
            self.crashes.idle_after.discard(item)
            self.dead = True  # dies after returning this item, before it gets the next
        if self.crashes.items.get(item, 0) > 0:
            self.crashes.items[item] -= 1
            raise WorkerDied(f"segfault on {item}")
        if item == "bad":
            raise ValueError("no such episode")
        return item * 10


def run(items, crashes, workers=2, **pool_options):
    pool = ActorPool(lambda: FlakyWorker(crashes), "run", backend=InProcessBackend(), **pool_options)
    results = {}
    report = run_episodes(pool, workers, items, results.__setitem__)
    return results, report


def test_every_item_runs_once_and_a_death_reruns_only_its_item():
    crashes = Crashes(items={3: 1, 5: 2})
    results, report = run(list(range(8)), crashes)
    assert results == {item: item * 10 for item in range(8)}
    assert sorted(crashes.runs) == sorted(list(range(8)) + [3, 5, 5])
    assert report.restarts == 3 and len(report.crashes) == 3 and not report.gave_up
    assert "died on 5: segfault on 5" in report.crashes[-1]
    assert crashes.created == 2 + 3  # each death got a fresh worker


def test_an_item_that_kills_every_attempt_is_given_up_and_the_rest_still_run():
    crashes = Crashes(items={2: 99})
    results, report = run(list(range(5)), crashes, workers=1, max_attempts=3)
    assert results == {0: 0, 1: 10, 3: 30, 4: 40}
    assert report.gave_up == [2] and report.restarts == 3 and crashes.runs.count(2) == 3


def test_a_worker_that_died_while_idle_is_replaced_without_charging_the_next_item_a_try():
    """Item 1 reaches a worker that died after item 0, then kills one worker itself: with two tries,
    charging it for the idle death as well would give it up."""
    crashes = Crashes(items={1: 1}, idle_after={0})
    results, report = run([0, 1, 2], crashes, workers=1, max_attempts=2)
    assert results == {0: 0, 1: 10, 2: 20} and not report.gave_up
    assert report.restarts == 2 and crashes.runs == [0, 1, 1, 2]
    assert "died while idle, before 1" in report.crashes[0]


def test_a_worker_that_keeps_dying_while_idle_fails_the_pool():
    crashes = Crashes(idle_after={0}, dead_from_worker=2)  # every replacement dies before its first item
    with pytest.raises(WorkersKeepDying, match="died 2 times while idle"):
        run([0, 1, 2, 3], crashes, workers=1, max_attempts=2)


def test_a_worker_that_keeps_dying_while_starting_fails_the_pool():
    with pytest.raises(WorkersKeepDying, match="died 3 times without finishing an item"):
        run([1, 2], Crashes(starts=99), workers=1, max_attempts=3)


def test_startup_time_is_when_every_first_actor_has_started():
    _, report = run(list(range(6)), Crashes(), workers=3)
    assert report.startup_seconds > 0


def test_a_worker_that_died_starting_twice_is_replaced_and_works():
    results, report = run([1, 2], Crashes(starts=2), workers=1, max_attempts=3)
    assert results == {1: 10, 2: 20} and report.restarts == 2


def test_a_simulator_that_cannot_be_created_is_a_start_error_with_its_reason():
    pool = ActorPool(lambda: FlakyWorker(Crashes(), start_error="Vulkan: no device"), "run",
                     backend=InProcessBackend())
    with pytest.raises(WorkerStartError, match="Vulkan: no device"):
        run_episodes(pool, 1, [1], lambda item, result: None)


def test_an_item_whose_method_raises_is_a_work_item_error_naming_it():
    with pytest.raises(WorkItemError, match="'bad': ValueError: no such episode"):
        run([1, "bad"], Crashes())


def test_dispatch_runs_no_further_ahead_of_the_oldest_unfinished_item_than_asked():
    prepared = []
    finished = []

    def payload(item):
        prepared.append(item)
        assert item < (min(set(range(20)) - set(finished)) + 3)
        return item

    pool = ActorPool(lambda: FlakyWorker(Crashes()), "run", backend=InProcessBackend())
    run_episodes(pool, 2, list(range(20)), lambda item, result: finished.append(item), payload=payload,
                 max_ahead=3)
    assert prepared == list(range(20)) and sorted(finished) == list(range(20))


class Late:
    """A call that answers ``delay`` seconds after it was made (math.inf: never)."""

    def __init__(self, call, delay):
        self.call, self.ready_at = call, time.monotonic() + delay


class SlowBackend(InProcessBackend):
    """In-process actors whose calls answer late, or never, as ``delays(method, arguments)`` says in
    seconds (0: at once); the processes of killed actors are kept."""

    def __init__(self, delays):
        self.delays = delays
        self.killed = []

    def call(self, actor, method, arguments):
        delay = self.delays(method, arguments)
        made = super().call(actor, method, arguments) if delay < math.inf else None
        return Late(made, delay) if delay else made

    def wait(self, calls, timeout):
        give_up = time.monotonic() + (math.inf if timeout is None else timeout)
        while True:
            now = time.monotonic()
            answered = [call for call in calls if not isinstance(call, Late) or call.ready_at <= now]
            if answered or now >= give_up:
                return answered[:1]
            time.sleep(min(0.01, give_up - now))

    def result(self, call):
        return super().result(call.call if isinstance(call, Late) else call)

    def kill(self, actor):
        self.killed.append(actor.process)


def late_on(methods, item, times, seconds=math.inf):
    """A ``delays`` rule: the first ``times`` calls of each of ``methods`` on ``item`` (any, for start and
    pid) answer ``seconds`` late."""
    left = dict.fromkeys(methods, times)

    def delays(method, arguments):
        if method not in left or (method == "run" and arguments != (item,)) or left[method] == 0:
            return 0
        left[method] -= 1
        return seconds

    return delays


def run_slow(items, delays, workers=1, **pool_options):
    crashes = Crashes()
    backend = SlowBackend(delays)
    pool = ActorPool(lambda: FlakyWorker(crashes), "run", backend=backend, **pool_options)
    results = {}
    report = run_episodes(pool, workers, items, results.__setitem__)
    return results, report, backend


def test_an_item_that_hangs_past_its_time_limit_has_its_actor_killed_and_runs_again_on_a_fresh_one():
    results, report, backend = run_slow([0, 1, 2], late_on(["run"], 1, times=1), item_time_limit=0.05)
    assert results == {0: 0, 1: 10, 2: 20} and not report.gave_up
    assert report.restarts == 1 and backend.killed[0] == 1001  # the first worker, which hung on item 1
    assert "died on 1: no answer within its 0.05 s time limit, so taken for hung" in report.crashes[0]


def test_a_start_that_hangs_past_its_time_limit_is_a_death_and_the_replacement_does_the_work():
    results, report, backend = run_slow([0, 1], late_on(["start"], None, times=1), start_time_limit=0.05)
    assert results == {0: 0, 1: 10} and report.restarts == 1 and backend.killed[0] == 1001
    assert "died on its start: no answer within its 0.05 s" in report.crashes[0]


def test_an_item_that_hangs_on_every_attempt_is_given_up_and_the_rest_still_run():
    results, report, _ = run_slow([0, 1, 2], late_on(["run"], 1, times=99), item_time_limit=0.05,
                                  max_attempts=2)
    assert results == {0: 0, 2: 20} and report.gave_up == [1] and report.restarts == 2


def test_an_actor_waiting_for_room_on_the_cluster_is_not_taken_for_hung():
    """The first actor comes up 0.3 s late (its pid call, and so its start, wait for resources): a
    start's clock runs from then, so the 0.1 s start limit does not kill it."""
    results, report, backend = run_slow([0, 1], late_on(["pid", "start"], None, times=1, seconds=0.3),
                                        start_time_limit=0.1)
    assert results == {0: 0, 1: 10} and report.restarts == 0 and not backend.killed


def test_an_answered_call_is_not_killed_while_another_is_collected_first():
    """Both items answer at once, but the owner is slow (on_start takes 0.1 s) and collect returns one
    call at a time: the one not yet collected is past its 0.05 s limit, and it is a result, not a hang."""
    results, report, _ = run_slow([0, 1], late_on([], None, times=0), workers=2, item_time_limit=0.05,
                                  on_start=lambda item, pid: time.sleep(0.1))
    assert results == {0: 0, 1: 10} and report.restarts == 0


def test_results_that_answered_before_the_death_that_fails_the_pool_are_handed_over_first():
    """Worker 1 dies after item 0, so item 2's call finds it dead, a death that fails the pool
    (max_attempts=1). Item 3 has already answered on worker 2 by then (in-process calls run when they are
    made, and a collect takes one call): its result still reaches on_result, then the failure comes."""
    crashes = Crashes(idle_after={0})
    results = {}
    pool = ActorPool(lambda: FlakyWorker(crashes), "run", backend=InProcessBackend(), max_attempts=1)
    with pytest.raises(WorkersKeepDying, match="died 1 times while idle"):
        run_episodes(pool, 2, [0, 1, 2, 3], results.__setitem__)
    assert results == {0: 0, 1: 10, 3: 30}


def test_a_failure_found_with_the_last_result_is_still_raised():
    """Item 1 kills its only attempt on worker 1, whose replacement cannot create its simulator. The
    collect that finds that also gathers item 0, the last one, from worker 2: run_episodes hands item 0
    over, then raises."""
    crashes = Crashes(items={1: 1})
    results = {}

    def make_worker():
        return FlakyWorker(crashes, start_error="Vulkan: no device" if crashes.created >= 2 else None)

    pool = ActorPool(make_worker, "run", backend=InProcessBackend(), max_attempts=1)
    with pytest.raises(WorkerStartError, match="no device"):
        run_episodes(pool, 2, [1, 2, 0], results.__setitem__)
    assert results == {2: 20, 0: 0} and pool.report.gave_up == [1]


def test_a_time_limit_too_long_for_rays_millisecond_timeout_still_waits(ray_cluster):
    """Ray counts a wait's timeout in milliseconds in a C long: 1e16 s overflowed it before the backend
    bounded each wait (``--episode-time-limit 1e16`` crashed the first collect)."""
    answered = ray_cluster.put(1)
    assert RayBackend().wait([answered], 1e16) == [answered]


def test_a_time_limit_must_be_positive_or_none():
    with pytest.raises(ValueError, match="item_time_limit must be positive seconds or None, got 0"):
        ActorPool(lambda: None, "run", backend=InProcessBackend(), item_time_limit=0)


class ScriptedEvalWorker(PoolWorker):
    """An env actor without a simulator: episode ``seed`` succeeds when the seed is even."""

    def __init__(self, crashes: Crashes):
        self.crashes = crashes

    def start(self):
        return 1, None

    def run_episode(self, version, weights, seed):
        self.crashes.runs.append((version, seed))
        if self.crashes.items.get((version, seed), 0) > 0:
            self.crashes.items[(version, seed)] -= 1
            raise WorkerDied("killed")
        return {"seed": seed, "success": seed % 2 == 0, "steps": 3, "return": 1.0, "wall_seconds": 0.01,
                "version": version}


def in_process_evaluator(crashes: Crashes, **config):
    return Evaluator(EvalConfig(seed_base=10, **config), {"task": "PickCube-v0"}, None,
                     backend=InProcessBackend(), make_actor=lambda: ScriptedEvalWorker(crashes))


def test_evaluator_holds_every_seed_once_per_version_and_counts_deaths_per_version():
    crashes = Crashes(items={(2, 11): 2})
    evaluator = in_process_evaluator(crashes, episodes=4, num_actors=2, max_actor_restarts=2)
    try:
        evaluator.submit(WeightsVersion(1, 10, 1), {})
        evaluator.submit(WeightsVersion(2, 20, 1), {})
        summaries = {summary.version: summary for summary in evaluator.wait(timeout=60)}
    finally:
        evaluator.close()
    assert set(summaries) == {1, 2}
    for summary in summaries.values():
        assert sorted(result["seed"] for result in summary.results) == [10, 11, 12, 13]
        assert summary.successes == 2
    assert (summaries[1].actor_deaths, summaries[2].actor_deaths, evaluator.total_deaths) == (0, 2, 2)
    expected_runs = [(version, seed) for version in (1, 2) for seed in range(10, 14)] + [(2, 11)] * 2
    assert sorted(crashes.runs) == sorted(expected_runs)  # each seed once per version, plus the reruns


def test_an_evaluation_resumed_with_finished_seeds_plays_only_the_others_and_summarises_all():
    crashes = Crashes()
    played = []
    evaluator = Evaluator(EvalConfig(seed_base=10, episodes=4, num_actors=2), {"task": "PickCube-v0"}, None,
                          backend=InProcessBackend(), make_actor=lambda: ScriptedEvalWorker(crashes),
                          on_episode=lambda version, seed, result: played.append((version, seed)))
    kept = {seed: {"seed": seed, "success": True, "steps": 99, "return": 1.0, "wall_seconds": 0.01,
                   "version": 1} for seed in (11, 13)}
    try:
        evaluator.submit(WeightsVersion(1, 10, 1), {}, finished=kept)
        evaluator.submit(WeightsVersion(2, 10, 1), {}, seeds=[11, 13], finished=kept)
        summaries = {summary.version: summary for summary in evaluator.wait(timeout=60)}
    finally:
        evaluator.close()
    assert sorted(crashes.runs) == sorted(played) == [(1, 10), (1, 12)]
    assert [result["seed"] for result in summaries[1].results] == [10, 11, 12, 13]
    assert [result["steps"] for result in summaries[1].results] == [3, 99, 3, 99]
    assert (summaries[1].successes, summaries[2].successes) == (4, 2)  # even seeds succeed, 11 and 13 kept
    assert (evaluator.episodes_finished, evaluator.successes_finished) == (6, 6)
    assert (summaries[1].reused_episodes, summaries[2].reused_episodes) == (2, 2)
    assert summaries[2].episodes_per_second == 0.0  # nothing was played: no rate to claim


def test_evaluator_refuses_an_evaluation_without_distinct_seeds():
    evaluator = in_process_evaluator(Crashes(), episodes=2, num_actors=1)
    try:
        for seeds in ([], [3, 3]):
            with pytest.raises(ValueError, match="distinct seeds"):
                evaluator.submit(WeightsVersion(1, 10, 1), {}, seeds=seeds)
        assert evaluator.outstanding() == 0
    finally:
        evaluator.close()


def test_evaluator_fails_clearly_when_a_seed_keeps_killing_its_actor():
    crashes = Crashes(items={(1, 12): 99})
    evaluator = in_process_evaluator(crashes, episodes=4, num_actors=1, max_actor_restarts=1)
    try:
        evaluator.submit(WeightsVersion(1, 10, 1), {})
        with pytest.raises(EvaluatorError, match="died 2 times running seed 12 of version 1"):
            evaluator.wait(timeout=60)
    finally:
        evaluator.close()
    assert evaluator.total_deaths == 2


class SlowHistory:
    """An eval.jsonl appender on a slow disk: the append (with its fsync) takes a while."""

    def __init__(self):
        self.lines = []

    def append(self, record):
        time.sleep(0.5)
        self.lines.append(record)


def test_wait_returns_an_evaluation_whose_history_line_is_still_being_written():
    """The last result of a version arrives while wait() watches; its history line takes 0.5 s. wait()
    once saw "nothing outstanding, nothing queued" in between and returned without it (a CI failure)."""
    evaluator = in_process_evaluator(Crashes(), episodes=1, num_actors=1)
    evaluator._history = SlowHistory()
    try:
        evaluator.submit(WeightsVersion(1, 10, 1), {})
        (summary,) = evaluator.wait(timeout=60)
    finally:
        evaluator.close()
    assert summary.version == 1 and len(evaluator._history.lines) == 1


def test_evaluator_reports_progress_while_it_waits_and_in_a_log_at_most_every_tenth():
    from io import StringIO

    from common.progress import CountProgress

    evaluator = in_process_evaluator(Crashes(), episodes=20, num_actors=2)
    log = StringIO()
    progress = CountProgress(20, "[evaluator] PickCube-v0", "episode", stream=log, terminal=False)
    seen = []
    try:
        evaluator.submit(WeightsVersion(1, 10, 1), {})
        def show(done):
            seen.append(done)
            progress.update(done, f"{evaluator.successes_finished} succeeded")

        evaluator.wait(timeout=60, on_progress=show)
        show(evaluator.episodes_finished)
    finally:
        evaluator.close()
    lines = log.getvalue().splitlines()
    assert evaluator.episodes_finished == 20 and seen == sorted(seen)
    assert 1 <= len(lines) <= 10
    assert lines[-1].startswith("[evaluator] PickCube-v0: 20/20 episodes (10 succeeded), ")


def test_a_resumed_progress_counts_earlier_items_as_done_but_not_towards_the_eta(monkeypatch):
    from io import StringIO

    from common import progress as progress_module

    clock = iter([100.0, 110.0])  # started, then 10 s later
    monkeypatch.setattr(progress_module.time, "perf_counter", lambda: next(clock))
    log = StringIO()
    progress = progress_module.CountProgress(10, "[evaluator] Fill-v0", "episode", stream=log, terminal=False,
                                             initial=8)
    progress.update(9)
    assert log.getvalue().startswith("[evaluator] Fill-v0: 9/10 episodes, 0:10 elapsed, ETA 0:10")


def test_an_env_actor_loads_an_older_version_when_a_rerun_seed_needs_it():
    """A seed rerun after a death may land on an actor that already holds a newer version."""
    import numpy as np
    from test_evaluator import ENV_CONFIG, policy_spec_and_weights

    from actors.env_actor import EvalWorker

    spec, first = policy_spec_and_weights()
    second = {name: value + 1.0 for name, value in first.items()}
    worker = EvalWorker(ENV_CONFIG, spec)  # no start(): the env is not needed to load weights
    assert worker.load_weights(2, [second]) and worker.load_weights(1, [first])
    assert worker.version == 1 and not worker.load_weights(1, [second])
    name, value = next(iter(first.items()))
    np.testing.assert_array_equal(worker.policy.state_dict()[name].numpy(), value)

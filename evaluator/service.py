"""The asynchronous evaluator: weights versions in, success rates out, the learner never waits.

A background thread keeps every env actor busy with one episode at a time, drawn from a queue of
(version, seed) pairs; each version is evaluated on the same fixed seed list, so versions can be
compared pair by pair. The actors are an ``actors.pool.ActorPool``, with its fault model: a dead actor
is replaced and its episode runs again with the same seed, so every evaluation holds every seed exactly
once; deaths are counted, and a seed that killed its actor more than ``max_actor_restarts`` times (or an
actor that keeps dying) fails the evaluator with an error that says so, instead of retrying forever.
A version's ``actor_deaths`` are the deaths while its episodes ran; an actor that died idle (e.g.
between versions) counts in ``total_deaths`` only.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from actors.env_actor import ActorResources, make_eval_actor
from actors.pool import ActorPool, Died, Finished, RayBackend, WorkersKeepDying
from common import metrics
from common.contracts import Evaluation, PolicySpec, WeightsVersion
from common.jsonl import JsonlAppender
from common.stats import wilson_interval
from evaluator.config import EvalConfig

logger = logging.getLogger(__name__)


class EvaluatorError(RuntimeError):
    """Evaluation cannot go on (an env actor keeps dying)."""


@dataclass
class _Pending:
    weights: WeightsVersion
    seeds: list[int]
    submitted: float
    results: dict[int, dict[str, Any]] = field(default_factory=dict)
    deaths: int = 0
    reused: int = 0
    top_up: bool = False


class Evaluator:
    """Owns the env actor pool and the eval history file (``eval.jsonl``).

    ``backend`` and ``make_actor`` default to Ray and ``make_eval_actor``; tests pass the in-process
    backend and plain workers, which runs the same scheduling and fault handling without a cluster.
    """

    def __init__(self, config: EvalConfig, env_config: dict[str, Any], policy_spec: PolicySpec,
                 history_path: str | Path | None = None, *, backend: Any = None,
                 make_actor: Callable[[], Any] | None = None,
                 on_episode: Callable[[int, int, dict[str, Any]], None] | None = None):
        """``on_episode(version, seed, result)`` is called, from the scheduler thread, as each episode
        finishes (``evaluator.main`` keeps them on disk, so an interrupted evaluation resumes)."""
        self.config = config
        self.on_episode = on_episode
        self.env_config = env_config
        self.policy_spec = policy_spec
        self.history_path = Path(history_path) if history_path else None
        self._history = JsonlAppender(self.history_path) if self.history_path else None
        self.resources = ActorResources(config.actor_num_cpus, config.actor_num_gpus)
        self.backend = backend if backend is not None else RayBackend()
        if make_actor is None:
            def make_actor():
                return make_eval_actor(env_config, policy_spec, self.resources, config.max_episode_steps)
        self._pool = ActorPool(make_actor, "run_episode", max_attempts=config.max_actor_restarts + 1,
                               backend=self.backend, item_time_limit=config.episode_time_limit_s or None)
        self._lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._finished: queue.Queue[Evaluation] = queue.Queue()
        self._failure: BaseException | None = None
        self._reported_crashes = 0
        self.episodes_finished = 0
        self.successes_finished = 0  # of those episodes, for progress lines
        self._stop = threading.Event()
        self.grow(config.num_actors)
        self._thread = threading.Thread(target=self._run, name="evaluator", daemon=True)
        self._thread.start()

    @property
    def actors(self) -> list[Any]:
        return self._pool.actors

    @property
    def total_deaths(self) -> int:
        return self._pool.report.restarts

    def grow(self, count: int) -> None:
        """Add ``count`` env actors (e.g. after the cluster gained nodes)."""
        self._pool.grow(count)

    def grow_to_fit(self) -> int:
        """Add actors while the cluster has free resources for one, up to ``max_actors``; returns how many.

        Called by the learner between rounds, so a cluster that gains nodes gets more env actors.
        """
        limit = self.config.max_actors or self.config.num_actors
        added = 0
        while len(self.actors) < limit:
            free = self.backend.available_resources()
            needs = {"CPU": self.resources.num_cpus, "GPU": self.resources.num_gpus}
            if any(free.get(name, 0.0) < amount for name, amount in needs.items()):
                break
            self.grow(1)
            added += 1
            time.sleep(0.5)  # let the scheduler account for the new actor before looking again
        if added:
            logger.info("evaluator grew by %d env actor(s) to %d", added, len(self.actors))
        return added

    def submit(self, version: WeightsVersion, weights: dict[str, Any], seeds: list[int] | None = None,
               finished: Mapping[int, dict[str, Any]] | None = None, top_up: int = 0) -> None:
        """Queue an evaluation of ``weights`` (numpy state dict) on the fixed seed list (or ``seeds``);
        returns at once. ``finished`` holds the results of seeds an interrupted run already played: only
        the others are played, and the evaluation's summary covers all. ``top_up``: instead, play this
        many episodes on the top-up seeds, for a version whose evaluation is in (its record is marked)."""
        self._raise_failure()
        if top_up:
            seeds = self.config.top_up_seeds(top_up)
        seeds = list(seeds) if seeds is not None else self.config.seeds()
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"an evaluation needs distinct seeds, got {seeds}")
        known = {seed: result for seed, result in (finished or {}).items() if seed in seeds}
        reference = self.backend.share(weights)
        with self._lock:
            if version.version in self._pending:
                raise ValueError(f"version {version.version} is already being evaluated")
            self._pending[version.version] = _Pending(version, seeds, time.perf_counter(), dict(known),
                                                      reused=len(known), top_up=bool(top_up))
            self.episodes_finished += len(known)
            self.successes_finished += sum(bool(result["success"]) for result in known.values())
        if len(known) == len(seeds):
            self._complete(version.version)
        for seed in seeds:
            if seed not in known:
                self._pool.add((version.version, seed), (version.version, [reference], seed))

    def poll(self) -> list[Evaluation]:
        """Evaluations finished since the last call (never blocks); a failure of the evaluator is
        raised once those finished before it are handed over."""
        done = []
        while True:
            try:
                done.append(self._finished.get_nowait())
            except queue.Empty:
                break
        if not done:
            self._raise_failure()
        return done

    def outstanding(self) -> int:
        with self._lock:
            return len(self._pending)

    def wait(self, timeout: float | None = None,
             on_progress: Callable[[int], None] | None = None) -> list[Evaluation]:
        """Block until every submitted evaluation finished (or ``timeout`` seconds passed);
        ``on_progress(episodes finished so far)`` is called while it waits."""
        deadline = None if timeout is None else time.monotonic() + timeout
        done = []
        while self.outstanding() or not self._finished.empty():
            done.extend(self.poll())
            if on_progress is not None:
                on_progress(self.episodes_finished)
            if deadline is not None and time.monotonic() > deadline:
                break
            time.sleep(0.05)
        done.extend(self.poll())
        return done

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self._pool.shutdown()  # a scheduler thread still in collect() then fails, and says nothing

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise self._failure

    def _run(self) -> None:
        try:
            self._schedule()
            return
        except EvaluatorError as exc:
            failure = exc
        except WorkersKeepDying as exc:
            failure = EvaluatorError(f"{exc}; raise eval.max_actor_restarts "
                                     f"({self.config.max_actor_restarts}) if deaths are expected")
        except Exception as exc:
            failure = EvaluatorError(f"evaluator failed: {exc}")
        finally:
            self._report_crashes()  # the death that failed the pool too
        if self._stop.is_set():
            return  # close() shut the pool down under a collect() still running
        self._failure = failure
        logger.error("%s", failure)

    def _schedule(self) -> None:
        while not self._stop.is_set():
            self._pool.dispatch()
            events = self._pool.collect(timeout=0.2)
            self._report_crashes()
            for event in events:
                if isinstance(event, Finished):
                    self._record_result(*event.item, event.result)
                else:
                    self._record_death(event)

    def _report_crashes(self) -> None:
        crashes = self._pool.report.crashes[self._reported_crashes:]
        self._reported_crashes += len(crashes)
        for crash in crashes:
            metrics.ACTOR_RESTARTS.inc()
            logger.warning("env actor %s (restarted; limit %d deaths per seed)", crash,
                           self.config.max_actor_restarts)

    def _record_death(self, death: Died) -> None:
        version, seed = death.item
        with self._lock:
            self._pending[version].deaths += 1
        if death.given_up:
            raise EvaluatorError(
                f"env actors died {death.attempts} times running seed {seed} of version {version} (limit "
                f"max_actor_restarts={self.config.max_actor_restarts}); last error: {death.error}"
            )

    def _record_result(self, version: int, seed: int, result: dict[str, Any]) -> None:
        metrics.EVAL_EPISODES.inc()
        metrics.EPISODE_WALL_SECONDS.observe(result["wall_seconds"])
        with self._lock:
            self.episodes_finished += 1
            self.successes_finished += bool(result["success"])
            job = self._pending[version]
            job.results[seed] = result
            done = len(job.results) == len(job.seeds)
        if self.on_episode is not None:
            self.on_episode(version, seed, result)
        if done:
            self._complete(version)

    def _complete(self, version: int) -> None:
        with self._lock:
            job = self._pending[version]
        summary = summarise(job)
        self._append_history(summary)
        # Queued before it leaves the pending set, so "nothing outstanding and nothing queued" (how
        # wait() and the learner decide that every evaluation is in) never holds while one is in between.
        self._finished.put(summary)
        with self._lock:
            del self._pending[version]

    def _append_history(self, summary: Evaluation) -> None:
        if self._history is None:
            return
        self._history.append(summary.to_dict())


def summarise(job: _Pending) -> Evaluation:
    results = [job.results[seed] for seed in job.seeds]
    successes = sum(bool(result["success"]) for result in results)
    low, high = wilson_interval(successes, len(results))
    wall = time.perf_counter() - job.submitted
    played = len(results) - job.reused
    return Evaluation(
        version=job.weights.version, step=job.weights.step, stage=job.weights.stage, successes=successes,
        episodes=len(results),
        success_rate=successes / len(results), ci_low=low, ci_high=high, wall_seconds=wall,
        episodes_per_second=played / wall if wall > 0 else 0.0, actor_deaths=job.deaths,
        results=results, reused_episodes=job.reused, top_up_episodes=len(results) if job.top_up else 0,
    )

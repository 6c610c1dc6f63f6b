"""The asynchronous evaluator: weights versions in, success rates out, the learner never waits.

A background thread keeps every env actor busy with one episode at a time, drawn from a queue of
(version, seed) pairs; each version is evaluated on the same fixed seed list, so versions can be
compared pair by pair. When an actor dies mid-episode its episode goes back to the front of the
queue and runs again with the same seed on the restarted actor, so every evaluation holds every seed
exactly once. Deaths are counted; past ``max_restarts`` deaths of one actor the evaluator fails
with an error that says so, instead of retrying forever.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from actors.env_actor import ActorResources, make_eval_actor
from common import metrics
from common.contracts import Evaluation, PolicySpec, WeightsVersion
from common.jsonl import JsonlAppender
from evaluator.stats import wilson_interval

logger = logging.getLogger(__name__)


@dataclass
class EvalConfig:
    """The ``[eval]`` table."""

    episodes: int = 10
    eval_every: int = 1
    num_actors: int = 2
    actor_num_cpus: float = 1.0
    actor_num_gpus: float = 0.0
    max_actor_restarts: int = 3
    seed_base: int = 100_000
    max_episode_steps: int | None = None
    max_actors: int | None = None
    """Grow the pool up to this many actors while the cluster has room (None: stay at num_actors)."""

    def __post_init__(self):
        if self.max_actors is not None and self.max_actors < self.num_actors:
            raise ValueError(f"max_actors ({self.max_actors}) must be >= num_actors ({self.num_actors})")
        for name in ("episodes", "eval_every", "num_actors"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.max_actor_restarts < 0:
            raise ValueError(f"max_actor_restarts must be >= 0, got {self.max_actor_restarts}")
        if self.actor_num_cpus < 0 or self.actor_num_gpus < 0:
            raise ValueError(f"actor_num_cpus and actor_num_gpus must be >= 0, got {self.actor_num_cpus}, "
                             f"{self.actor_num_gpus}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be at least 1 (or unset), got {self.max_episode_steps}")
        if self.seed_base < 0:
            raise ValueError(f"seed_base must be >= 0, got {self.seed_base}")

    def seeds(self) -> list[int]:
        return [self.seed_base + index for index in range(self.episodes)]


class EvaluatorError(RuntimeError):
    """Evaluation cannot go on (an env actor keeps dying)."""


@dataclass
class _Pending:
    weights: WeightsVersion
    weights_ref: Any
    seeds: list[int]
    submitted: float
    results: dict[int, dict[str, Any]] = field(default_factory=dict)
    deaths: int = 0


class Evaluator:
    """Owns the env actor pool and the eval history file (``eval.jsonl``)."""

    def __init__(self, config: EvalConfig, env_config: dict[str, Any], policy_spec: PolicySpec,
                 history_path: str | Path | None = None):
        import ray

        self._ray = ray
        self.config = config
        self.env_config = env_config
        self.policy_spec = policy_spec
        self.history_path = Path(history_path) if history_path else None
        self._history = JsonlAppender(self.history_path) if self.history_path else None
        self.resources = ActorResources(config.actor_num_cpus, config.actor_num_gpus,
                                        config.max_actor_restarts)
        self.actors: list[Any] = []
        self.deaths: list[int] = []
        self._alive: list[bool] = []
        self.total_deaths = 0
        self._lock = threading.Lock()
        self._work: collections.deque[tuple[int, int]] = collections.deque()
        self._pending: dict[int, _Pending] = {}
        self._finished: queue.Queue[Evaluation] = queue.Queue()
        self._failure: BaseException | None = None
        self._stop = threading.Event()
        self.grow(config.num_actors)
        self._thread = threading.Thread(target=self._run, name="evaluator", daemon=True)
        self._thread.start()

    def grow(self, count: int) -> None:
        """Add ``count`` env actors (e.g. after the cluster gained nodes)."""
        with self._lock:
            for _ in range(count):
                self.actors.append(make_eval_actor(self.env_config, self.policy_spec, self.resources,
                                                   self.config.max_episode_steps))
                self.deaths.append(0)
                self._alive.append(True)

    def grow_to_fit(self) -> int:
        """Add actors while the cluster has free resources for one, up to ``max_actors``; returns how many.

        Called by the learner between rounds, so a cluster that gains nodes gets more env actors.
        """
        limit = self.config.max_actors or self.config.num_actors
        added = 0
        while len(self.actors) < limit:
            free = self._ray.available_resources()
            needs = {"CPU": self.resources.num_cpus, "GPU": self.resources.num_gpus}
            if any(free.get(name, 0.0) < amount for name, amount in needs.items()):
                break
            self.grow(1)
            added += 1
            time.sleep(0.5)  # let the scheduler account for the new actor before looking again
        if added:
            logger.info("evaluator grew by %d env actor(s) to %d", added, len(self.actors))
        return added

    def submit(self, version: WeightsVersion, weights: dict[str, Any],
               seeds: list[int] | None = None) -> None:
        """Queue an evaluation of ``weights`` (numpy state dict) on the fixed seed list (or ``seeds``);
        returns at once."""
        self._raise_failure()
        reference = self._ray.put(weights)
        with self._lock:
            if version.version in self._pending:
                raise ValueError(f"version {version.version} is already being evaluated")
            seeds = list(seeds) if seeds is not None else self.config.seeds()
            self._pending[version.version] = _Pending(version, reference, seeds, time.perf_counter())
            self._work.extend((version.version, seed) for seed in seeds)

    def poll(self) -> list[Evaluation]:
        """Evaluations finished since the last call (never blocks)."""
        self._raise_failure()
        done = []
        while True:
            try:
                done.append(self._finished.get_nowait())
            except queue.Empty:
                return done

    def outstanding(self) -> int:
        with self._lock:
            return len(self._pending)

    def wait(self, timeout: float | None = None) -> list[Evaluation]:
        """Block until every submitted evaluation finished (or ``timeout`` seconds passed)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        done = []
        while self.outstanding() or not self._finished.empty():
            done.extend(self.poll())
            if deadline is not None and time.monotonic() > deadline:
                break
            time.sleep(0.05)
        done.extend(self.poll())
        return done

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        for actor in self.actors:
            self._ray.kill(actor, no_restart=True)
        self.actors = []

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise self._failure

    def _run(self) -> None:
        try:
            self._schedule()
        except EvaluatorError as exc:
            self._failure = exc
            logger.error("%s", self._failure)
        except Exception as exc:
            self._failure = EvaluatorError(f"evaluator failed: {exc}")
            logger.error("%s", self._failure)

    def _schedule(self) -> None:
        in_flight: dict[Any, tuple[int, int, int]] = {}
        busy: set[int] = set()
        while not self._stop.is_set():
            with self._lock:
                for slot in range(len(self.actors)):
                    if slot in busy or not self._work:
                        continue
                    version, seed = self._work.popleft()
                    job = self._pending[version]
                    call = self.actors[slot].run_episode.remote(version, [job.weights_ref], seed)
                    in_flight[call] = (slot, version, seed)
                    busy.add(slot)
            if not in_flight:
                time.sleep(0.05)
                continue
            ready, _ = self._ray.wait(list(in_flight), num_returns=1, timeout=0.2)
            for call in ready:
                slot, version, seed = in_flight.pop(call)
                busy.discard(slot)
                try:
                    result = self._ray.get(call)
                except self._ray.exceptions.RayActorError as exc:
                    # ActorDiedError is always a death, also of a restarted actor that never finished an
                    # episode (an actor past Ray's restarts fails every call with it, and the limit is what
                    # ends the run). ActorUnavailableError comes both for a death and while Ray restarts
                    # the actor: the first one after a success is the death, later ones only wait.
                    died = not isinstance(exc, self._ray.exceptions.ActorUnavailableError)
                    if died or self._alive[slot]:
                        self._alive[slot] = False
                        self._record_death(slot, version, seed, exc)
                    else:
                        self._requeue(version, seed)
                        time.sleep(0.2)
                    continue
                self._alive[slot] = True
                self._record_result(version, seed, result)

    def _requeue(self, version: int, seed: int) -> None:
        with self._lock:
            self._work.appendleft((version, seed))

    def _record_death(self, slot: int, version: int, seed: int, error: Exception) -> None:
        with self._lock:
            self.deaths[slot] += 1
            self.total_deaths += 1
            metrics.ACTOR_RESTARTS.inc()
            self._pending[version].deaths += 1
            self._work.appendleft((version, seed))
            deaths = self.deaths[slot]
        logger.warning("env actor %d died during seed %d of version %d (death %d of at most %d): %s",
                       slot, seed, version, deaths, self.config.max_actor_restarts, type(error).__name__)
        if deaths > self.config.max_actor_restarts:
            raise EvaluatorError(
                f"env actor {slot} died {deaths} times (limit max_actor_restarts="
                f"{self.config.max_actor_restarts}); last error: {str(error).splitlines()[0]}"
            )

    def _record_result(self, version: int, seed: int, result: dict[str, Any]) -> None:
        metrics.EVAL_EPISODES.inc()
        metrics.EPISODE_WALL_SECONDS.observe(result["wall_seconds"])
        with self._lock:
            job = self._pending[version]
            job.results[seed] = result
            if len(job.results) < len(job.seeds):
                return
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
    return Evaluation(
        version=job.weights.version, step=job.weights.step, stage=job.weights.stage, successes=successes,
        episodes=len(results),
        success_rate=successes / len(results), ci_low=low, ci_high=high, wall_seconds=wall,
        episodes_per_second=len(results) / wall if wall > 0 else 0.0, actor_deaths=job.deaths,
        results=results,
    )

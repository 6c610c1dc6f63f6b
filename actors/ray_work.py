"""Ray plumbing shared by demo generation and conversion: connect, and run episodes on simulator actors.

Each actor hosts its simulator(s) for its whole life, because creating a soft-body env costs seconds.
Work items are episodes, dispatched one per actor at a time (an episode is seconds to minutes of work,
so queueing more buys nothing and would make a crash lose more). When an actor dies mid-episode (its
process killed, out of memory, a simulator segfault) the dispatcher replaces it with a fresh actor and
gives the episode to it again, up to ``max_attempts`` times: the episode is neither lost nor done twice,
and every replacement is counted. Results are handed to the caller as they arrive.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from common.envs.errors import EnvError

DEFAULT_MAX_ATTEMPTS = 3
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


class WorkerStartError(EnvError):
    """A worker could not create its simulator; the message is the worker's own error."""


class WorkItemError(RuntimeError):
    """The work method raised on an item (a bug or bad data, not a dead worker): retrying cannot help."""


@dataclass
class DispatchReport:
    """What happened to the actors while the items ran."""

    restarts: int = 0
    startup_seconds: float = 0.0  # creating the first actors and their simulators
    crashes: list[str] = field(default_factory=list)  # one line per actor death: item and error
    gave_up: list[Any] = field(default_factory=list)  # items whose every attempt died with its actor


class EpisodeDispatcher:
    """Runs ``method(item)`` on a fixed number of actors made by ``make_actor``.

    Actors must offer ``start() -> (pid, error or None)``, which creates their simulators, and the work
    method. ``on_result(item, result)`` gets results in completion order; ``on_start(item, pid)`` is told
    which worker process took an item (progress display, fault-injection tests). ``max_ahead`` bounds how
    far dispatch may run ahead of the oldest unfinished item, which bounds what a caller that writes
    results in item order has to buffer.
    """

    def __init__(
        self,
        make_actor: Callable[[], Any],
        n_workers: int,
        method: str,
        max_attempts: int = DEFAULT_MAX_ATTEMPTS,
        max_ahead: int | None = None,
    ):
        if n_workers < 1:
            raise ValueError(f"n_workers must be at least 1, got {n_workers}")
        self.make_actor = make_actor
        self.n_workers = n_workers
        self.method = method
        self.max_attempts = max_attempts
        self.max_ahead = max_ahead if max_ahead is not None else 4 * n_workers
        self.report = DispatchReport()
        self._actors: list[Any] = []
        self._pids: dict[int, int] = {}

    def run(
        self,
        items: Sequence[Any],
        on_result: Callable[[Any, Any], None],
        on_start: Callable[[Any, int], None] | None = None,
        payload: Callable[[Any], Any] | None = None,
    ) -> DispatchReport:
        """Run every item; ``payload(item)``, if given, is what the work method receives for it."""
        import ray

        pending = deque(range(len(items)))
        attempts = [0] * len(items)
        unfinished = set(range(len(items)))
        in_flight: dict[Any, tuple[int, int]] = {}  # ref -> (item index, actor slot)
        started = time.perf_counter()
        idle = list(range(self._start_actors(min(self.n_workers, len(items)))))
        self.report.startup_seconds = time.perf_counter() - started
        while unfinished:
            while idle and pending and pending[0] < min(unfinished) + self.max_ahead:
                slot, index = idle.pop(0), pending.popleft()
                attempts[index] += 1
                argument = items[index] if payload is None else payload(items[index])
                ref = getattr(self._actors[slot], self.method).remote(argument)
                in_flight[ref] = (index, slot)
                if on_start is not None:
                    on_start(items[index], self._pids[slot])
            if not in_flight:
                break
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            index, slot = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None) or exc
                problem = f"{type(cause).__name__}: {_first_line(cause)}"
                raise WorkItemError(f"{items[index]!r}: {problem}") from None
            except ray.exceptions.RayActorError as exc:
                self._replace_actor(slot, items[index], exc)
                if attempts[index] < self.max_attempts:
                    pending.appendleft(index)
                else:
                    self.report.gave_up.append(items[index])
                    unfinished.discard(index)
                idle.append(slot)
                continue
            unfinished.discard(index)
            idle.append(slot)
            on_result(items[index], result)
        return self.report

    def shutdown(self) -> None:
        import ray

        for actor in self._actors:
            ray.kill(actor, no_restart=True)
        self._actors = []

    def _start_actors(self, count: int) -> int:
        import ray

        self._actors = [self.make_actor() for _ in range(count)]
        started = ray.get([actor.start.remote() for actor in self._actors])
        for slot, (pid, error) in enumerate(started):
            if error is not None:
                self.shutdown()
                raise WorkerStartError(error)
            self._pids[slot] = pid
        return count

    def _replace_actor(self, slot: int, item: Any, exc: Exception) -> None:
        import ray

        self.report.crashes.append(f"worker pid {self._pids.get(slot)} died on {item!r}: {_first_line(exc)}")
        self.report.restarts += 1
        ray.kill(self._actors[slot], no_restart=True)
        self._actors[slot] = self.make_actor()
        pid, error = ray.get(self._actors[slot].start.remote())
        if error is not None:
            raise WorkerStartError(f"a replacement worker could not start: {error}")
        self._pids[slot] = pid


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__

"""One fault-tolerant pool of simulator actors, used by generation, conversion and evaluation.

Each actor hosts its simulator(s) for its whole life, because creating a soft-body env costs seconds.
Work items are episodes, given to an actor one at a time (an episode is seconds to minutes of work, so
queueing more buys nothing and would make a crash lose more). The fault model, the same for every user:

- An actor that dies (its process killed, out of memory, a simulator segfault) is replaced by a fresh
  one, and its item goes back to the front of the queue: an item is neither lost nor done twice. Every
  death is counted, also one while a replacement is still starting.
- An item whose ``max_attempts`` tries each killed their actor is given up and reported as such; the
  caller says what that means (conversion reports the lost episode, evaluation fails).
- An actor slot that dies ``max_attempts`` times without finishing an item or giving one up (deaths
  while starting count) fails the pool (``WorkersKeepDying``): otherwise an actor that cannot come up
  would be replaced forever.
- An actor that died while idle (between items, e.g. an evaluator's actors between versions) is found
  by the ``pid`` call sent ahead of each item: that death is counted and the actor replaced, but the
  item is not charged a try. ``max_attempts`` idle deaths in a row fail the pool as well.
- A call that has not answered within its time limit (``start_time_limit`` for an actor's start,
  ``item_time_limit`` for an item; None: never) is taken for a hung actor, a deadlocked simulator or a
  forked child that never returns: the actor is killed and the death handled as any other, so the
  item runs again on a fresh actor. Without it a hang stalls the whole job, silently, for ever. A
  start's clock runs from when the actor is up (a ``pid`` call sent ahead of ``start`` answered), so an
  actor waiting for the cluster to have room for it is not taken for hung.
- A simulator that cannot be created (``start`` returns an error) is ``WorkerStartError``, and an item
  whose method raises is ``WorkItemError``: retrying cannot help either.
- A failure found by ``collect`` first gathers the results of every other call that has already
  answered; if there are any, they are handed over and the failure is raised by the next ``dispatch``
  or ``collect`` (``run_episodes`` raises one still left once every item is done): a finished item is
  not lost to another actor's death.

Actors offer ``start() -> (pid, error or None)``, ``pid()`` (``PoolWorker``) and the work method.
The pool is driven by its owner (``dispatch``, then ``collect``; it is safe to ``add`` and ``grow``
from another thread) and reaches actors through a backend: ``RayBackend`` for Ray actors,
``InProcessBackend`` for plain objects, so the fault model is a fast test as well as a real-cluster one.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from common.config import ConfigError
from common.envs.errors import EnvError

DEFAULT_MAX_ATTEMPTS = 3
# Far above any honest call: a whole soft-body episode recorded on 2 busy cores took about 2,000 s, a
# start that builds ManiSkill2's SDF cache minutes. A limit only has to end a hang, not a slow episode.
DEFAULT_TIME_LIMIT_S = 7200.0
# The longest single wait handed to Ray, which counts its timeout in milliseconds in a C long: a limit
# near 1e16 s would overflow it. A wait this long that returns nothing simply runs again.
MAX_RAY_WAIT_S = 3600.0


class PoolWorker:
    """What the pool calls on every actor besides ``start`` and the work method."""

    def pid(self) -> int:
        """The actor's process; answered ahead of each item, it shows the actor was alive then."""
        return os.getpid()


class WorkerStartError(EnvError):
    """A worker could not create its simulator; the message is the worker's own error."""


class WorkItemError(RuntimeError):
    """The work method raised on an item (a bug or bad data, not a dead worker): retrying cannot help."""


class WorkersKeepDying(RuntimeError):
    """An actor slot died again and again without finishing anything."""


class WorkerDied(Exception):
    """A call found its worker process gone. In-process actors raise it to stand for a crash."""


@dataclass
class PoolReport:
    """What happened to the actors while the items ran."""

    restarts: int = 0  # actor deaths, each followed by a replacement
    startup_seconds: float = 0.0  # until the first actors had created their simulators
    crashes: list[str] = field(default_factory=list)  # one line per death: item and error
    gave_up: list[Any] = field(default_factory=list)  # items whose every attempt died with its actor


@dataclass
class Finished:
    item: Any
    result: Any


@dataclass
class Died:
    """An actor died running ``item``; ``given_up`` when that was the item's last attempt."""

    item: Any
    attempts: int
    error: str
    given_up: bool


class RayBackend:
    """Actors are Ray actor handles; a call is an ObjectRef."""

    def __init__(self):
        import ray

        self.ray = ray

    def call(self, actor: Any, method: str, arguments: tuple) -> Any:
        return getattr(actor, method).remote(*arguments)

    def wait(self, calls: list[Any], timeout: float | None) -> list[Any]:
        bounded = None if timeout is None else min(timeout, MAX_RAY_WAIT_S)
        ready, _ = self.ray.wait(calls, num_returns=1, timeout=bounded)
        return ready

    def result(self, call: Any) -> Any:
        exceptions = self.ray.exceptions
        try:
            return self.ray.get(call)
        except exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None) or exc
            raise WorkItemError(f"{type(cause).__name__}: {first_line(cause)}") from None
        except exceptions.RayActorError as exc:
            if exc.actor_init_failed:  # its constructor raised: a fresh actor would raise again
                raise WorkerStartError(f"the worker's constructor failed: {last_line(exc)}") from None
            raise WorkerDied(first_line(exc)) from None
        except exceptions.OutOfMemoryError as exc:  # Ray's memory monitor killed the worker
            raise WorkerDied(first_line(exc)) from None

    def kill(self, actor: Any) -> None:
        self.ray.kill(actor, no_restart=True)

    def share(self, value: Any) -> Any:
        """What to pass to many calls: one copy in the object store."""
        return self.ray.put(value)

    def available_resources(self) -> dict[str, float]:
        return self.ray.available_resources()


class _Call:
    """An in-process call, already run: its value or its exception."""

    def __init__(self, function: Callable[[], Any]):
        self.value = self.error = None
        try:
            self.value = function()
        except Exception as exc:  # noqa: BLE001 - handed to the pool as the call's outcome
            self.error = exc


class InProcessBackend:
    """Plain objects as actors, each call run to the end when it is made, in the caller's thread."""

    def call(self, actor: Any, method: str, arguments: tuple) -> _Call:
        return _Call(lambda: getattr(actor, method)(*arguments))

    def wait(self, calls: list[_Call], timeout: float | None) -> list[_Call]:
        return calls[:1]

    def result(self, call: _Call) -> Any:
        if isinstance(call.error, WorkerDied):
            raise call.error
        if call.error is not None:
            raise WorkItemError(f"{type(call.error).__name__}: {first_line(call.error)}")
        return call.value

    def kill(self, actor: Any) -> None:
        close = getattr(actor, "close", None)
        if close is not None:
            close()

    def share(self, value: Any) -> Any:
        return value

    def available_resources(self) -> dict[str, float]:
        return {}


_STARTING = object()  # marks a call to an actor's start()


@dataclass
class _InFlight:
    """A call in flight: its actor's slot, its item (or _STARTING), the ``pid`` call sent just ahead of
    it (for a start, until it answers), and when it is taken for hung (time.monotonic())."""

    slot: int
    item: Any
    probe: Any
    deadline: float


@dataclass
class _Slot:
    actor: Any
    pid: int | None = None
    busy: bool = True  # starting counts as busy
    started: bool = False
    deaths_in_a_row: int = 0
    idle_deaths_in_a_row: int = 0


class ActorPool:
    """Actors made by ``make_actor`` running ``method`` on queued items; see the module docstring."""

    def __init__(self, make_actor: Callable[[], Any], method: str, *,
                 max_attempts: int = DEFAULT_MAX_ATTEMPTS, backend: Any = None,
                 on_start: Callable[[Any, int | None], None] | None = None,
                 start_time_limit: float | None = DEFAULT_TIME_LIMIT_S,
                 item_time_limit: float | None = DEFAULT_TIME_LIMIT_S):
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be at least 1, got {max_attempts}")
        for name, limit in (("start_time_limit", start_time_limit), ("item_time_limit", item_time_limit)):
            if limit is not None and not limit > 0:
                raise ValueError(f"{name} must be positive seconds or None, got {limit}")
        self.make_actor = make_actor
        self.method = method
        self.max_attempts = max_attempts
        self.start_time_limit = start_time_limit
        self.item_time_limit = item_time_limit
        self.backend = backend if backend is not None else RayBackend()
        self.on_start = on_start
        self.report = PoolReport()
        self._slots: list[_Slot] = []
        self._queue: deque[Any] = deque()
        self._arguments: dict[Any, tuple] = {}
        self._attempts: dict[Any, int] = {}
        self._calls: dict[Any, _InFlight] = {}
        self._lock = threading.Lock()
        self._created = time.perf_counter()
        self._first_started = False
        self._failure: Exception | None = None

    @property
    def actors(self) -> list[Any]:
        return [slot.actor for slot in self._slots]

    def grow(self, count: int) -> None:
        """Add ``count`` actors; they take items once their ``start`` has returned."""
        with self._lock:
            for _ in range(count):
                slot = _Slot(self.make_actor())
                self._slots.append(slot)
                self._send_start(len(self._slots) - 1)

    def add(self, item: Any, arguments: tuple | None = None) -> None:
        """Queue ``item``; the work method gets ``arguments`` (default: the item itself)."""
        with self._lock:
            if item in self._arguments:
                raise ValueError(f"{item!r} is already queued or running")
            self._arguments[item] = arguments if arguments is not None else (item,)
            self._attempts[item] = 0
            self._queue.append(item)

    def outstanding(self) -> int:
        """Items queued or running."""
        with self._lock:
            return len(self._arguments)

    def dispatch(self) -> None:
        """Give queued items to idle actors, in queue order."""
        self.raise_failure()
        started = []
        with self._lock:
            for index, slot in enumerate(self._slots):
                if not self._queue:
                    break
                if slot.busy:
                    continue
                item = self._queue[0]
                probe = self.backend.call(slot.actor, "pid", ())
                call = self.backend.call(slot.actor, self.method, self._arguments[item])
                self._queue.popleft()
                self._attempts[item] += 1
                slot.busy = True
                self._calls[call] = _InFlight(index, item, probe, self._deadline(self.item_time_limit))
                started.append((item, slot.pid))
        if self.on_start is not None:  # outside the lock: the callback may use the pool
            for item, pid in started:
                self.on_start(item, pid)

    def collect(self, timeout: float | None = None) -> list[Finished | Died]:
        """Wait up to ``timeout`` seconds (None: until a call returns or runs out of time) for calls; what
        they gave, in order (possibly nothing)."""
        self.raise_failure()
        with self._lock:
            calls = list(self._calls)
            # starts whose clock waits for the actor to come up: their pid call -> the start call
            coming_up = {flight.probe: call for call, flight in self._calls.items()
                         if flight.item is _STARTING and flight.probe is not None}
            nearest_deadline = min((flight.deadline for flight in self._calls.values()), default=math.inf)
        if not calls:
            time.sleep(timeout or 0.0)
            return []
        until_deadline = max(0.0, nearest_deadline - time.monotonic())
        wait_for = min(math.inf if timeout is None else timeout, until_deadline)
        ready = self.backend.wait(calls + list(coming_up), None if wait_for == math.inf else wait_for)
        events: list[Finished | Died] = []
        with self._lock:
            try:
                for call in ready:
                    if call in coming_up:
                        self._start_clock(coming_up[call])
                        continue
                    flight = self._calls.pop(call)
                    if flight.item is _STARTING:
                        self._started(flight.slot, call)
                    else:
                        events.extend(self._returned(flight.slot, flight.item, call, flight.probe))
                events.extend(self._kill_overdue())
            except (WorkersKeepDying, WorkerStartError, WorkItemError) as exc:
                events.extend(self._answered_results())
                if not events:
                    raise
                self._failure = exc  # raised by the next call, once these results are handed over
        return events

    def raise_failure(self) -> None:
        """Raise the failure an earlier ``collect`` found after gathering results, if there was one."""
        if self._failure is not None:
            raise self._failure

    def _answered_results(self) -> list[Finished]:
        """The results of item calls that have answered but were not collected yet (the pool is failing:
        a call that raised is left alone)."""
        finished = []
        for call, flight in list(self._calls.items()):
            if flight.item is _STARTING or not self.backend.wait([call], 0):
                continue
            try:
                result = self.backend.result(call)
            except (WorkerDied, WorkItemError):
                continue
            del self._calls[call]
            self._slots[flight.slot].busy = False
            self._forget(flight.item)
            finished.append(Finished(flight.item, result))
        return finished

    def shutdown(self) -> None:
        with self._lock:
            for slot in self._slots:
                self.backend.kill(slot.actor)
            self._slots = []
            self._calls = {}

    def _started(self, index: int, call: Any) -> None:
        slot = self._slots[index]
        try:
            pid, error = self.backend.result(call)
        except WorkerDied as exc:
            self._died(index, "its start", str(exc))
            return
        except WorkItemError as exc:  # start() itself raised: not an episode's fault
            raise WorkerStartError(f"a worker's start failed: {exc}") from None
        if error is not None:
            raise WorkerStartError(error)
        slot.pid, slot.busy, slot.started = pid, False, True
        if not self._first_started and all(other.started for other in self._slots):
            self._first_started = True
            self.report.startup_seconds = time.perf_counter() - self._created

    def _returned(self, index: int, item: Any, call: Any, probe: Any) -> list[Finished | Died]:
        slot = self._slots[index]
        try:
            result = self.backend.result(call)
        except WorkItemError as exc:
            raise WorkItemError(f"{item!r}: {exc}") from None
        except WorkerDied as exc:
            if self._died_before(probe):
                self._died_idle(index, item, str(exc))
                return []
            return self._died_on_item(index, item, str(exc))
        slot.busy, slot.deaths_in_a_row, slot.idle_deaths_in_a_row = False, 0, 0
        self._forget(item)
        return [Finished(item, result)]

    def _died_on_item(self, index: int, item: Any, error: str) -> list[Died]:
        """Requeue ``item`` (or give it up on its last attempt) and replace its actor."""
        self._slots[index].idle_deaths_in_a_row = 0
        attempts = self._attempts[item]
        given_up = attempts >= self.max_attempts
        if given_up:
            self._forget(item)
            self.report.gave_up.append(item)
        else:
            self._queue.appendleft(item)
        self._died(index, repr(item), error, counts_against_actor=not given_up)
        return [Died(item, attempts, error, given_up)]

    def _kill_overdue(self) -> list[Died]:
        """Take every call past its deadline for a hung actor: drop the call, kill and replace the actor."""
        now = time.monotonic()
        events: list[Died] = []
        for call, flight in list(self._calls.items()):
            if flight.deadline > now or self.backend.wait([call], 0):  # answered, not yet collected
                continue
            del self._calls[call]
            starting = flight.item is _STARTING
            limit = self.start_time_limit if starting else self.item_time_limit
            error = (f"no answer within its {limit:g} s time limit, so taken for hung and killed (slower "
                     "honest work needs a higher limit)")
            if starting:
                self._died(flight.slot, "its start", error)
            else:
                events.extend(self._died_on_item(flight.slot, flight.item, error))
        return events

    def _died_before(self, probe: Any) -> bool:
        """Whether the actor was already dead when its item was sent: its ``pid`` call died too."""
        try:
            self.backend.result(probe)
        except WorkerDied:
            return True
        return False

    def _died_idle(self, index: int, item: Any, error: str) -> None:
        """Requeue ``item`` uncharged and replace the actor, which died before the item reached it."""
        slot = self._slots[index]
        self._attempts[item] -= 1
        self._queue.appendleft(item)
        slot.idle_deaths_in_a_row += 1
        self.report.crashes.append(f"worker pid {slot.pid} died while idle, before {item!r}: {error}")
        self.report.restarts += 1
        if slot.idle_deaths_in_a_row >= self.max_attempts:
            raise WorkersKeepDying(f"a worker died {slot.idle_deaths_in_a_row} times while idle "
                                   f"(limit {self.max_attempts}); last: {error}")
        self._replace(index)

    def _died(self, index: int, doing: str, error: str, counts_against_actor: bool = True) -> None:
        """Count the death and replace the actor; a death that gave its item up is charged to the item."""
        slot = self._slots[index]
        self.report.crashes.append(f"worker pid {slot.pid} died on {doing}: {error}")
        self.report.restarts += 1
        slot.deaths_in_a_row = slot.deaths_in_a_row + 1 if counts_against_actor else 0
        if slot.deaths_in_a_row >= self.max_attempts:
            self.backend.kill(slot.actor)  # dead already, or hung: then it would hold its CPU until shutdown
            raise WorkersKeepDying(f"a worker died {slot.deaths_in_a_row} times without finishing an item "
                                   f"(limit {self.max_attempts}); last: {error}")
        self._replace(index)

    def _replace(self, index: int) -> None:
        slot = self._slots[index]
        self.backend.kill(slot.actor)
        slot.actor, slot.pid, slot.busy = self.make_actor(), None, True
        self._send_start(index)

    def _send_start(self, index: int) -> None:
        """``start``, and a ``pid`` call ahead of it whose answer starts the start's clock."""
        actor = self._slots[index].actor
        probe = self.backend.call(actor, "pid", ()) if self.start_time_limit is not None else None
        call = self.backend.call(actor, "start", ())
        self._calls[call] = _InFlight(index, _STARTING, probe, math.inf)

    def _start_clock(self, call: Any) -> None:
        flight = self._calls.get(call)
        if flight is not None:
            flight.probe, flight.deadline = None, self._deadline(self.start_time_limit)

    @staticmethod
    def _deadline(limit: float | None) -> float:
        return math.inf if limit is None else time.monotonic() + limit

    def _forget(self, item: Any) -> None:
        del self._arguments[item]
        del self._attempts[item]



def run_episodes(pool: ActorPool, workers: int, items: Sequence[Any], on_result: Callable[[Any, Any], None],
                 payload: Callable[[Any], Any] | None = None, max_ahead: int | None = None) -> PoolReport:
    """Run every item on a pool of ``workers`` actors until each finished or was given up.

    ``on_result(item, result)`` gets results in completion order; ``payload(item)``, if given, is what
    the work method receives. ``max_ahead`` bounds how far dispatch runs ahead of the oldest unfinished
    item, which bounds what a caller that writes results in item order has to buffer.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    window = max_ahead if max_ahead is not None else 4 * workers
    position = {item: index for index, item in enumerate(items)}
    unfinished = set(range(len(items)))
    added = 0
    pool.grow(min(workers, len(items)))
    while unfinished:
        while added < len(items) and added < min(unfinished) + window:
            pool.add(items[added], None if payload is None else (payload(items[added]),))
            added += 1
        pool.dispatch()
        for event in pool.collect():
            if isinstance(event, Finished):
                on_result(event.item, event.result)
            if isinstance(event, Finished) or event.given_up:
                unfinished.discard(position[event.item])
    pool.raise_failure()  # e.g. a replacement that could not start, found with the last result
    return pool.report


def add_episode_time_limit_argument(parser: Any) -> None:
    """``--episode-time-limit``, the same for every command that runs episodes on a pool."""
    parser.add_argument("--episode-time-limit", type=float, default=DEFAULT_TIME_LIMIT_S, metavar="SECONDS",
                        help="an episode still running after this long is taken for a hung worker, which is "
                        "killed and replaced, and the episode runs again (a restart, counted, like a "
                        f"crash); 0: no limit (default {DEFAULT_TIME_LIMIT_S:.0f})")


def episode_time_limit(seconds: float) -> float | None:
    """The pool's ``item_time_limit`` for ``--episode-time-limit`` seconds (0: None, no limit)."""
    if not seconds >= 0:
        raise ConfigError(f"--episode-time-limit must be >= 0 seconds (0: no limit), got {seconds}")
    return seconds or None


def first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def last_line(exc: BaseException) -> str:
    """The end of a remote traceback: the exception that was raised."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__

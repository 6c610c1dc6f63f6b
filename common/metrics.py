"""Every metric the service exports, named in one place (dashboards and tests read this module).

The learner and the evaluator live in the driver process and export through ``prometheus_client`` on
the learner's endpoint (127.0.0.1 by default). Env actors run in Ray worker processes and export
through ``ray.util.metrics``, which Ray's own metrics endpoint serves; Ray prefixes those names with
``ray_``.
"""

from __future__ import annotations

import logging
import socket

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from common.config import ConfigError

PREFIX = "gp2e"
logger = logging.getLogger(__name__)
REGISTRY = CollectorRegistry(auto_describe=True)


def _gauge(name: str, documentation: str, labels: tuple[str, ...] = ()) -> Gauge:
    return Gauge(f"{PREFIX}_{name}", documentation, labels, registry=REGISTRY)


def _counter(name: str, documentation: str, labels: tuple[str, ...] = ()) -> Counter:
    return Counter(f"{PREFIX}_{name}", documentation, labels, registry=REGISTRY)


TRAIN_LOSS = _gauge("train_loss", "Mean BC (MSE) loss of the last training round")
VALIDATION_LOSS = _gauge("validation_loss", "BC loss on the held-out demo episodes after the last round")
SAMPLES_PER_SECOND = _gauge("samples_per_second", "Training samples per second in the last round")
GRADIENT_STEPS = _gauge("gradient_steps", "Gradient steps taken by the learner so far")
STAGE = _gauge("stage", "Training stage: 1, or 2 after the two-stage switch")
BATCH_SIZE = _gauge("batch_size", "Batch size of the current stage")
UPDATES_PER_ROUND = _gauge("updates_per_round", "Gradient updates per training round in the current stage")
WEIGHTS_VERSION = _gauge("weights_version", "Newest weights version handed to the evaluator")
LOADER_WAIT_SECONDS = _counter("loader_wait_seconds", "Seconds the learner waited for training batches")
EVAL_WAIT_SECONDS = _counter("eval_wait_seconds",
                             "Seconds the learner spent handing weights to the evaluator")

EVAL_SUCCESS_RATE = _gauge("eval_success_rate", "Success rate of the latest evaluated weights version")
EVAL_SUCCESS_CI_LOW = _gauge("eval_success_ci_low", "Lower 95% Wilson bound of the latest success rate")
EVAL_SUCCESS_CI_HIGH = _gauge("eval_success_ci_high", "Upper 95% Wilson bound of the latest success rate")
EVAL_SUCCESS_PEAK = _gauge("eval_success_peak", "Best success rate seen so far (over both stages)")
EVAL_VERSION = _gauge("eval_version", "Weights version of the latest finished evaluation")
EVAL_EPISODES = _counter("eval_episodes", "Evaluation episodes finished")
EVAL_EPISODES_PER_SECOND = _gauge("eval_episodes_per_second", "Episodes per second of the latest evaluation")
EPISODE_WALL_SECONDS = Histogram(f"{PREFIX}_eval_episode_wall_seconds", "Wall time of one evaluation episode",
                                 buckets=(0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600, 1200), registry=REGISTRY)
ACTOR_RESTARTS = _counter("actor_restarts", "Env actor deaths (each followed by a restart and a rerun)")
CONTROLLER_DECISIONS = _counter("controller_decisions", "Controller decisions, by action and trigger",
                                ("action", "reason"))
EVAL_CONFIRMATIONS = _counter("eval_confirmations",
                              "Top-ups asked for before a plateau or drop ended a stage (confirm_episodes)")
PENDING_EVALUATIONS = _gauge("pending_evaluations", "Weights versions submitted and not yet evaluated")

ACTOR_EPISODES_NAME = "gp2e_actor_episodes"
ACTOR_EPISODE_SECONDS_NAME = "gp2e_actor_episode_seconds"


def serve(host: str, port: int) -> int:
    """Start the learner's /metrics endpoint; returns the bound port (``port=0`` picks a free one)."""
    server, _thread = start_http_server(port, addr=host, registry=REGISTRY)
    return server.server_port


def check_host(host: str) -> None:
    """Refuse a ``metrics.host`` that does not resolve, before a run directory or Ray exists."""
    try:
        socket.getaddrinfo(host, None)
    except OSError as exc:
        raise ConfigError(f"metrics.host: {host!r} does not resolve ({exc.strerror or exc}); use 127.0.0.1, "
                          "0.0.0.0 or a name of this machine") from None


def start_endpoint(host: str, port: int, who: str = "") -> str:
    """Serve /metrics on ``port``, or on a free one when it is taken (another run), say where, and
    return the URL. ``who`` names the process in the line (e.g. " (rank 0)")."""
    try:
        bound = serve(host, port)
    except OSError:
        bound = serve(host, 0)
        logger.warning("metrics port %d is busy; serving on %d instead", port, bound)
    url = f"http://{host}:{bound}/metrics"
    print(f"[learner] metrics{who}: {url}", flush=True)
    return url


class ActorMetrics:
    """Per-actor metrics through Ray's own metrics agent (they vanish when the actor exits)."""

    def __init__(self, task: str):
        from ray.util.metrics import Counter as RayCounter
        from ray.util.metrics import Histogram as RayHistogram

        self.tags = {"task": task}
        self.episodes = RayCounter(ACTOR_EPISODES_NAME, "Episodes run by this env actor", tag_keys=("task",))
        self.episode_seconds = RayHistogram(ACTOR_EPISODE_SECONDS_NAME, "Wall seconds per episode",
                                            boundaries=[0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600],
                                            tag_keys=("task",))

    def episode_done(self, seconds: float) -> None:
        self.episodes.inc(1.0, tags=self.tags)
        self.episode_seconds.observe(seconds, tags=self.tags)

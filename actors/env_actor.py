"""Evaluation workers: one simulator each, running episodes for a weights version with the policy mean.

``EvalWorker`` is a plain class (usable in-process for tests and debugging); ``make_eval_actor``
wraps it as a Ray actor with the resources a cluster needs to place it. Weights travel as one
``ray.put`` per version, passed inside a list so Ray does not fetch them for a worker that already
holds that version.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from actors.pool import PoolWorker
from common.config import from_dict
from common.contracts import EpisodeResult, PolicySpec
from common.envs import EnvConfig, EnvError, make_env
from common.rollout import play_episode


class EvalWorker(PoolWorker):
    """Hosts one env; ``start()`` creates it, ``run_episode(version, [weights_ref], seed)`` plays one
    deterministic episode."""

    def __init__(self, env_config: dict[str, Any], policy_spec: PolicySpec, torch_threads: int = 1,
                 max_episode_steps: int | None = None, hide_gpus: bool = False, export_metrics: bool = False):
        if hide_gpus:
            os.environ["CUDA_VISIBLE_DEVICES"] = ""
        torch.set_num_threads(max(1, torch_threads))
        self.env_config = from_dict(EnvConfig, env_config)
        self.env = None
        self.max_episode_steps = max_episode_steps
        self.policy = policy_spec.build().eval()
        self.version = -1
        self.metrics = None
        if export_metrics:
            from common.metrics import ActorMetrics

            self.metrics = ActorMetrics(self.env_config.task)

    def start(self) -> tuple[int, str | None]:
        """Create the env: (pid, None), or (pid, the reason) when the simulator cannot be made."""
        try:
            self.env = make_env(self.env_config)
        except EnvError as exc:
            return os.getpid(), str(exc)
        return os.getpid(), None

    def load_weights(self, version: int, weights: list[Any]) -> bool:
        """Load ``weights[0]`` (an ObjectRef or a state dict) unless ``version`` is the one held.

        Older versions load too: a seed rerun after a death may reach an actor that has moved on.
        """
        if version == self.version:
            return False
        state = weights[0]
        if not isinstance(state, dict):
            import ray

            state = ray.get(state)
        self.policy.load_state_dict({name: torch.as_tensor(np.array(value)) for name, value in state.items()})
        self.version = version
        return True

    def run_episode(self, version: int, weights: list[Any], seed: int) -> dict[str, Any]:
        self.load_weights(version, weights)
        started = time.perf_counter()
        rollout = play_episode(self.env, self.policy.episode_actor(), seed, self.max_episode_steps)
        wall_seconds = time.perf_counter() - started
        if self.metrics is not None:
            self.metrics.episode_done(wall_seconds)
        return EpisodeResult(seed=seed, success=rollout.success, steps=rollout.steps,
                             episode_return=rollout.episode_return, wall_seconds=wall_seconds,
                             version=self.version).to_dict()

    def close(self) -> None:
        if self.env is not None:
            self.env.close()


@dataclass
class ActorResources:
    """How the cluster places one env actor."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0


def make_eval_actor(env_config: dict[str, Any], policy_spec: PolicySpec, resources: ActorResources,
                    max_episode_steps: int | None = None):
    """Start one EvalWorker as a Ray actor (call its ``start``); ``actors.pool`` replaces it if it dies.

    With ``num_gpus > 0`` Ray sets ``CUDA_VISIBLE_DEVICES`` to the actor's own GPU, which the
    soft-body simulator needs (one GPU per process); actors simulating on the CPU with no GPU share
    have every GPU hidden.
    """
    import ray

    actor_class = ray.remote(EvalWorker)
    return actor_class.options(
        num_cpus=resources.num_cpus,
        num_gpus=resources.num_gpus,
        max_restarts=0,
    ).remote(env_config, policy_spec, torch_threads=max(1, int(resources.num_cpus)),
             max_episode_steps=max_episode_steps,
             hide_gpus=resources.num_gpus == 0 and env_config.get("sim_device") == "cpu",
             export_metrics=True)

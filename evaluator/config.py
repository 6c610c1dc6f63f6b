"""The ``[eval]`` table: how often versions are evaluated, on how many episodes and actors.

Apart from the evaluator service, so that reading a run config imports no actor, simulator or Ray code.
"""

from __future__ import annotations

from dataclasses import dataclass

from actors.pool import DEFAULT_TIME_LIMIT_S


@dataclass
class EvalConfig:
    """The ``[eval]`` table."""

    episodes: int = 10
    """Evaluation episodes per weights version, on the same seeds (seed_base ...) for every version."""
    eval_every: int = 1
    """Training rounds between weights versions handed to the evaluator."""
    num_actors: int = 2
    """Env actors that run evaluation episodes (each hosts one simulator)."""
    actor_num_cpus: float = 1.0
    """CPUs Ray reserves for each env actor."""
    actor_num_gpus: float = 0.0
    """GPUs (or fractions) Ray reserves for each env actor; 0 on a CPU-only cluster."""
    max_actor_restarts: int = 3
    """Deaths of env actors on one seed before the evaluation fails with an error (each death restarts the
    actor and reruns the seed)."""
    seed_base: int = 100_000
    """First evaluation seed: version episodes play seeds seed_base to seed_base + episodes - 1, confirmations
    the next controller.confirm_episodes; demo seeds must stay out of this range."""
    max_episode_steps: int | None = None
    """Steps after which an evaluation episode is cut and counts as a failure (unset: the task's own
    limit)."""
    max_actors: int | None = None
    """Grow the pool up to this many actors while the cluster has room (None: stay at num_actors)."""
    episode_time_limit_s: float = DEFAULT_TIME_LIMIT_S
    """An episode still running after this long is taken for a hung actor, which is killed and replaced,
    and the seed runs again (a death like any other); 0: no limit."""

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
        if self.episode_time_limit_s < 0:
            raise ValueError(f"episode_time_limit_s must be >= 0 (0: no limit), got "
                             f"{self.episode_time_limit_s}")

    def seeds(self) -> list[int]:
        return [self.seed_base + index for index in range(self.episodes)]

    def top_up_seeds(self, count: int) -> list[int]:
        """The seeds a confirmation adds to a version's evaluation: the next ``count`` after the seed
        list, the same for every version, so topped-up versions stay comparable pair by pair."""
        return [self.seed_base + self.episodes + index for index in range(count)]

    def seed_range(self, top_up_episodes: int = 0) -> range:
        """Every seed an evaluation may play (demo seeds must stay out of it)."""
        return range(self.seed_base, self.seed_base + self.episodes + top_up_episodes)

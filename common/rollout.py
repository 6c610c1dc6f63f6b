"""The one episode loop: a policy acting in an env from a seeded reset until the env ends the episode or
a step limit does. The evaluator's env actors, the video tool and the diagnosis all play episodes
through it, so "an episode" and "its success" mean the same everywhere."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Rollout:
    success: bool
    """The env's ``info["success"]`` at the last step."""
    steps: int
    episode_return: float


def play_episode(env, act: Callable[[Mapping[str, np.ndarray]], np.ndarray], seed: int,
                 max_steps: int | None = None, on_step: Callable[[dict[str, Any]], None] | None = None,
                 on_reset: Callable[[], None] | None = None) -> Rollout:
    """Reset ``env`` with ``seed`` and step it with ``act(observation)``; ``on_reset()`` runs after the
    reset and ``on_step(info)`` after every step (frames to grab, signals to track). At least one step
    is taken."""
    observation, _ = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
    total_reward, steps, info = 0.0, 0, {}
    while True:
        observation, reward, terminated, truncated, info = env.step(act(observation))
        total_reward += float(reward)
        steps += 1
        if on_step is not None:
            on_step(info)
        if terminated or truncated or (max_steps is not None and steps >= max_steps):
            break
    return Rollout(success=bool(info.get("success", False)), steps=steps, episode_return=total_reward)

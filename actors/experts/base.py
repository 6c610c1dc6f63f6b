"""What every scripted expert shares: the protocol, the episode loop and recording with RecordEpisode.

An expert is a plan: ``actions(env)`` yields ``pd_joint_pos`` actions and may read the simulator's
privileged state (particles, object poses) as it goes. The episode loop steps the env, holds the last
action once the plan is spent, and ends the episode when success has held for a few steps (a demo that
stops at the first success frame is fragile under replay), when the time limit is reached, or when the
expert gives up.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from actors.experts.motion import ExpertGaveUp
from common.envs.factory import fresh_scene

SOURCE_CONTROL_MODE = "pd_joint_pos"  # the control mode of the official ManiSkill2 demos
# Steps success must hold before a demo ends: the policy learns from them to stay at the goal, still.
SUCCESS_HOLD_STEPS = 10


class Expert(Protocol):
    """A scripted demonstrator for one task.

    An expert may also define ``describe_check(env) -> str``: the parts of the task's success check as
    they stand now (counts against their bounds), which a time-limit failure's reason then carries, so
    the report says which part failed.
    """

    task: str

    def actions(self, env: gym.Env) -> Iterator[np.ndarray]:
        """``pd_joint_pos`` actions for the episode the env was just reset to."""
        ...


@dataclass(frozen=True)
class EpisodeOutcome:
    """How one expert episode went; ``reason`` says why a failed one failed."""

    seed: int
    success: bool
    n_steps: int
    seconds: float
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def time_limit(env: gym.Env) -> int | None:
    """The env's registered episode length (TimeLimit wrapper), if any."""
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.wrappers.TimeLimit):
            return int(layer._max_episode_steps)
        layer = layer.env
    return None


def run_episode(
    env: gym.Env,
    expert: Expert,
    seed: int,
    max_steps: int | None = None,
    success_hold: int = SUCCESS_HOLD_STEPS,
) -> EpisodeOutcome:
    """Reset to ``seed`` and let the expert act until success holds, time runs out, or it gives up."""
    started = time.perf_counter()
    env.reset(seed=seed, options=fresh_scene())  # a new scene, as ProcessedEnv's seeded reset: no carry-over
    limit = time_limit(env) if max_steps is None else max_steps
    if limit is None:
        raise ValueError("the env has no time limit; pass max_steps")
    plan = expert.actions(env)
    action = None
    streak = 0
    for step in range(1, limit + 1):
        try:
            action = next(plan, action)
        except ExpertGaveUp as exc:
            return EpisodeOutcome(seed, False, step - 1, time.perf_counter() - started, f"gave up: {exc}")
        if action is None:
            return EpisodeOutcome(seed, False, step - 1, time.perf_counter() - started, "the plan was empty")
        _, _, _, truncated, info = env.step(action)  # ManiSkill2 terminates on success: the streak decides
        if info.get("crashed"):
            return EpisodeOutcome(seed, False, step, time.perf_counter() - started, "the simulation crashed")
        streak = streak + 1 if info.get("success") else 0
        if streak >= success_hold or (streak and step == limit):
            return EpisodeOutcome(seed, True, step, time.perf_counter() - started)
        if truncated:
            break
    reason = f"no success within {step} steps"
    describe_check = getattr(expert, "describe_check", None)
    if describe_check is not None:
        reason = f"{reason}: {describe_check(env)}"
    return EpisodeOutcome(seed, False, step, time.perf_counter() - started, reason)


class _KeepOpen(gym.Wrapper):
    """Lets a per-episode RecordEpisode close its files without closing the long-lived env below it."""

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class RecordedEpisode:
    """One expert episode in the official layout: RecordEpisode's files, as bytes and parsed json."""

    outcome: EpisodeOutcome
    h5_bytes: bytes | None  # None when the episode was not kept
    json_document: dict[str, Any] | None


def record_episode(
    env: gym.Env,
    expert: Expert,
    seed: int,
    max_steps: int | None = None,
    keep_failed: bool = False,
    success_hold: int = SUCCESS_HOLD_STEPS,
) -> RecordedEpisode:
    """Run one episode under ManiSkill2's RecordEpisode and return the files it wrote.

    Each episode gets its own recorder and files, so a worker can hand complete episodes back one at a
    time (the caller merges them) and a failed episode is simply never flushed.
    """
    from mani_skill2.utils.wrappers import RecordEpisode

    with tempfile.TemporaryDirectory(prefix="expert-episode-") as folder:
        recorder = RecordEpisode(
            _KeepOpen(env), folder, trajectory_name="trajectory", save_video=False, save_on_reset=False
        )
        try:
            outcome = run_episode(recorder, expert, seed, max_steps=max_steps, success_hold=success_hold)
            if outcome.success or keep_failed:
                recorder.flush_trajectory()
        finally:
            recorder.close()
        json_path = Path(folder) / "trajectory.json"
        if not json_path.is_file():
            return RecordedEpisode(outcome, None, None)
        document = json.loads(json_path.read_text())
        env_info = document["env_info"]
        if env_info.get("max_episode_steps") is None:  # ManiSkill2 leaves it out under gymnasium's make
            env_info["max_episode_steps"] = time_limit(env)
        return RecordedEpisode(outcome, (Path(folder) / "trajectory.h5").read_bytes(), document)

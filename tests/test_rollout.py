"""The one episode loop (common.rollout) on a scripted env: when it stops, what it reports, what it calls.
The real simulator goes through it in the evaluator, video and diagnosis tests."""

import numpy as np

from common.rollout import play_episode


class CountingEnv:
    """Succeeds (and terminates) at step ``succeed_at``; reward 1 per step; truncates at ``limit``."""

    def __init__(self, succeed_at: int | None, limit: int = 50):
        self.succeed_at, self.limit = succeed_at, limit
        self.steps, self.seed, self.actions = 0, None, []

    def reset(self, seed=None):
        self.steps, self.seed = 0, seed
        return {"state": np.zeros(1)}, {}

    def step(self, action):
        self.steps += 1
        self.actions.append(float(action[0]))
        success = self.succeed_at is not None and self.steps >= self.succeed_at
        return {"state": np.full(1, self.steps)}, 1.0, success, self.steps >= self.limit, {"success": success}


def test_the_episode_ends_when_the_env_ends_it_and_reports_its_last_success():
    env = CountingEnv(succeed_at=3)
    rollout = play_episode(env, lambda obs: obs["state"] + 10, seed=7)
    assert (rollout.success, rollout.steps, rollout.episode_return) == (True, 3, 3.0)
    assert env.seed == 7 and env.actions == [10.0, 11.0, 12.0]  # each action from the latest observation


def test_a_step_limit_cuts_the_episode_and_truncation_ends_it():
    assert play_episode(CountingEnv(succeed_at=None), lambda obs: obs["state"], 0, max_steps=4).steps == 4
    rollout = play_episode(CountingEnv(succeed_at=None, limit=6), lambda obs: obs["state"], 0)
    assert (rollout.success, rollout.steps) == (False, 6)


def test_callbacks_see_the_reset_and_every_step():
    seen = []
    play_episode(CountingEnv(succeed_at=2), lambda obs: obs["state"], 0,
                 on_reset=lambda: seen.append("reset"), on_step=lambda info: seen.append(info["success"]))
    assert seen == ["reset", False, True]

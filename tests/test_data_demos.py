"""Demo reader: the official trajectory.h5/.json layout, validation that names the broken episode."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from common.data.demos import DemoError, Episode, open_demos, write_demos

ENV_ID = "Fill-v0"
ACTION_DIM, STATE_DIM = 7, 11


def make_episode(episode_id: int, n_steps: int = 6, with_env_states: bool = False) -> Episode:
    rng = np.random.default_rng(episode_id)
    states = rng.normal(size=(n_steps + 1, STATE_DIM)).astype(np.float32)
    success = np.zeros(n_steps, dtype=bool)
    success[-2:] = True
    return Episode(
        episode_id=episode_id,
        episode_seed=1000 + episode_id,
        reset_kwargs={"seed": 1000 + episode_id},
        control_mode="pd_joint_pos",
        actions=rng.uniform(-1, 1, size=(n_steps, ACTION_DIM)).astype(np.float32),
        success=success,
        initial_state=states[0],
        env_states=states if with_env_states else None,
        info={"info": {"success": True}},
    )


@pytest.fixture
def soft_demos(tmp_path: Path) -> Path:
    episodes = [make_episode(i, n_steps=4 + i) for i in range(4)]
    return write_demos(tmp_path / "trajectory.h5", ENV_ID, episodes, max_episode_steps=250)


def test_round_trip_soft_body_layout(soft_demos: Path) -> None:
    with open_demos(soft_demos, expect_env_id=ENV_ID) as demos:
        assert len(demos) == 4
        assert demos.episode_ids == [0, 1, 2, 3]
        assert demos.control_mode == "pd_joint_pos"
        assert demos.max_episode_steps == 250
        summary = demos.validate()
        assert (summary.n_episodes, summary.n_transitions) == (4, 4 + 5 + 6 + 7)
        assert (summary.action_dim, summary.state_dims) == (ACTION_DIM, (STATE_DIM,))
        for episode in demos:
            expected = make_episode(episode.episode_id, n_steps=4 + episode.episode_id)
            np.testing.assert_array_equal(episode.actions, expected.actions)
            np.testing.assert_array_equal(episode.success, expected.success)
            np.testing.assert_array_equal(episode.initial_state, expected.initial_state)
            assert episode.env_states is None
            assert episode.succeeded
            assert episode.reset_args() == (1000 + episode.episode_id, {})
            assert episode.info == {"info": {"success": True}}
        with h5py.File(soft_demos) as h5:
            assert set(h5["traj_0"]) == {"actions", "success", "env_init_state"}


def test_episodes_whose_simulator_states_differ_in_size_validate(tmp_path: Path) -> None:
    """Excavate-v0's clay is a height map drawn per seed, so its particle count, and with it the size of
    the stored simulator state, differs from episode to episode; the actions must still agree."""
    episodes = [make_episode(i) for i in range(3)]
    episodes[1] = replace(episodes[1], initial_state=np.zeros(STATE_DIM + 25, np.float32))
    path = write_demos(tmp_path / "trajectory.h5", ENV_ID, episodes)
    with open_demos(path) as demos:
        assert demos.validate().state_dims == (STATE_DIM, STATE_DIM + 25)
    episodes[2] = replace(episodes[2], actions=np.zeros((6, ACTION_DIM + 1), np.float32))
    path = write_demos(tmp_path / "mixed.h5", ENV_ID, episodes)
    with open_demos(path) as demos:
        with pytest.raises(DemoError, match=r"episodes disagree on the action dimension \(\[7, 8\]\)"):
            demos.validate()


def test_rigid_layout_env_states(tmp_path: Path) -> None:
    episodes = [make_episode(i, with_env_states=True) for i in range(2)]
    path = write_demos(tmp_path / "trajectory.h5", "PickCube-v0", episodes, store_env_states=True)
    with open_demos(tmp_path) as demos:  # a folder holding one .h5 works too
        assert demos.validate().state_dims == (STATE_DIM,)
        episode = demos.episode(1, with_env_states=True)
        np.testing.assert_array_equal(episode.env_states, episodes[1].env_states)
        np.testing.assert_array_equal(demos[1].initial_state, episodes[1].env_states[0])
    assert path.with_suffix(".json").is_file()


def test_reads_what_maniskill2_record_episode_writes(tmp_path: Path) -> None:
    """A toy env under ManiSkill2's own RecordEpisode: the reader must agree with the real recorder."""
    import gymnasium as gym
    from mani_skill2.utils.wrappers import RecordEpisode

    class ToyEnv(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (3,), np.float32)
        control_mode = "pd_joint_pos"

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._episode_seed, self.t = seed, 0
            return np.zeros(2, np.float32), {}

        def step(self, action):
            self.t += 1
            return np.zeros(2, np.float32), 0.0, False, False, {"success": self.t >= 3}

        def get_state(self):
            return np.full(5, self.t, dtype=np.float32)

    gym.register("ToyDemoEnv-v0", entry_point=ToyEnv, max_episode_steps=50)
    env = RecordEpisode(gym.make("ToyDemoEnv-v0"), tmp_path, trajectory_name="trajectory", save_video=False)
    for seed, n_steps in ((7, 4), (8, 3)):
        env.reset(seed=seed)
        for _ in range(n_steps):
            env.step(env.action_space.sample())
    env.close()

    with open_demos(tmp_path / "trajectory.h5", expect_env_id="ToyDemoEnv-v0") as demos:
        summary = demos.validate()
        assert (summary.n_episodes, summary.n_transitions, summary.action_dim) == (2, 7, 3)
        first = demos.episode(0, with_env_states=True)
        assert first.episode_seed == 7 and first.control_mode == "pd_joint_pos"
        assert first.env_states.shape == (5, 5) and first.succeeded
        assert first.reset_args() == (7, {})


def test_wrong_env_id_refused(soft_demos: Path) -> None:
    with pytest.raises(DemoError, match=r"recorded for Fill-v0, not Pour-v0"):
        open_demos(soft_demos, expect_env_id="Pour-v0")


def test_missing_json_refused(soft_demos: Path) -> None:
    soft_demos.with_suffix(".json").unlink()
    with pytest.raises(DemoError, match=r"trajectory\.json is missing"):
        open_demos(soft_demos)


def test_truncated_h5_refused_naming_file(soft_demos: Path) -> None:
    data = soft_demos.read_bytes()
    soft_demos.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoError, match=r"trajectory\.h5: not a readable HDF5 file"):
        open_demos(soft_demos)


def _replace(group: h5py.Group, name: str, data: np.ndarray) -> None:
    del group[name]
    group.create_dataset(name, data=data)


BREAKAGES = {
    "short success": (lambda g: _replace(g, "success", np.zeros(2, bool)), r"success has shape"),
    "nan action": (lambda g: g["actions"].__setitem__((0, 0), np.nan), r"actions contain NaN"),
    "no actions": (lambda g: g.__delitem__("actions"), r"dataset actions is missing"),
    "no state": (lambda g: g.__delitem__("env_init_state"), r"neither env_init_state nor env_states"),
    "env_states rows": (
        lambda g: g.create_dataset("env_states", data=np.zeros((3, STATE_DIM), np.float32)),
        r"env_states has shape \(3, 11\), expected \(7, D\)",
    ),
}


@pytest.mark.parametrize("breakage", sorted(BREAKAGES))
def test_validate_names_broken_episode(soft_demos: Path, breakage: str) -> None:
    break_group, message = BREAKAGES[breakage]
    with h5py.File(soft_demos, "r+") as h5:
        break_group(h5["traj_2"])
    with open_demos(soft_demos) as demos:
        with pytest.raises(DemoError, match=rf"trajectory\.h5: episode 2: .*{message}"):
            demos.validate()
        assert demos.check_episode(1) is None
        assert "episode 2" in demos.check_episode(2)


def test_validate_reports_missing_group_and_step_count(soft_demos: Path) -> None:
    document = json.loads(soft_demos.with_suffix(".json").read_text())
    document["episodes"][1]["elapsed_steps"] = 99
    soft_demos.with_suffix(".json").write_text(json.dumps(document))
    with h5py.File(soft_demos, "r+") as h5:
        del h5["traj_3"]
    with open_demos(soft_demos) as demos:
        with pytest.raises(DemoError, match=r"episode 1: json says 99 steps .* \(and 1 more broken: 3\)"):
            demos.validate()
        with pytest.raises(DemoError, match=r"episode 3: group traj_3 is missing"):
            demos.episode(3)

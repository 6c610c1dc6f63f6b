"""ShardBatchSource: exact resume, bounded memory, coverage, episode split, refusal to mix datasets,
per-batch point resampling, schema-1 shards."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.data import shards
from common.data.loader import LoaderConfig, ShardBatchSource, split_episodes
from common.data.shards import DatasetMeta, DatasetWriter, ShardError
from common.data.source import BatchSource
from common.envs import EnvConfig
from common.policy import PolicyConfig
from learner.config import DataSection
from learner.data import open_training_source
from learner.trainer import Trainer, TrainerConfig

POINTS, STATE_DIM, ACTION_DIM = 16, 5, 4
EPISODE_LENGTHS = {episode_id: 8 + (episode_id * 5) % 9 for episode_id in range(20)}
BATCH = 8


def make_meta(**overrides) -> DatasetMeta:
    fields = dict(
        task="Fill-v0",
        control_mode="pd_joint_delta_pos",
        obs_frame="base",
        n_points=POINTS,
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        action_low=[-1.0] * ACTION_DIM,
        action_high=[1.0] * ACTION_DIM,
        source="trajectory.h5",
    )
    fields.update(overrides)
    return DatasetMeta(**fields)


def episode_columns(episode_id: int, n_steps: int):
    """State encodes (episode, step) so a batch row can be traced back to its source transition."""
    rng = np.random.default_rng(episode_id)
    state = rng.normal(size=(n_steps, STATE_DIM)).astype(np.float32)
    state[:, 0], state[:, 1] = episode_id, np.arange(n_steps)
    obs = {
        "xyz": rng.uniform(-1, 1, (n_steps, POINTS, 3)).astype(np.float32),
        "rgb": (rng.integers(0, 256, (n_steps, POINTS, 3)) / 255).astype(np.float32),
        "state": state,
    }
    return obs, rng.uniform(-1, 1, (n_steps, ACTION_DIM)).astype(np.float32), np.zeros(n_steps, bool)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("loader") / "ds"
    with DatasetWriter(root, make_meta(), transitions_per_shard=30) as writer:
        for episode_id, n_steps in EPISODE_LENGTHS.items():
            writer.add_episode(episode_id, *episode_columns(episode_id, n_steps))
    return root


def make_source(root: Path, seed: int = 0, **config) -> ShardBatchSource:
    settings = dict(max_resident_transitions=100, schedule_batch_size=BATCH, val_fraction=0.2)
    settings.update(config)
    return ShardBatchSource(root, seed=seed, config=LoaderConfig(**settings))


def test_implements_batch_source_contract(dataset_dir: Path) -> None:
    with make_source(dataset_dir) as source:
        assert isinstance(source, BatchSource)
        batch = source.train_batch(BATCH, 0)
        assert set(batch) == {"xyz", "rgb", "state", "action"}
        assert batch["xyz"].shape == (BATCH, POINTS, 3) and batch["state"].shape == (BATCH, STATE_DIM)
        assert all(array.dtype == np.float32 for array in batch.values())
        assert (source.state_dim, source.action_dim) == (STATE_DIM, ACTION_DIM)
        np.testing.assert_array_equal(source.action_low, -np.ones(ACTION_DIM, np.float32))


def test_batches_trace_back_to_source_transitions(dataset_dir: Path) -> None:
    with make_source(dataset_dir) as source:
        batch = source.train_batch(BATCH, 5, include_ids=True)
    for row, (episode_id, step) in enumerate(zip(batch["episode_id"], batch["step_index"], strict=True)):
        obs, actions, _ = episode_columns(int(episode_id), EPISODE_LENGTHS[int(episode_id)])
        np.testing.assert_array_equal(batch["state"][row], obs["state"][step])
        np.testing.assert_array_equal(batch["action"][row], actions[step])
        assert np.abs(batch["xyz"][row] - obs["xyz"][step]).max() < 1e-3


@pytest.mark.parametrize("prefetch", [True, False])
def test_same_seed_and_step_give_same_batch_whatever_came_before(dataset_dir: Path, prefetch: bool) -> None:
    steps = range(0, 3 * 40)
    with make_source(dataset_dir, seed=3) as sequential:
        reference = {step: sequential.train_batch(BATCH, step) for step in steps}
    with make_source(dataset_dir, seed=3, prefetch=prefetch) as resumed:
        for step in (77, 78, 3, 119, 40, 41, 0):  # a resume, jumps back and forth
            for key, array in resumed.train_batch(BATCH, step).items():
                np.testing.assert_array_equal(array, reference[step][key])
    assert not np.array_equal(reference[10]["state"], reference[11]["state"])
    with make_source(dataset_dir, seed=4) as other_seed:
        assert not np.array_equal(other_seed.train_batch(BATCH, 10)["state"], reference[10]["state"])


def test_resident_transitions_stay_within_budget(dataset_dir: Path) -> None:
    budget = 90
    with make_source(dataset_dir, max_resident_transitions=budget) as source:
        assert source.n_train_transitions > budget
        for step in range(2 * source.steps_per_epoch):
            source.train_batch(BATCH, step)
            assert source.resident_transitions <= budget
        assert 0 < source.peak_resident_transitions <= budget
        assert source.shards_loaded > len(source.datasets[0].shards)  # it streamed, not cached everything
        assert source.wait_seconds >= 0.0


def test_budget_smaller_than_two_shards_is_a_clear_error(dataset_dir: Path) -> None:
    with pytest.raises(ValueError, match=r"max_resident_transitions=20 is too small: .*shard-\d+\.msgpack"):
        make_source(dataset_dir, max_resident_transitions=20)


def test_every_train_transition_reachable_and_no_validation_in_training(dataset_dir: Path) -> None:
    with make_source(dataset_dir, seed=1) as source:
        validation = {episode_id for _, episode_id in source.validation_episodes}
        assert len(validation) == round(0.2 * len(EPISODE_LENGTHS))
        drawn = set()
        for step in range(source.steps_per_epoch, 3 * source.steps_per_epoch):
            batch = source.train_batch(BATCH, step, include_ids=True)
            drawn.update(zip(batch["episode_id"].tolist(), batch["step_index"].tolist(), strict=True))
        expected = {(e, t) for e, n in EPISODE_LENGTHS.items() if e not in validation for t in range(n)}
        assert drawn == expected


def test_validation_batches_cover_held_out_episodes_once(dataset_dir: Path) -> None:
    with make_source(dataset_dir) as source:
        batches = list(source.validation_batches(7, include_ids=True))
        again = list(source.validation_batches(7))
    rows = [
        pair for b in batches for pair in zip(b["episode_id"].tolist(), b["step_index"].tolist(), strict=True)
    ]
    validation = {episode_id for _, episode_id in source.validation_episodes}
    assert sorted(rows) == sorted((e, t) for e in validation for t in range(EPISODE_LENGTHS[e]))
    assert [len(b["action"]) for b in batches[:-1]] == [7] * (len(batches) - 1)
    for first, second in zip(batches, again, strict=True):
        np.testing.assert_array_equal(first["state"], second["state"])
    with make_source(dataset_dir, val_fraction=0.0) as no_split:
        assert list(no_split.validation_batches(7)) == []


def test_split_is_stable_under_learner_seed(dataset_dir: Path) -> None:
    with make_source(dataset_dir, seed=0) as first, make_source(dataset_dir, seed=9) as second:
        assert first.validation_episodes == second.validation_episodes
    keys = [("a.h5", i) for i in range(10)]
    train, validation = split_episodes(keys, 0.3, split_seed=0)
    assert len(validation) == 3 and train | validation == set(keys) and not train & validation
    assert split_episodes(keys, 0.3, split_seed=1)[1] != validation


def test_two_datasets_combine_and_mixed_settings_refused(dataset_dir: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    with DatasetWriter(other, make_meta(source="experts.h5")) as writer:
        writer.add_episode(0, *episode_columns(0, 12))
    with make_source([dataset_dir, other], max_resident_transitions=1000, val_fraction=0.0) as both:
        seen = set()
        for step in range(both.steps_per_epoch):
            seen.update(both.train_batch(BATCH, step, include_ids=True)["dataset_index"].tolist())
        assert seen == {0, 1}

    mixed = tmp_path / "mixed"
    with DatasetWriter(mixed, make_meta(control_mode="pd_ee_delta_pose", source="x.h5")) as writer:
        writer.add_episode(0, *episode_columns(0, 12))
    with pytest.raises(ShardError, match="control_mode is 'pd_joint_delta_pos' vs 'pd_ee_delta_pose'"):
        make_source([dataset_dir, mixed])


def test_corrupt_shard_surfaces_in_train_batch(dataset_dir: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    copy.mkdir()
    for path in dataset_dir.iterdir():
        (copy / path.name).write_bytes(path.read_bytes())
    victim = sorted(copy.glob("shard-*.msgpack"))[-1]
    data = bytearray(victim.read_bytes())
    data[-40] ^= 0xFF
    victim.write_bytes(bytes(data))
    with make_source(copy, max_resident_transitions=1000) as source:
        with pytest.raises(ShardError, match=victim.name):
            source.train_batch(BATCH, 0)


def test_trainer_trains_on_shards(dataset_dir: Path) -> None:
    config = TrainerConfig(batch_size=BATCH, updates_per_round=3, validation_batch_size=16)
    with make_source(dataset_dir) as source:
        trainer = Trainer(config, PolicyConfig(backbone="pointnet"), source)
        stats = trainer.train_round()
    assert stats.step == 3 and np.isfinite(stats.train_loss) and np.isfinite(stats.validation_loss)


def demo_action(episode_id: int, step: int) -> np.ndarray:
    """The stored action of (episode, step), the episode's last one past its end."""
    _, action, _ = episode_columns(episode_id, EPISODE_LENGTHS[episode_id])
    return action[min(step, EPISODE_LENGTHS[episode_id] - 1)]


def test_action_chunks_hold_the_next_actions_of_the_same_episode(dataset_dir: Path) -> None:
    chunk = 5
    with make_source(dataset_dir, action_chunk=chunk) as source:
        assert source.action_chunk == chunk
        batches = [source.train_batch(BATCH, step, include_ids=True) for step in range(12)]
        batches += list(source.validation_batches(7, include_ids=True))
    ends_seen = 0
    for batch in batches:
        assert batch["action"].shape == (len(batch["state"]), chunk, ACTION_DIM)
        for row, (episode_id, step) in enumerate(zip(batch["episode_id"], batch["step_index"], strict=True)):
            expected = [demo_action(int(episode_id), int(step) + offset) for offset in range(chunk)]
            np.testing.assert_array_equal(batch["action"][row], np.stack(expected))
            ends_seen += int(step) + chunk > EPISODE_LENGTHS[int(episode_id)]
    assert ends_seen > 0  # some chunks ran past their episode's end and repeat its last action


def test_a_trainer_refuses_batches_of_another_chunk(dataset_dir: Path) -> None:
    config = TrainerConfig(batch_size=BATCH, updates_per_round=2, validation_batch_size=16)
    with make_source(dataset_dir, action_chunk=3) as source:
        with pytest.raises(ValueError, match="action_chunk = 1 but the batches hold chunks of 3"):
            Trainer(config, PolicyConfig(backbone="pointnet"), source)
        trainer = Trainer(config, PolicyConfig(backbone="pointnet", action_chunk=3), source)
        stats = trainer.train_round()
    assert stats.step == 2 and np.isfinite(stats.train_loss) and np.isfinite(stats.validation_loss)


GOAL_POINTS = 3
LAYOUTS = {"state_layout": (("qpos", 2), ("qvel", 2), ("goal_pos", 1)),
           "action_layout": (("arm", 3), ("gripper", 1))}


@pytest.fixture(scope="module")
def goal_dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Clouds of POINTS scene points then GOAL_POINTS goal markers (rgb -1), with state/action layouts."""
    root = tmp_path_factory.mktemp("goal") / "ds"
    meta = make_meta(n_points=POINTS, goal_points=GOAL_POINTS, **LAYOUTS)
    with DatasetWriter(root, meta, transitions_per_shard=30) as writer:
        for episode_id, n_steps in EPISODE_LENGTHS.items():
            obs, actions, success = episode_columns(episode_id, n_steps)
            goal = np.full((n_steps, GOAL_POINTS, 3), 0.25, np.float32) + episode_id / 100
            obs["xyz"] = np.concatenate([obs["xyz"], goal], axis=1)
            obs["rgb"] = np.concatenate([obs["rgb"], np.full_like(goal, -1.0)], axis=1)
            writer.add_episode(episode_id, obs, actions, success)
    return root


def stored_cloud(episode_id: int, step: int) -> np.ndarray:
    obs, _, _ = episode_columns(episode_id, EPISODE_LENGTHS[episode_id])
    return obs["xyz"][step]


def test_each_batch_draws_a_fresh_subset_of_the_stored_cloud(goal_dataset_dir: Path) -> None:
    subsets: dict[tuple[int, int], set[frozenset[int]]] = {}
    with make_source(goal_dataset_dir, points=6) as source:
        assert source.points_per_obs == 6 + GOAL_POINTS
        assert (source.qvel_dims, source.gripper_dims) == ((2, 3), (3,))
        for step in range(30):
            batch = source.train_batch(BATCH, step, include_ids=True)
            assert batch["xyz"].shape == (BATCH, 6 + GOAL_POINTS, 3)
            ids = zip(batch["episode_id"], batch["step_index"], strict=True)
            for row, (episode_id, index) in enumerate(ids):
                cloud = stored_cloud(int(episode_id), int(index))
                distance = np.abs(batch["xyz"][row, :6, None, :] - cloud[None]).max(axis=-1)
                assert distance.min(axis=1).max() < 1e-3  # every point is one of the stored points
                chosen = frozenset(distance.argmin(axis=1).tolist())
                assert len(chosen) == 6  # without replacement
                subsets.setdefault((int(episode_id), int(index)), set()).add(chosen)
                assert np.all(batch["rgb"][row, 6:] == -1.0)  # goal markers kept, at the end
        again = source.train_batch(BATCH, 7)
    with make_source(goal_dataset_dir, points=6) as fresh:
        np.testing.assert_array_equal(fresh.train_batch(BATCH, 7)["xyz"], again["xyz"])
    assert any(len(drawn) > 1 for drawn in subsets.values())


def test_validation_takes_the_first_points_and_goal_points_can_be_dropped(goal_dataset_dir: Path) -> None:
    with make_source(goal_dataset_dir, points=5, goal_points=False) as source:
        assert source.points_per_obs == 5
        batch = next(source.validation_batches(4, include_ids=True))
        for row in range(4):
            cloud = stored_cloud(int(batch["episode_id"][row]), int(batch["step_index"][row]))
            assert np.abs(batch["xyz"][row] - cloud[:5]).max() < 1e-3
        assert np.all(source.train_batch(BATCH, 0)["rgb"] >= 0.0)


def test_without_resampling_every_batch_takes_the_first_stored_points(goal_dataset_dir: Path) -> None:
    with make_source(goal_dataset_dir, points=6, resample_points=False) as source:
        for step in (0, 1, 5):
            batch = source.train_batch(BATCH, step, include_ids=True)
            for row in range(BATCH):
                cloud = stored_cloud(int(batch["episode_id"][row]), int(batch["step_index"][row]))
                assert np.abs(batch["xyz"][row, :6] - cloud[:6]).max() < 1e-3
            assert np.all(batch["rgb"][:, 6:] == -1.0)


def test_xyz_jitter_moves_scene_points_only(goal_dataset_dir: Path) -> None:
    with make_source(goal_dataset_dir, xyz_jitter=0.01) as jittered, make_source(goal_dataset_dir) as plain:
        noisy, clean = jittered.train_batch(BATCH, 3), plain.train_batch(BATCH, 3)
    offset = noisy["xyz"][:, :POINTS] - clean["xyz"][:, :POINTS]
    assert 0.007 < offset.std() < 0.013
    np.testing.assert_array_equal(noisy["xyz"][:, POINTS:], clean["xyz"][:, POINTS:])
    np.testing.assert_array_equal(noisy["rgb"], clean["rgb"])


def test_more_points_than_stored_is_a_clear_error(goal_dataset_dir: Path) -> None:
    with pytest.raises(ValueError, match="store 16 points per cloud"):
        make_source(goal_dataset_dir, points=POINTS + 1)


def test_schema_1_shards_still_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A dataset written by the schema-1 code: no goal points, no layouts in its meta."""
    new_fields = ("goal_points", "state_layout", "action_layout")
    plain_to_dict = DatasetMeta.to_dict
    monkeypatch.setattr(shards, "SCHEMA_VERSION", 1)
    monkeypatch.setattr(DatasetMeta, "to_dict",
                        lambda self: {k: v for k, v in plain_to_dict(self).items() if k not in new_fields})
    root = tmp_path / "v1"
    with DatasetWriter(root, make_meta(), transitions_per_shard=30) as writer:
        writer.add_episode(0, *episode_columns(0, 12))
        writer.add_episode(1, *episode_columns(1, 9))
    monkeypatch.undo()
    manifest = (root / "manifest.json").read_text()
    assert '"schema_version": 1' in manifest and "state_layout" not in manifest
    with make_source(root, max_resident_transitions=1000) as source:
        assert source.datasets[0].meta.goal_points == 0 and source.qvel_dims == ()
        batch = source.train_batch(BATCH, 0, include_ids=True)
        episode_id, step = int(batch["episode_id"][0]), int(batch["step_index"][0])
        expected = episode_columns(episode_id, EPISODE_LENGTHS[episode_id])[0]["state"][step]
        np.testing.assert_array_equal(batch["state"][0], expected)
    with pytest.raises(ValueError, match="qvel"):
        Trainer(TrainerConfig(batch_size=4, updates_per_round=1), PolicyConfig(qvel="drop"),
                make_source(root, max_resident_transitions=1000))


def test_learner_split_does_not_move_with_the_run_seed(goal_dataset_dir: Path) -> None:
    env = EnvConfig(task="Fill-v0", obs_frame="base", n_points=8)
    data = DataSection(val_fraction=0.2)
    first = open_training_source(env, goal_dataset_dir, 0, data)
    second = open_training_source(env, goal_dataset_dir, 7, data)
    other_split = open_training_source(env, goal_dataset_dir, 0, DataSection(val_fraction=0.2, split_seed=1))
    fixed = open_training_source(env, goal_dataset_dir, 0,
                                 DataSection(val_fraction=0.2, resample_points=False))
    try:
        assert first.validation_episodes == second.validation_episodes
        assert other_split.validation_episodes != first.validation_episodes
        assert first.points_per_obs == 8  # goal points dropped: the env does not ask for them
        assert not np.array_equal(first.train_batch(BATCH, 0)["state"], second.train_batch(BATCH, 0)["state"])
        assert first.point_sampler.resample and not fixed.point_sampler.resample
    finally:
        for source in (first, second, other_split, fixed):
            source.close()


def test_state_statistics_cover_exactly_the_training_split(dataset_dir: Path) -> None:
    with make_source(dataset_dir) as source:
        mean, std = source.state_statistics()
        validation = {episode_id for _, episode_id in source.validation_episodes}
    states = np.concatenate([episode_columns(e, n)[0]["state"] for e, n in EPISODE_LENGTHS.items()
                             if e not in validation]).astype(np.float64)
    np.testing.assert_allclose(mean, states.mean(axis=0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(std, states.std(axis=0), rtol=1e-6)

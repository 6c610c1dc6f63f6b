"""Shard format: round trip, float16 bounds, integrity checks, crash safety and resumable writing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from common import atomic
from common.data import shards
from common.data.shards import (
    MANIFEST_NAME,
    DatasetMeta,
    DatasetWriter,
    ShardError,
    check_compatible,
    decode_shard,
    open_dataset,
    stack_observations,
)

POINTS, STATE_DIM, ACTION_DIM = 32, 9, 7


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


def make_episode(episode_id: int, n_steps: int, points: int = POINTS, scale: float = 1.0):
    """Obs columns, actions, success of a plausible episode (points within ``scale`` metres)."""
    rng = np.random.default_rng(episode_id)
    obs = {
        "xyz": rng.uniform(-scale, scale, (n_steps, points, 3)).astype(np.float32),
        "rgb": (rng.integers(0, 256, (n_steps, points, 3)) / 255.0).astype(np.float32),
        "state": rng.normal(size=(n_steps, STATE_DIM)).astype(np.float32),
    }
    actions = rng.uniform(-1, 1, (n_steps, ACTION_DIM)).astype(np.float32)
    success = np.arange(n_steps) >= n_steps - 3
    return obs, actions, success


EPISODE_LENGTHS = {0: 12, 1: 9, 2: 15, 3: 7, 4: 11, 5: 10, 6: 8}


def write_dataset(out_dir: Path, episode_ids=EPISODE_LENGTHS, meta: DatasetMeta | None = None) -> Path:
    with DatasetWriter(out_dir, meta or make_meta(), transitions_per_shard=25) as writer:
        for episode_id in episode_ids:
            writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
    return out_dir


def test_round_trip_transitions_and_counts(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds")
    dataset = open_dataset(root)
    assert len(dataset.shards) > 1
    assert dataset.n_transitions == sum(EPISODE_LENGTHS.values())
    assert dataset.episode_lengths == EPISODE_LENGTHS
    seen = []
    for block in dataset.episodes():
        obs, actions, success = make_episode(block.episode_id, EPISODE_LENGTHS[block.episode_id])
        assert block.xyz.dtype == np.float16
        assert np.abs(block.xyz.astype(np.float32) - obs["xyz"]).max() < 1e-3
        assert np.abs(block.rgb.astype(np.float32) - obs["rgb"]).max() < 1 / 255
        np.testing.assert_array_equal(block.state, obs["state"])
        np.testing.assert_array_equal(block.action, actions)
        np.testing.assert_array_equal(block.success, success)
        np.testing.assert_array_equal(block.step, np.arange(len(actions)))
        assert block.done.tolist() == [False] * (len(actions) - 1) + [True]
        seen.append(block.episode_id)
    assert seen == list(EPISODE_LENGTHS)


def test_manifest_layout(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with DatasetWriter(root, make_meta(), transitions_per_shard=25) as writer:
        for episode_id in (0, 1, 2):
            writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
        writer.exclude_episode(3, "converted replay no longer succeeds")
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    assert manifest["schema_version"] == shards.SCHEMA_VERSION and manifest["complete"] is True
    meta = manifest["meta"]
    assert (meta["task"], meta["control_mode"]) == ("Fill-v0", "pd_joint_delta_pos")
    assert meta["obs_frame"] == "base"
    assert (meta["n_points"], meta["state_dim"], meta["action_dim"]) == (POINTS, STATE_DIM, ACTION_DIM)
    assert meta["action_low"] == [-1.0] * ACTION_DIM and meta["action_high"] == [1.0] * ACTION_DIM
    assert manifest["source_episode_ids"] == [0, 1, 2]
    reason = "converted replay no longer succeeds"
    assert manifest["excluded_episodes"] == [{"episode_id": 3, "reason": reason}]
    assert manifest["n_transitions"] == 12 + 9 + 15
    for entry in manifest["shards"]:
        data = (root / entry["file"]).read_bytes()
        assert entry["sha256"] == shards.hashlib.sha256(data).hexdigest() and entry["n_bytes"] == len(data)
        assert entry["n_transitions"] == sum(e["n_transitions"] for e in entry["episodes"])
        assert entry["dtypes"]["xyz"] == "float16"
        header, _ = decode_shard(data, root / entry["file"])
        assert header["meta"] == meta and header["columns"]["xyz"]["dtype"] == "<f2"


def test_float16_bounds_and_float32_fallback(tmp_path: Path) -> None:
    near = write_dataset(tmp_path / "near", episode_ids=[0])
    [shard] = open_dataset(near).shards
    obs, _, _ = make_episode(0, EPISODE_LENGTHS[0])
    [block] = open_dataset(near).read_shard(shard)
    measured = float(np.abs(block.xyz.astype(np.float32) - obs["xyz"]).max())
    assert shard.dtypes["xyz"] == "float16" and measured <= shards.XYZ_GRID_M / 2 + 1e-7  # 0.25 mm
    assert shard.max_abs_error["xyz"] == pytest.approx(measured)
    assert shard.max_abs_error["rgb"] < 1 / 255

    with DatasetWriter(tmp_path / "far", make_meta(), transitions_per_shard=25) as writer:
        writer.add_episode(0, *make_episode(0, 10, scale=6.0))  # fp16 step at 4-8 m is ~4 mm
    [far] = open_dataset(tmp_path / "far").shards
    assert far.dtypes["xyz"] == "float32" and far.dtypes["rgb"] == "float16"
    [block] = open_dataset(tmp_path / "far").read_shard(far)
    np.testing.assert_array_equal(block.xyz, make_episode(0, 10, scale=6.0)[0]["xyz"])


def test_goal_cloud_marker_exact_in_float16(tmp_path: Path) -> None:
    meta = make_meta(task="Pinch-v0", goal_cloud=True)
    obs, actions, success = make_episode(0, 5, points=2 * POINTS)
    obs["rgb"][:, POINTS:] = -1.0
    with DatasetWriter(tmp_path / "ds", meta) as writer:
        writer.add_episode(0, obs, actions, success)
    dataset = open_dataset(tmp_path / "ds")
    [block] = dataset.read_shard(dataset.shards[0])
    assert block.rgb.dtype == np.float16 and block.xyz.shape == (5, 2 * POINTS, 3)
    assert np.all(block.rgb[:, POINTS:] == -1.0)
    levels = np.arange(256, dtype=np.float32) / 255
    assert np.abs(levels.astype(np.float16).astype(np.float32) - levels).max() < 0.5 / 255


def test_tampered_byte_refused_naming_file_and_episode(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds")
    dataset = open_dataset(root)
    shard = dataset.shards[1]
    path = root / shard.file
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(ShardError, match=rf"{shard.file}: shard does not match its sha256") as caught:
        dataset.read_shard(shard)
    assert caught.value.episode_id in dict(shard.episodes)
    assert f"episode {caught.value.episode_id}" in str(caught.value)
    with pytest.raises(ShardError, match=shard.file):
        dataset.verify()


def test_truncated_shard_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds")
    dataset = open_dataset(root)
    shard = dataset.shards[0]
    path = root / shard.file
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ShardError, match=rf"{shard.file}: shard is shorter than the manifest says") as caught:
        dataset.read_shard(shard)
    assert caught.value.episode_id in dict(shard.episodes)
    with pytest.raises(ShardError, match=rf"{shard.file}: truncated shard"):
        decode_shard(data[:-3], path)  # even without a manifest: the trailer is missing


def _failing_fsync(monkeypatch: pytest.MonkeyPatch, fail_on_call: int) -> None:
    """Make the n-th fsync raise, as a full disk or a killed process would interrupt a write."""
    calls = {"n": 0}
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        calls["n"] += 1
        if calls["n"] == fail_on_call:
            raise OSError(28, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", fsync)


def test_crash_mid_shard_write_leaves_no_partial_file(tmp_path: Path, monkeypatch) -> None:
    root = tmp_path / "ds"
    writer = DatasetWriter(root, make_meta(), transitions_per_shard=25)
    for episode_id in (0, 1, 2):  # 36 transitions: one shard and its manifest, 2 fsyncs
        writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
    before = sorted(p.name for p in root.iterdir())
    manifest_before = (root / MANIFEST_NAME).read_text()
    _failing_fsync(monkeypatch, fail_on_call=1)
    with pytest.raises(OSError, match="No space left"):
        for episode_id in (3, 4, 5):
            writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
    assert sorted(p.name for p in root.iterdir()) == before
    assert (root / MANIFEST_NAME).read_text() == manifest_before
    with pytest.raises(ShardError, match="did not finish"):
        open_dataset(root)
    assert open_dataset(root, allow_incomplete=True).episode_ids == [0, 1, 2]


def test_crash_mid_manifest_write_keeps_old_manifest_and_adopts_shard(tmp_path: Path, monkeypatch) -> None:
    root = tmp_path / "ds"
    writer = DatasetWriter(root, make_meta(), transitions_per_shard=25)
    for episode_id in (0, 1, 2):
        writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
    manifest_before = (root / MANIFEST_NAME).read_text()
    _failing_fsync(monkeypatch, fail_on_call=2)  # the shard lands, its manifest update does not
    with pytest.raises(OSError):
        for episode_id in (3, 4, 5):
            writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
    assert (root / MANIFEST_NAME).read_text() == manifest_before
    assert not list(root.glob(".*.tmp"))
    monkeypatch.undo()
    (root / ".shard-00009.msgpack.x1y2.tmp").write_bytes(b"left by a killed process")
    resumed = DatasetWriter(root, make_meta(), transitions_per_shard=25)
    assert resumed.finished_episode_ids() == {0, 1, 2, 3, 4, 5}
    assert not list(root.glob(".*.tmp"))


def test_a_shard_closes_at_its_byte_bound_so_big_episodes_resume_one_by_one(tmp_path: Path) -> None:
    """Soft-body clouds make an episode megabytes: the byte bound closes a shard after each such episode
    long before the transition bound, so an interrupted conversion keeps every finished episode."""
    root = tmp_path / "ds"
    episode_bytes = make_episode(0, EPISODE_LENGTHS[0])[0]["xyz"].nbytes
    writer = DatasetWriter(root, make_meta(), transitions_per_shard=10_000, bytes_per_shard=episode_bytes)
    for episode_id in (0, 1, 2):
        writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
    del writer  # the process dies here, before close()
    resumed = DatasetWriter(root, make_meta(), transitions_per_shard=10_000, bytes_per_shard=episode_bytes)
    assert resumed.finished_episode_ids() == {0, 1, 2}
    assert [shard.episodes for shard in open_dataset(root, allow_incomplete=True).shards] == [
        ((0, 12),), ((1, 9),), ((2, 15),)]
    with pytest.raises(ValueError, match="must be positive"):
        DatasetWriter(tmp_path / "other", make_meta(), bytes_per_shard=0)


def test_resumed_conversion_skips_finished_and_matches_clean_run(tmp_path: Path) -> None:
    clean = tmp_path / "clean"
    with DatasetWriter(clean, make_meta(), transitions_per_shard=25) as writer:
        for episode_id in EPISODE_LENGTHS:
            writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
        writer.exclude_episode(7, "replay failed")

    resumed = tmp_path / "resumed"
    with pytest.raises(RuntimeError, match="actor died"):
        with DatasetWriter(resumed, make_meta(), transitions_per_shard=25) as writer:
            for episode_id in (0, 1, 2, 3):
                writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
            raise RuntimeError("actor died")
    with DatasetWriter(resumed, make_meta(), transitions_per_shard=25) as writer:
        finished = writer.finished_episode_ids()
        assert finished == {0, 1, 2}  # episode 3 was still buffered: it is converted again
        for episode_id in EPISODE_LENGTHS:
            if episode_id not in finished:
                writer.add_episode(episode_id, *make_episode(episode_id, EPISODE_LENGTHS[episode_id]))
        writer.exclude_episode(7, "replay failed")
    assert sorted(p.name for p in resumed.iterdir()) == sorted(p.name for p in clean.iterdir())
    for path in clean.iterdir():
        assert (resumed / path.name).read_bytes() == path.read_bytes(), path.name


def test_duplicate_and_bad_episodes_refused(tmp_path: Path) -> None:
    writer = DatasetWriter(tmp_path / "ds", make_meta())
    obs, actions, success = make_episode(0, 6)
    writer.add_episode(0, obs, actions, success)
    with pytest.raises(ValueError, match="episode 0 is already in"):
        writer.add_episode(0, obs, actions, success)
    with pytest.raises(ValueError, match="episode 0 is already in"):
        writer.exclude_episode(0, "twice")
    final_too = {**obs, "xyz": np.concatenate([obs["xyz"], obs["xyz"][-1:]])}
    with pytest.raises(ValueError, match=r"episode 1: obs xyz .* not the final one"):
        writer.add_episode(1, final_too, actions, success)
    with pytest.raises(ValueError, match="episode 1: obs state contains NaN"):
        writer.add_episode(1, {**obs, "state": np.full_like(obs["state"], np.nan)}, actions, success)
    with pytest.raises(ValueError, match=r"episode 1: rgb must lie in \[0, 1\]"):
        writer.add_episode(1, {**obs, "rgb": obs["rgb"] * 255}, actions, success)
    with pytest.raises(ValueError, match=r"actions should be \(T>0, 7\)"):
        writer.add_episode(1, obs, actions[:, :3], success)


def test_writer_refuses_folder_with_other_settings(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", episode_ids=[0])
    with pytest.raises(ShardError, match="other settings .*control_mode differ"):
        DatasetWriter(root, make_meta(control_mode="pd_ee_delta_pose"))


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"control_mode": "pd_ee_delta_pose"}, "control_mode"),
        ({"obs_frame": "ee"}, "obs_frame"),
        ({"n_points": POINTS // 2}, "n_points"),
    ],
)
def test_mixing_datasets_refused(tmp_path: Path, change: dict, field: str) -> None:
    first = open_dataset(write_dataset(tmp_path / "a", episode_ids=[0]))
    meta = make_meta(source="other.h5", **change)
    other_dir = tmp_path / "b"
    with DatasetWriter(other_dir, meta) as writer:
        writer.add_episode(0, *make_episode(0, 5, points=meta.n_points))
    with pytest.raises(ShardError, match=rf"cannot combine .*: {field} is"):
        check_compatible([first, open_dataset(other_dir)])


def test_same_episodes_twice_refused(tmp_path: Path) -> None:
    first = open_dataset(write_dataset(tmp_path / "a", episode_ids=[0, 1]))
    again = open_dataset(write_dataset(tmp_path / "b", episode_ids=[1, 2]))
    with pytest.raises(ShardError, match="episode 1 of source 'trajectory.h5' is in both"):
        check_compatible([first, again])


def test_stack_observations() -> None:
    steps = [{"xyz": np.zeros((4, 3)), "rgb": np.ones((4, 3)), "state": np.arange(2.0), "extra": 1}] * 3
    stacked = stack_observations(steps)
    assert set(stacked) == {"xyz", "rgb", "state"} and stacked["xyz"].shape == (3, 4, 3)


def test_edited_manifest_is_refused(tmp_path: Path) -> None:
    """A shard entry deleted from a finished manifest: refused, not trained on part of the data."""
    root = write_dataset(tmp_path / "ds")
    manifest_path = root / MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text())
    assert manifest["n_shards"] > 1
    manifest["shards"] = manifest["shards"][1:]
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match="n_shards, n_episodes, n_transitions, source_episode_ids disagree"):
        open_dataset(root)
    without_totals = {key: value for key, value in manifest.items()
                      if key not in ("n_shards", "n_episodes", "n_transitions", "source_episode_ids")}
    manifest_path.write_text(json.dumps(without_totals))
    with pytest.raises(ShardError, match="lacks n_shards, n_episodes, n_transitions, source_episode_ids"):
        open_dataset(root)

    kept = manifest["shards"]
    episode_ids = sorted(e["episode_id"] for shard in kept for e in shard["episodes"])
    manifest.update(n_shards=len(kept), n_transitions=sum(shard["n_transitions"] for shard in kept),
                    n_episodes=len(episode_ids), source_episode_ids=episode_ids)
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match="shard-00000.msgpack on disk but not in the finished manifest"):
        open_dataset(root)

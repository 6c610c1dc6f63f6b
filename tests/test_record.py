"""``actors.record`` on the real simulator and a real Ray cluster: expert episodes straight into shards,
the same transitions as ``actors.generate`` followed by ``actors.convert``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_convert import generate_demos

from actors import record as record_cli
from actors.convert import convert, print_summary
from actors.record import record
from common.cli import run_cli
from common.data.loader import LoaderConfig, ShardBatchSource
from common.data.shards import MANIFEST_NAME, ShardError, open_dataset
from common.envs import EnvConfig

SEEDS = (20, 21)
PICK_ENV = EnvConfig(task="PickCube-v0", n_points=256, goal_points=50, sim_device="cpu")


def record_pick(out: Path, episodes: int, seed: int, **kwargs):
    return record(PICK_ENV, out, episodes, seed=seed, workers=2, progress=False, **kwargs)


@pytest.fixture(scope="module")
def recorded(ray_cluster, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("recorded") / "shards"
    summary = record_pick(out, len(SEEDS), SEEDS[0])
    assert (summary.n_converted, summary.n_excluded, summary.worker_restarts) == (2, 0, 0)
    return out


@pytest.fixture(scope="module")
def converted(ray_cluster, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("generated")
    demos = generate_demos(root / "demos", "PickCube-v0", len(SEEDS), SEEDS[0])
    summary = convert(demos, root / "shards", PICK_ENV, workers=2, progress=False)
    assert summary.n_converted == 2
    return root / "shards"


@pytest.mark.slow
def test_direct_recording_gives_the_transitions_of_generate_then_convert(recorded: Path,
                                                                        converted: Path) -> None:
    direct, reference = open_dataset(recorded), open_dataset(converted)
    assert direct.episode_ids == list(SEEDS)  # ids are the reset seeds
    theirs_meta = reference.meta.to_dict()
    differing = {key for key, value in direct.meta.to_dict().items() if theirs_meta[key] != value}
    assert differing == {"source"} and direct.meta.source.startswith("actors.record:PickCube-v0 expert")
    for mine, theirs in zip(direct.episodes(), reference.episodes(), strict=True):
        assert mine.n_transitions == theirs.n_transitions and mine.success[-1] and theirs.success[-1]
        # The same joint targets become the same delta actions; contact physics amplifies float rounding
        # later in an episode, so the match is tight, not bitwise.
        np.testing.assert_allclose(mine.action, theirs.action, atol=1e-3)
        np.testing.assert_allclose(mine.state[:, :7], theirs.state[:, :7], atol=1e-2)
        # Before the grasp the clouds are the same points (both paths draw the same subsets per seed), up
        # to a float16 rounding step in the shards; colours to one 8-bit level, as the robot is flat
        # shaded (common/envs/robot_meshes.py), from screen-space derivatives that float rounding of
        # its pose can tip across a level (7 of 18,360 values in a CI run).
        np.testing.assert_allclose(mine.xyz[:20].astype(np.float32), theirs.xyz[:20].astype(np.float32),
                                   atol=1e-3)
        np.testing.assert_allclose(mine.rgb[:20].astype(np.float32), theirs.rgb[:20].astype(np.float32),
                                   rtol=0, atol=1.5 / 255)


@pytest.mark.slow
def test_recorded_shards_train(recorded: Path) -> None:
    config = LoaderConfig(val_fraction=0.5, prefetch=False)
    with ShardBatchSource([recorded], seed=0, config=config) as source:
        batch = source.train_batch(8, step=0)
    assert batch["xyz"].shape == (8, 256 + 50, 3) and batch["action"].shape == (8, 8)
    assert (batch["rgb"][:, -50:] == -1).all()  # the goal points


@pytest.mark.slow
def test_rerun_skips_recorded_seeds(recorded: Path) -> None:
    before = (recorded / MANIFEST_NAME).read_bytes()
    summary = record_pick(recorded, len(SEEDS), SEEDS[0])
    assert (summary.n_skipped, summary.n_converted) == (2, 0)
    assert (recorded / MANIFEST_NAME).read_bytes() == before


@pytest.mark.slow
def test_failed_expert_episode_is_excluded_with_its_reason(ray_cluster, tmp_path: Path) -> None:
    summary = record_pick(tmp_path / "shards", 1, 30, max_steps=8)
    assert (summary.n_converted, summary.n_excluded) == (0, 1)
    manifest = json.loads((tmp_path / "shards" / MANIFEST_NAME).read_text())
    [excluded] = manifest["excluded_episodes"]
    assert excluded["episode_id"] == 30 and "no success within 8 steps" in excluded["reason"]


@pytest.mark.slow
def test_keep_failed_keeps_the_cut_episode_counted_and_marked(ray_cluster, tmp_path: Path, capsys) -> None:
    """The soft-body path tests record only the first steps of a long plan this way."""
    out = tmp_path / "shards"
    summary = record_pick(out, 1, 30, max_steps=8, keep_failed=True)
    assert (summary.n_converted, summary.n_excluded, summary.n_transitions) == (1, 0, 8)
    assert list(summary.kept_unsuccessful) == [30]
    assert summary.kept_unsuccessful[30].startswith("no success within 8 steps")
    dataset = open_dataset(out)
    [episode] = dataset.episodes()
    assert episode.n_transitions == 8 and not episode.success.any() and not dataset.excluded
    assert dataset.meta.source.endswith(", unsuccessful episodes kept")
    with pytest.raises(ShardError, match="source differ"):  # no resume that would mix the two kinds
        record_pick(out, 2, 30, max_steps=8)
    print_summary(summary, done="recorded")
    printed = capsys.readouterr().out
    assert "kept unsuccessful episode 30 (--keep-failed): no success within 8 steps" in printed


@pytest.mark.slow
def test_an_episode_that_overruns_its_time_limit_on_every_try_is_lost_and_reported(ray_cluster,
                                                                                   tmp_path: Path) -> None:
    """Eight rendered steps take far more than 0.01 s, so each try overruns as a hung simulator would:
    its worker is killed and replaced, and after three tries the episode is lost, said so, not waited
    on for ever; no shard claims it."""
    summary = record_pick(tmp_path / "shards", 1, 30, max_steps=8, time_limit=0.01)
    assert summary.lost_episodes == [30] and summary.n_converted == 0 and summary.worker_restarts == 3
    assert all("no answer within its 0.01 s time limit" in crash for crash in summary.worker_crashes)
    assert not (tmp_path / "shards" / MANIFEST_NAME).exists()


@pytest.mark.parametrize(("extra", "message"), [
    (["--task", "Pinch-v0"], "no scripted expert"),
    (["--task", "PickCube-v0", "--control-mode", "pd_ee_delta_pose"], "invalid choice"),
    (["--task", "PickCube-v0", "--episodes", "0"], "--episodes must be at least 1"),
    (["--task", "PickCube-v0", "--frame", "camera"], "invalid choice"),
    (["--task", "PickCube-v0", "--episode-time-limit", "-1"], "--episode-time-limit must be >= 0 seconds"),
])
def test_bad_arguments_are_refused_and_write_nothing(extra, message, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    try:
        code = run_cli(record_cli.main, ["--out", str(out), *extra])
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    assert code == 2 and message in capsys.readouterr().err
    assert not out.exists()


def test_help_explains_the_command(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        record_cli.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for phrase in ("--task", "--episodes", "--seed", "--out", "--n-points", "--goal-points", "--control-mode",
                   "actors.generate", "resume", "RAY_ADDRESS"):
        assert phrase in text


@pytest.mark.slow
def test_a_seed_gives_the_same_episode_whatever_the_worker_recorded_before() -> None:
    """A plain ManiSkill2 reset kept PhysX state: seed 6 after seed 0 differed from step 34 on."""
    from actors.convert import ConversionPlan
    from actors.experts.base import SOURCE_CONTROL_MODE, SUCCESS_HOLD_STEPS
    from actors.record import RecordingWorker
    from common.envs import EnvConfig

    plan = ConversionPlan(EnvConfig(task="PickCube-v0", sim_device="cpu", n_points=64),
                          source_mode=SOURCE_CONTROL_MODE)

    def recorded(seeds: list[int]):
        worker = RecordingWorker(plan, None, SUCCESS_HOLD_STEPS, False)
        assert worker.start()[1] is None
        try:
            return [worker.record(seed) for seed in seeds][-1]
        finally:
            worker.env.close()

    after_another, alone = recorded([0, 6]), recorded([6])
    assert after_another.success and alone.success
    np.testing.assert_array_equal(after_another.actions, alone.actions)
    np.testing.assert_array_equal(after_another.obs["state"], alone.obs["state"])
    np.testing.assert_array_equal(after_another.obs["xyz"], alone.obs["xyz"])

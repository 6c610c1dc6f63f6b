"""``actors.convert`` on the real simulator and a real Ray cluster, with demos from the scripted experts."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from actors import convert as convert_cli
from actors import generate
from actors.convert import ConversionPlan, ConversionWorker, convert
from common.cli import run_cli
from common.data.demos import open_demos
from common.data.loader import LoaderConfig, ShardBatchSource
from common.data.shards import MANIFEST_NAME, ShardError, open_dataset
from common.envs import EnvConfig

ARM_DELTA_LIMIT = 0.1  # rad per step: pd_joint_delta_pos's arm range, normalised to [-1, 1]


def generate_demos(out: Path, task: str, episodes: int, seed: int, *extra: str) -> Path:
    code = run_cli(generate.main, ["--task", task, "--episodes", str(episodes), "--workers", "2",
                                   "--out", str(out), "--seed", str(seed), "--sim-device", "cpu", *extra])
    assert code == 0
    return out / "trajectory.h5"


PICK_ENV = EnvConfig(task="PickCube-v0", sim_device="cpu")


def convert_pick(demos: Path, out: Path, **kwargs):
    return convert(demos, out, PICK_ENV, workers=2, progress=False, **kwargs)


def shard_digests(root: Path) -> list[tuple[str, str, int]]:
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    return [(s["file"], s["sha256"], s["n_transitions"]) for s in manifest["shards"]]


def check_against_source(demos_path: Path, dataset_root: Path, arm_joints: int) -> None:
    """Counts, flags and actions of the shards agree with the demo they were converted from."""
    dataset = open_dataset(dataset_root)
    with open_demos(demos_path) as demos:
        assert dataset.episode_ids == demos.episode_ids
        for block in dataset.episodes():
            source = demos.episode(block.episode_id)
            assert block.n_transitions == source.n_steps  # no step was clipped and split
            assert block.success[-1] and source.succeeded  # flags may shift a step or two: physics is chaotic
            assert block.done[-1] and not block.done[:-1].any()
            np.testing.assert_array_equal(block.step, np.arange(source.n_steps))
            assert block.xyz.shape == (source.n_steps, dataset.meta.n_points, 3)
            assert ((block.rgb >= 0) & (block.rgb <= 1)).all()
            # delta action = recorded absolute joint target - measured joints (the state starts with qpos)
            qpos = block.state[:, :arm_joints]
            targets = qpos + block.action[:, :arm_joints] * ARM_DELTA_LIMIT
            np.testing.assert_allclose(targets, source.actions[:, :arm_joints], atol=1e-5)
            np.testing.assert_array_equal(block.action[:, arm_joints:], source.actions[:, arm_joints:])


@pytest.fixture(scope="module")
def pick_demos(ray_cluster, tmp_path_factory) -> Path:
    return generate_demos(tmp_path_factory.mktemp("pick-demos"), "PickCube-v0", 2, 20)


@pytest.fixture(scope="module")
def pick_shards(pick_demos: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pick-shards") / "shards"
    summary = convert_pick(pick_demos, out)
    assert (summary.n_converted, summary.n_excluded, summary.worker_restarts) == (2, 0, 0)
    return out


@pytest.mark.slow
def test_transitions_and_counts_match_the_source(pick_demos: Path, pick_shards: Path) -> None:
    check_against_source(pick_demos, pick_shards, arm_joints=7)
    manifest = json.loads((pick_shards / MANIFEST_NAME).read_text())
    assert manifest["complete"] and manifest["excluded_episodes"] == []
    assert manifest["meta"]["control_mode"] == "pd_joint_delta_pos" and manifest["meta"]["obs_frame"] == "ee"


@pytest.mark.slow
def test_shards_load_into_training_batches(pick_shards: Path) -> None:
    dataset = open_dataset(pick_shards)
    config = LoaderConfig(val_fraction=0.5, prefetch=False)
    with ShardBatchSource([pick_shards], seed=0, config=config) as source:
        batch = source.train_batch(16, step=0)
        assert batch["xyz"].shape == (16, 1200, 3) and batch["xyz"].dtype == np.float32
        assert batch["state"].shape == (16, dataset.meta.state_dim) and batch["action"].shape == (16, 8)
        assert sum(len(b["action"]) for b in source.validation_batches(64)) > 0


@pytest.mark.slow
def test_tampered_shard_is_refused(pick_shards: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(pick_shards, copy)
    shard = copy / shard_digests(copy)[0][0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardError, match="does not match its sha256"):
        open_dataset(copy).verify()


@pytest.mark.slow
def test_killed_worker_gives_the_same_output(pick_demos: Path, pick_shards: Path, tmp_path: Path) -> None:
    """SIGKILL the worker converting episode 1 mid-replay: retried on a new worker, none lost or doubled."""
    timers = []

    def kill_during_episode_one(episode_id: int, pid: int) -> None:
        if episode_id == 1 and not timers:
            timers.append(threading.Timer(1.5, os.kill, (pid, signal.SIGKILL)))
            timers[0].start()

    summary = convert_pick(pick_demos, tmp_path / "shards", on_start=kill_during_episode_one)
    assert summary.worker_restarts == 1 and "died on 1" in summary.worker_crashes[0]
    assert (summary.n_converted, summary.lost_episodes) == (2, [])
    assert shard_digests(tmp_path / "shards") == shard_digests(pick_shards)


@pytest.mark.slow
def test_rerun_skips_finished_episodes(pick_demos: Path, pick_shards: Path) -> None:
    before = (pick_shards / MANIFEST_NAME).read_bytes()
    summary = convert_pick(pick_demos, pick_shards)
    assert (summary.n_skipped, summary.n_converted) == (2, 0)
    assert (pick_shards / MANIFEST_NAME).read_bytes() == before


@pytest.mark.slow
def test_interrupted_conversion_resumes_where_it_stopped(pick_demos: Path, pick_shards: Path,
                                                         tmp_path: Path) -> None:
    """Episode 0 is still in the writer's buffer (far from a full shard) when the run stops: the stop
    writes it, so the rerun converts only episode 1."""
    def interrupt_at_episode_one(episode_id: int, pid: int) -> None:
        if episode_id == 1:
            raise RuntimeError("interrupted")

    out = tmp_path / "shards"
    with pytest.raises(RuntimeError, match="interrupted"):
        convert(pick_demos, out, PICK_ENV, workers=1, progress=False, on_start=interrupt_at_episode_one)
    partial = open_dataset(out, allow_incomplete=True)
    assert not partial.complete and partial.episode_ids == [0]
    summary = convert(pick_demos, out, PICK_ENV, workers=1, progress=False)
    assert (summary.n_skipped, summary.n_converted) == (1, 1)
    resumed, clean = open_dataset(out), open_dataset(pick_shards)
    for mine, reference in zip(resumed.episodes(), clean.episodes(), strict=True):
        assert mine.episode_id == reference.episode_id
        for column in ("xyz", "rgb", "state", "action", "success"):
            np.testing.assert_array_equal(getattr(mine, column), getattr(reference, column))


@pytest.mark.slow
def test_failed_replay_is_excluded_with_its_reason(ray_cluster, tmp_path: Path) -> None:
    demos = generate_demos(tmp_path / "demos", "PickCube-v0", 1, 30, "--max-steps", "8", "--keep-failed")
    summary = convert_pick(demos, tmp_path / "shards")
    assert (summary.n_converted, summary.n_excluded) == (0, 1)
    manifest = json.loads((tmp_path / "shards" / MANIFEST_NAME).read_text())
    [excluded] = manifest["excluded_episodes"]
    assert excluded["episode_id"] == 0 and "never succeeds in 8 steps" in excluded["reason"]
    assert manifest["complete"] and manifest["n_episodes"] == 0


@pytest.mark.slow
def test_twin_conversion_agrees_with_the_fast_path(pick_demos: Path) -> None:
    """ManiSkill2's from_pd_joint_pos with its twin env gives the same transitions as the twin-free path."""
    env = EnvConfig(task="PickCube-v0", control_mode="pd_joint_delta_pos", sim_device="cpu", n_points=256)
    plans = [ConversionPlan(env, source_mode="pd_joint_pos", always_twin=always) for always in (False, True)]
    with open_demos(pick_demos) as demos:
        episode = demos.episode(0)
    results = []
    for plan in plans:
        worker = ConversionWorker(plan)
        assert worker.start()[1] is None and (worker.twin is not None) == plan.always_twin
        results.append(worker.convert(episode))
    fast, with_twin = results
    assert fast.success and with_twin.success
    np.testing.assert_array_equal(fast.actions, with_twin.actions)
    np.testing.assert_array_equal(fast.obs["xyz"], with_twin.obs["xyz"])


@pytest.mark.slow
def test_an_out_of_range_demo_action_excludes_its_episode_with_the_step_named(pick_demos: Path) -> None:
    """The env would clip 2.4e38 to the joint limit and the episode would convert; it is excluded."""
    plan = ConversionPlan(EnvConfig(task="PickCube-v0", control_mode="pd_joint_delta_pos", sim_device="cpu",
                                    n_points=64), source_mode="pd_joint_pos")
    with open_demos(pick_demos) as demos:
        episode = demos.episode(0)
    actions = episode.actions.copy()
    actions[5, 2] = 2.4e38
    worker = ConversionWorker(plan)
    assert worker.start()[1] is None
    refused = worker.convert(dataclasses.replace(episode, actions=actions))
    assert not refused.success and refused.n_transitions == 0
    assert "2.4e+38 at step 5 (dimension 2)" in refused.reason and "pd_joint_pos range" in refused.reason
    assert worker.convert(episode).success


def run_convert(capsys, *argv: str) -> tuple[int, str]:
    code = run_cli(convert_cli.main, list(argv))
    return code, capsys.readouterr().err


@pytest.mark.slow
def test_demos_of_another_task_are_refused(pick_demos: Path, tmp_path: Path, capsys) -> None:
    code, err = run_convert(capsys, "--demos", str(pick_demos), "--out", str(tmp_path / "out"),
                            "--task", "Fill-v0")
    assert code == 2 and "recorded for PickCube-v0, not Fill-v0" in err and err.startswith("error: ")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_truncated_demo_is_refused_naming_the_file(pick_demos: Path, tmp_path: Path, capsys) -> None:
    for name in ("trajectory.h5", "trajectory.json"):
        shutil.copy(pick_demos.parent / name, tmp_path / name)
    broken = tmp_path / "trajectory.h5"
    broken.write_bytes(broken.read_bytes()[: broken.stat().st_size // 2])
    code, err = run_convert(capsys, "--demos", str(broken), "--out", str(tmp_path / "out"))
    assert code == 2 and str(broken) in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_unconvertible_control_mode_is_refused(pick_demos: Path, tmp_path: Path, capsys) -> None:
    code, err = run_convert(capsys, "--demos", str(pick_demos), "--out", str(tmp_path / "out"),
                            "--control-mode", "pd_ee_pose")
    assert code == 2 and "demos recorded in pd_joint_pos convert only to" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_other_settings_in_the_same_folder_are_refused(pick_demos: Path, pick_shards: Path, capsys) -> None:
    code, err = run_convert(capsys, "--demos", str(pick_demos), "--out", str(pick_shards),
                            "--n-points", "512")
    assert code == 2 and "other settings (n_points differ)" in err


def test_help_explains_the_command(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        convert_cli.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for phrase in ("--demos", "--out", "--workers", "--task", "--n-points", "--frame", "--control-mode",
                   "--address", "RAY_ADDRESS", "resume"):
        assert phrase in text


@pytest.mark.slow
def test_diagnose_finds_the_shards_and_the_live_env_in_agreement(pick_demos: Path, pick_shards: Path,
                                                                 tmp_path: Path) -> None:
    """``evaluator.diagnose`` on real shards: the live env reproduces their states (parity), the open
    loop covers every stored transition, and closed-loop episodes run on the demo and unseen seeds."""
    from common.config import to_dict
    from common.envs import EnvConfig
    from common.policy import PolicyConfig
    from evaluator import diagnose
    from learner.trainer import Trainer, TrainerConfig

    meta = open_dataset(pick_shards).meta
    loader = LoaderConfig(val_fraction=0.5, prefetch=False)
    with ShardBatchSource([pick_shards], seed=0, config=loader) as source:
        trainer = Trainer(TrainerConfig(batch_size=8, updates_per_round=1),
                          PolicyConfig(backbone="gp2e"), source, "cpu", seed=0)
        trainer.train_round()
        trainer.metadata = {"env": to_dict(EnvConfig(task="PickCube-v0", sim_device="cpu",
                                                     n_points=meta.n_points, obs_frame=meta.obs_frame))}
        checkpoint = trainer.save(tmp_path / "policy.pt")
    report_path = tmp_path / "diagnosis.json"
    args = ["--checkpoint", str(checkpoint), "--shards", str(pick_shards), "--demos", str(pick_demos),
            "--episodes", "2", "--max-episode-steps", "3", "--json", str(report_path)]
    assert run_cli(diagnose.main, args) == 0
    report = json.loads(report_path.read_text())
    assert all(item["state_max_abs_diff"] < 1e-5 and item["replay_success"] for item in report["parity"])
    assert all(item["replay_state_max_abs_diff"] < 0.1 for item in report["parity"])
    assert report["open_loop"]["transitions"] == open_dataset(pick_shards).n_transitions
    with open_demos(pick_demos) as demos:
        seeds = [demos[episode_id].reset_args()[0] for episode_id in demos.episode_ids]
    assert [e["seed"] for e in report["demo_seeds"]] == seeds
    assert [e["seed"] for e in report["unseen_seeds"]] == [200_000, 200_001]
    assert all(e["steps"] == 3 and 0 <= e["grasped_fraction"] <= 1 and "obj_to_goal_m" in e["signals"]
               for e in report["unseen_seeds"])
    attention = report["attention"]
    transitions = report["open_loop"]["transitions"]
    assert attention["observations"] == min(diagnose.ATTENTION_OBSERVATIONS, transitions)
    for spread in (attention["trained"], attention["initial"]):
        assert 0 < spread["entropy_over_uniform"] <= 1 + 1e-6
        assert 1 <= spread["effective_points"] <= meta.n_points
        assert 0 < spread["attended_distance_m"] and 0 < spread["mean_point_distance_m"]
    assert attention["trained"]["content_logit_std"] != attention["initial"]["content_logit_std"]

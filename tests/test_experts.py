"""Scripted experts and ``actors.generate`` on the real simulator and a real Ray cluster.

The soft-body (Fill-v0) expert is exercised end to end, generation and conversion, in test_convert.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import sapien.core as sapien

from actors import generate
from actors.experts.base import run_episode
from actors.experts.motion import ExpertGaveUp
from common.cli import run_cli


def run_generate(capsys, *argv: str) -> tuple[int, str, str]:
    code = run_cli(generate.main, list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def pick_demos(ray_cluster, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pick-demos")
    code = run_cli(generate.main, ["--task", "PickCube-v0", "--episodes", "2", "--workers", "2",
                                   "--out", str(out), "--seed", "10", "--sim-device", "cpu"])
    assert code == 0
    return out


@pytest.mark.slow
def test_demos_follow_the_official_layout(pick_demos: Path) -> None:
    from mani_skill2.utils.io_utils import load_json

    document = load_json(pick_demos / "trajectory.json")
    assert document["env_info"] == {
        "env_id": "PickCube-v0",
        "max_episode_steps": 200,
        "env_kwargs": {"obs_mode": "none", "control_mode": "pd_joint_pos"},
    }
    assert [e["episode_id"] for e in document["episodes"]] == [0, 1]
    assert [e["episode_seed"] for e in document["episodes"]] == [10, 11]
    with h5py.File(pick_demos / "trajectory.h5", "r") as h5:
        assert sorted(h5) == ["traj_0", "traj_1"]
        for record in document["episodes"]:
            group = h5[f"traj_{record['episode_id']}"]
            n_steps = record["elapsed_steps"]
            assert group["actions"].shape == (n_steps, 8) and group["actions"].dtype == np.float32
            assert group["env_states"].shape[0] == n_steps + 1
            assert group["success"][-1] and record["info"]["success"]
    report = json.loads((pick_demos / "generation.json").read_text())
    assert (report["n_episodes"], report["n_success"], report["n_dropped"]) == (2, 2, 0)
    assert not (pick_demos / generate.PARTS_DIR).exists()


@pytest.mark.slow
def test_maniskill2_replay_tool_reproduces_every_demo(pick_demos: Path, tmp_path: Path) -> None:
    """ManiSkill2's own replay_trajectory replays the actions and keeps only episodes that succeed."""
    import shutil

    from mani_skill2.trajectory import replay_trajectory

    from common.envs import cpu_path

    cpu_path.configure_rendering()
    for name in ("trajectory.h5", "trajectory.json"):
        shutil.copy(pick_demos / name, tmp_path / name)
    replay_trajectory.main(replay_trajectory.parse_args(
        ["--traj-path", str(tmp_path / "trajectory.h5"), "--save-traj"]
    ))
    with h5py.File(tmp_path / "trajectory.none.pd_joint_pos.h5", "r") as replayed:
        assert len(replayed) == 2


@pytest.mark.slow
def test_same_seeds_give_the_same_demos_with_any_worker_count(pick_demos: Path, tmp_path: Path) -> None:
    code = run_cli(generate.main, ["--task", "PickCube-v0", "--episodes", "2", "--workers", "1",
                                   "--out", str(tmp_path), "--seed", "10", "--sim-device", "cpu"])
    assert code == 0
    with h5py.File(pick_demos / "trajectory.h5", "r") as two, h5py.File(tmp_path / "trajectory.h5") as one:
        for name in ("traj_0", "traj_1"):
            np.testing.assert_array_equal(two[name]["actions"][()], one[name]["actions"][()])


@pytest.mark.slow
def test_failed_episodes_are_dropped_and_counted(ray_cluster, tmp_path: Path, capsys) -> None:
    code, out, err = run_generate(capsys, "--task", "PickCube-v0", "--episodes", "2", "--workers", "2",
                                  "--out", str(tmp_path / "none"), "--max-steps", "5", "--sim-device", "cpu")
    assert code == 1
    assert "expert success 0/2" in out and "dropped 2" in out and "no success within 5 steps" in out
    assert "no episode was kept" in err
    assert not (tmp_path / "none" / "trajectory.h5").exists()
    report = json.loads((tmp_path / "none" / "generation.json").read_text())
    assert [e["reason"] for e in report["episodes"]] == ["no success within 5 steps"] * 2

    code, out, _ = run_generate(capsys, "--task", "PickCube-v0", "--episodes", "1", "--workers", "1",
                                "--out", str(tmp_path / "kept"), "--max-steps", "5", "--keep-failed",
                                "--sim-device", "cpu")
    assert code == 0 and "kept 1" in out
    with h5py.File(tmp_path / "kept" / "trajectory.h5", "r") as h5:
        assert h5["traj_0"]["actions"].shape == (5, 8) and not h5["traj_0"]["success"][-1]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--task", "Pinch-v0", "--out", "OUT"],
         "no scripted expert; experts exist for PickCube-v0, Fill-v0, Hang-v0, Excavate-v0, Pour-v0"),
        (["--task", "PickCube-v0", "--episodes", "0", "--out", "OUT"], "--episodes must be at least 1"),
        (["--task", "PickCube-v0", "--workers", "0", "--out", "OUT"], "--workers must be at least 1"),
        (["--task", "PickCube-v0", "--max-steps", "0", "--out", "OUT"], "--max-steps must be at least 1"),
        (["--task", "PickCube-v0", "--episode-time-limit", "-5", "--out", "OUT"],
         "--episode-time-limit must be >= 0 seconds (0: no limit), got -5.0"),
    ],
)
def test_bad_arguments_give_one_line_errors(argv, message, tmp_path: Path, capsys) -> None:
    argv = [str(tmp_path / "out") if arg == "OUT" else arg for arg in argv]
    code, _, err = run_generate(capsys, *argv)
    assert code == 2
    assert err.startswith("error: ") and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_existing_demos_are_not_overwritten(pick_demos: Path, capsys) -> None:
    before = (pick_demos / "trajectory.h5").read_bytes()
    code, _, err = run_generate(capsys, "--task", "PickCube-v0", "--out", str(pick_demos))
    assert code == 2 and "already holds trajectory.h5" in err
    assert (pick_demos / "trajectory.h5").read_bytes() == before


def test_help_explains_the_command(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        generate.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for phrase in ("--task", "--episodes", "--workers", "--out", "--seed", "--sim-device", "RAY_ADDRESS",
                   "pd_joint_pos", "actors.convert"):
        assert phrase in text


@pytest.mark.slow
def test_crash_between_the_final_renames_is_finished_by_a_rerun(ray_cluster, tmp_path: Path, capsys,
                                                                monkeypatch) -> None:
    out = tmp_path / "demos"
    argv = ["--task", "PickCube-v0", "--episodes", "1", "--workers", "1", "--out", str(out), "--seed", "10",
            "--sim-device", "cpu"]
    real_replace, calls = generate.os.replace, []

    def crash_on_the_second_final_rename(source, target):
        if Path(target).name in ("trajectory.h5", "trajectory.json"):
            calls.append(target)
            if len(calls) == 2:
                raise KeyboardInterrupt  # the process dies between the merge's two renames
        real_replace(source, target)

    monkeypatch.setattr(generate.os, "replace", crash_on_the_second_final_rename)
    with pytest.raises(KeyboardInterrupt):
        generate.main(argv)
    monkeypatch.setattr(generate.os, "replace", real_replace)
    assert len(calls) == 2 and (out / generate.PARTS_DIR).is_dir()
    code, out_text, _ = run_generate(capsys, *argv)
    assert code == 0 and "kept 1" in out_text
    with h5py.File(out / "trajectory.h5", "r") as h5:
        assert list(h5) == ["traj_0"]
    assert json.loads((out / "trajectory.json").read_text())["episodes"][0]["episode_id"] == 0


@pytest.mark.parametrize("angle", [0.0, 0.7, -0.7, 2.5, -2.5])
def test_hang_turn_angle_maps_one_horizontal_direction_onto_another(angle) -> None:
    """The Hang expert turns the rope's axis by this angle: a wrong sign would lay it across the rod."""
    from transforms3d.axangles import axangle2mat

    from actors.experts.hang import _signed_angle

    a = np.array([np.cos(0.3), np.sin(0.3)])
    b = (axangle2mat([0.0, 0.0, 1.0], angle) @ np.r_[a, 0.0])[:2]
    assert _signed_angle(a, b) == pytest.approx(angle)


class _StillEnv(gym.Env):
    """Never succeeds: enough for the episode loop's bookkeeping."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed=None, options=None):
        return np.zeros(1), {}

    def step(self, action):
        return np.zeros(1), 0.0, False, False, {"success": False}


class _GivesUpAfterTwoActions:
    task = "Still-v0"

    def actions(self, env):
        yield np.zeros(1)
        yield np.zeros(1)
        raise ExpertGaveUp("lifted 80 particles, fewer than the 150 that success needs")


def test_an_expert_that_gives_up_ends_the_episode_as_a_failure_with_its_reason() -> None:
    env = gym.wrappers.TimeLimit(_StillEnv(), max_episode_steps=50)
    outcome = run_episode(env, _GivesUpAfterTwoActions(), seed=3)
    assert (outcome.seed, outcome.success, outcome.n_steps) == (3, False, 2)
    assert outcome.reason == "gave up: lifted 80 particles, fewer than the 150 that success needs"


class _HoldsStillAndDescribesItsCheck:
    task = "Still-v0"

    def actions(self, env):
        yield np.zeros(1)

    def describe_check(self, env):
        return "lifted 3 (success needs 5-9)"


def test_a_time_limit_failure_names_the_parts_of_the_check_the_expert_describes() -> None:
    env = gym.wrappers.TimeLimit(_StillEnv(), max_episode_steps=4)
    outcome = run_episode(env, _HoldsStillAndDescribesItsCheck(), seed=0)
    assert (outcome.success, outcome.n_steps) == (False, 4)
    assert outcome.reason == "no success within 4 steps: lifted 3 (success needs 5-9)"


class _ExcavateClay:
    """The parts of Excavate-v0's env that its success check reads."""

    target_num = 300

    def __init__(self):
        self.unwrapped = self
        x = np.zeros((400, 3))
        x[:250, 2] = 0.25  # 250 above 0.2 m
        x[:30, 0] = 0.2  # 30 of them outside the box
        v = np.zeros((400, 3))
        v[:8, 1] = 0.3  # 8 of 1,200 components moving
        self.state = {"x": x, "v": v}

    def get_mpm_state(self):
        return self.state


def test_the_excavate_expert_describes_the_lifted_count_the_spill_and_the_stillness() -> None:
    from actors.experts.excavate import ExcavateExpert

    assert ExcavateExpert().describe_check(_ExcavateClay()) == (
        "lifted 250 (success needs 201-449), 30 spilled (fewer than 20), 99.3 % of the velocities still "
        "(more than 99 %)")


@pytest.mark.parametrize("yaw", [0.0, 0.4, -0.4, 3.0])
def test_excavate_squares_the_bucket_mouth_onto_minus_x_and_keeps_its_pitch(yaw) -> None:
    """The drag runs along -x and the curl turns about world y: both assume the mouth heads along -x."""
    from transforms3d.quaternions import axangle2quat, qmult

    from actors.experts.excavate import _mouth_towards_the_robot

    start = np.array([0.0938, 0.7536, -0.6447, -0.0881])  # the bucket's orientation at reset, seed 0
    q = qmult(axangle2quat([0.0, 0.0, 1.0], yaw), start)
    mouth = sapien.Pose([0, 0, 0], _mouth_towards_the_robot(q)).to_transformation_matrix()[:3, 1]
    before = sapien.Pose([0, 0, 0], q).to_transformation_matrix()[:3, 1]
    assert mouth[1] == pytest.approx(0.0, abs=1e-6) and mouth[0] < 0
    assert mouth[2] == pytest.approx(before[2], abs=1e-6)


def test_excavate_lip_poses_put_the_lip_where_asked_and_turns_keep_the_pivot() -> None:
    from actors.experts.excavate import TURN_AXIS, _lip, _pose_with_lip_at
    from actors.experts.motion import turned_about

    q = np.array([0.0938, 0.7536, -0.6447, -0.0881])
    pose = _pose_with_lip_at(np.array([0.02, -0.01, 0.03]), q)
    np.testing.assert_allclose(_lip(pose), [0.02, -0.01, 0.03], atol=1e-6)
    turned = turned_about(pose, _lip(pose), TURN_AXIS, 1.1)
    np.testing.assert_allclose(_lip(turned), [0.02, -0.01, 0.03], atol=1e-6)
    assert np.linalg.norm(turned.p - pose.p) > 0.05


def test_excavate_drags_the_lane_with_the_most_clay_ahead_of_the_bucket() -> None:
    from actors.experts.excavate import _fullest_lane

    rng = np.random.default_rng(0)
    heap = rng.uniform([-0.02, -0.017, 0.0], [0.03, 0.057, 0.04], (800, 3))  # centred on y = +0.02
    behind = rng.uniform([0.05, -0.06, 0.0], [0.08, -0.02, 0.06], (3000, 3))  # behind the start: ignored
    particles = np.concatenate([heap, behind])
    assert _fullest_lane(particles, -0.03, 0.04, 0.038, 0.03) == pytest.approx(0.02)
    assert _fullest_lane(particles, -0.03, 0.04, 0.038, 0.0) == 0.0

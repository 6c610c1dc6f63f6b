"""Observation processing on hand-made clouds: frames, ground removal, resampling, the state vector."""

import numpy as np
import pytest

from common.envs.observation import (
    GOAL_RGB,
    ObservationProcessor,
    pose_inverse_transform,
    quat_to_matrix,
    sample_indices,
    select_points,
)


def raw_obs(xyz, tcp_pose=(0, 0, 0, 1, 0, 0, 0), base_pose=(0, 0, 0, 1, 0, 0, 0), extra=None, rgb=None):
    xyz = np.asarray(xyz, dtype=np.float32)
    xyzw = np.concatenate([xyz, np.ones((len(xyz), 1), dtype=np.float32)], axis=1)
    colours = np.full((len(xyz), 3), 255, dtype=np.uint8) if rgb is None else rgb
    return {
        "agent": {"qpos": np.arange(3, dtype=np.float32), "qvel": np.zeros(3, dtype=np.float32),
                  "base_pose": np.asarray(base_pose, dtype=np.float32)},
        "extra": {"tcp_pose": np.asarray(tcp_pose, dtype=np.float32), **(extra or {})},
        "pointcloud": {"xyzw": xyzw, "rgb": colours},
    }


def test_quaternion_matrix_of_a_quarter_turn_about_z():
    quarter_turn = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
    np.testing.assert_allclose(quat_to_matrix(quarter_turn) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_ee_frame_matches_hand_computed_pose():
    # TCP at (1, 2, 0.5), turned 90 degrees about z, so its +x axis points along world +y: the world
    # point (1, 3, 0.5), one metre along world +y from the TCP, is (1, 0, 0) in the TCP frame.
    tcp = (1.0, 2.0, 0.5, np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))
    processor = ObservationProcessor(n_points=1, frame="ee")
    out = processor(raw_obs([[1.0, 3.0, 0.5]], tcp_pose=tcp), np.random.default_rng(0))
    np.testing.assert_allclose(out["xyz"][0], [1.0, 0.0, 0.0], atol=1e-6)


def test_base_frame_uses_the_robot_base_pose():
    base = (-0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    processor = ObservationProcessor(n_points=1, frame="base")
    out = processor(raw_obs([[0.1, 0.2, 0.3]], base_pose=base), np.random.default_rng(0))
    np.testing.assert_allclose(out["xyz"][0], [0.6, 0.2, 0.3], atol=1e-6)
    rotation, translation = pose_inverse_transform(np.asarray(base))
    np.testing.assert_allclose(rotation @ np.array(base[:3]) + translation, 0.0, atol=1e-12)


def test_world_frame_is_identity_and_rgb_is_scaled():
    rgb = np.array([[255, 0, 51]], dtype=np.uint8)
    out = ObservationProcessor(n_points=1, frame="world")(raw_obs([[0.1, 0.2, 0.3]], rgb=rgb),
                                                         np.random.default_rng(0))
    np.testing.assert_allclose(out["xyz"][0], [0.1, 0.2, 0.3], atol=1e-7)
    np.testing.assert_allclose(out["rgb"][0], [1.0, 0.0, 0.2], atol=1e-7)
    assert out["xyz"].dtype == out["rgb"].dtype == out["state"].dtype == np.float32


def test_ground_and_masked_points_are_removed():
    xyzw = np.array([[0, 0, 0.0, 1], [0, 0, 1e-4, 1], [0, 0, 0.2, 0], [0, 0, 0.3, 1]], dtype=np.float32)
    xyz, _ = select_points(xyzw, np.zeros((4, 3), np.uint8), n_points=4, rng=np.random.default_rng(0))
    np.testing.assert_allclose(xyz[:, 2], 0.3)


def test_padding_tiles_every_point_before_repeating():
    index = sample_indices(3, 8, np.random.default_rng(0))
    assert len(index) == 8
    assert sorted(index[:3]) == [0, 1, 2] and sorted(index[3:6]) == [0, 1, 2]


def test_downsampling_is_without_replacement():
    index = sample_indices(5000, 1200, np.random.default_rng(1))
    assert len(set(index.tolist())) == 1200


def test_empty_cloud_comes_back_as_zeros():
    xyzw = np.array([[0, 0, 0.0, 1]], dtype=np.float32)
    xyz, rgb = select_points(xyzw, np.zeros((1, 3), np.uint8), n_points=5, rng=np.random.default_rng(0))
    assert xyz.shape == (5, 3) and not xyz.any() and not rgb.any()


def test_same_generator_seed_gives_same_sample():
    cloud = raw_obs(np.random.default_rng(0).uniform(0.01, 1, size=(5000, 3)))
    processor = ObservationProcessor(n_points=100)
    first = processor(cloud, np.random.default_rng(7))
    second = processor(cloud, np.random.default_rng(7))
    third = processor(cloud, np.random.default_rng(8))
    np.testing.assert_array_equal(first["xyz"], second["xyz"])
    assert not np.array_equal(first["xyz"], third["xyz"])


def test_state_vector_layout_and_exclusions():
    extra = {"target": np.array([0.4, -0.1]), "goal": np.zeros((64, 64), np.uint8),
             "tcp_to_goal_pos": np.ones(3), "goal_pos": np.array([0.0, 0.0, 1.0])}
    out = ObservationProcessor(n_points=1, frame="world")(
        raw_obs([[0, 0, 1]], tcp_pose=(0.1, 0.2, 0.3, 1, 0, 0, 0), extra=extra), np.random.default_rng(0))
    # qpos(3) qvel(3) base xyz(3) tcp xyz(3) goal xyz(3) target(2); goal image and tcp_to_goal dropped
    np.testing.assert_allclose(out["state"], [0, 1, 2, 0, 0, 0, 0, 0, 0, 0.1, 0.2, 0.3, 0, 0, 1, 0.4, -0.1],
                               atol=1e-6)


def test_tcp_position_is_zero_in_its_own_frame():
    out = ObservationProcessor(n_points=1, frame="ee")(
        raw_obs([[0, 0, 1]], tcp_pose=(0.1, 0.2, 0.3, 0.5, 0.5, 0.5, 0.5)), np.random.default_rng(0))
    np.testing.assert_allclose(out["state"][9:12], 0.0, atol=1e-6)


def test_goal_image_enters_the_state_only_when_asked():
    extra = {"goal": np.full((64, 64), 255, np.uint8)}
    obs = raw_obs([[0, 0, 1]], extra=extra)
    without = ObservationProcessor(n_points=1)(obs, np.random.default_rng(0))
    with_image = ObservationProcessor(n_points=1, include_goal_image=True)(obs, np.random.default_rng(0))
    assert with_image["state"].shape[0] == without["state"].shape[0] + 64 * 64
    assert with_image["state"][-1] == pytest.approx(1.0)


def test_goal_cloud_is_appended_and_marked():
    goal = np.zeros((10, 4), dtype=np.float32)
    goal[:4] = [[0.1, 0.0, 0.05, 1], [0.2, 0.0, 0.05, 1], [0.3, 0.0, 0.05, 1], [0.4, 0.0, 0.05, 1]]
    obs = raw_obs(np.random.default_rng(0).uniform(0.01, 1, size=(50, 3)), extra={"target_points": goal})
    out = ObservationProcessor(n_points=8, frame="world")(obs, np.random.default_rng(0))
    assert out["xyz"].shape == (16, 3) and out["rgb"].shape == (16, 3)
    assert (out["rgb"][8:] == GOAL_RGB).all() and (out["rgb"][:8] >= 0).all()
    assert {round(float(x), 3) for x in out["xyz"][8:, 0]} == {0.1, 0.2, 0.3, 0.4}


def test_goal_points_mark_the_goal_after_the_scene():
    goal = np.array([0.3, -0.2, 0.15])
    obs = raw_obs([[0.1, 0.1, 0.1]] * 4, tcp_pose=(0.1, 0, 0, 1, 0, 0, 0),
                  extra={"goal_pos": goal.astype(np.float32)})
    out = ObservationProcessor(n_points=4, frame="ee", goal_points=5)(obs, np.random.default_rng(0))
    assert out["xyz"].shape == (9, 3)
    np.testing.assert_array_equal(out["rgb"][4:], GOAL_RGB)
    assert np.all(out["rgb"][:4] >= 0)
    np.testing.assert_allclose(out["xyz"][4:].mean(axis=0), goal - [0.1, 0, 0], atol=0.01)
    assert np.abs(out["xyz"][4:] - (goal - [0.1, 0, 0])).max() <= 0.01 + 1e-6
    plain = ObservationProcessor(n_points=4, frame="ee")(obs, np.random.default_rng(0))
    np.testing.assert_array_equal(plain["state"], out["state"])  # the goal stays in the state too
    no_goal = raw_obs([[0.1, 0.1, 0.1]] * 4)
    without = ObservationProcessor(n_points=4, goal_points=5)(no_goal, np.random.default_rng(0))
    assert without["xyz"].shape == (4, 3)


def test_state_layout_names_every_piece_of_the_state():
    obs = raw_obs([[0.1, 0.1, 0.1]] * 4, extra={"goal_pos": np.zeros(3, np.float32),
                                                "obj_pose": np.arange(7, dtype=np.float32)})
    processor = ObservationProcessor(n_points=4)
    layout = processor.state_layout(obs)
    assert layout == [("qpos", 3), ("qvel", 3), ("base_pos", 3), ("tcp_pos", 3), ("goal_pos", 3),
                      ("obj_pose", 7)]
    state = processor(obs, np.random.default_rng(0))["state"]
    assert sum(size for _, size in layout) == state.shape[0]
    np.testing.assert_array_equal(state[3:6], obs["agent"]["qvel"])

"""Shared-vertex robot meshes: the rule that decides which links are rebuilt, and, on the real
simulator, that a rigid task's pictures stay the same with far fewer vertices to draw."""

import threading

import numpy as np
import pytest

from common.envs import EnvConfig
from common.envs.factory import make_raw_env
from common.envs.robot_meshes import curved_triangles, robot_vertex_count, shared_vertex_robots, weld

# Two triangles of a unit square stored as ManiSkill2's files store them: three vertices each.
SQUARE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
SQUARE_TRIANGLES = np.arange(6, dtype=np.uint32).reshape(2, 3)
UP = np.tile(np.array([0, 0, 1], dtype=np.float32), (6, 1))


def test_weld_stores_each_position_once_and_keeps_the_triangles():
    vertices, triangles = weld(SQUARE, SQUARE_TRIANGLES)
    assert len(vertices) == 4
    np.testing.assert_array_equal(vertices[triangles], SQUARE[SQUARE_TRIANGLES])


def test_normals_that_are_the_triangles_own_count_as_flat_and_smoothed_ones_do_not():
    assert curved_triangles(SQUARE, UP, SQUARE_TRIANGLES) == 0
    assert curved_triangles(SQUARE, -UP, SQUARE_TRIANGLES) == 2
    tilted = UP.copy()
    tilted[4] = [0.3, 0.0, 0.95]  # one corner of the second triangle smoothed towards a neighbour
    tilted[4] /= np.linalg.norm(tilted[4])
    assert curved_triangles(SQUARE, tilted, SQUARE_TRIANGLES) == 1


def test_degenerate_triangles_do_not_count():
    flat = np.zeros((3, 3), dtype=np.float32)
    assert curved_triangles(flat, UP[:3], np.arange(3, dtype=np.uint32).reshape(1, 3)) == 0


def _episode(shared: bool) -> tuple[int, list[dict]]:
    """A reset that loads the robot again (``reconfigure``), then 8 random steps: the robot's vertex
    count and every raw point cloud (both cameras' pixels, before any downsampling)."""
    env = make_raw_env(EnvConfig(task="PickCube-v0", sim_device="cpu"), shared_vertex_robot=shared)
    try:
        observations = [env.reset(seed=7, options={"reconfigure": True})[0]]
        actions = np.random.default_rng(1).uniform(-1, 1, size=(8, 8)).astype(np.float32)
        observations += [env.step(action)[0] for action in actions]
        return robot_vertex_count(env), [observation["pointcloud"] for observation in observations]
    finally:
        env.close()


@pytest.mark.slow
def test_a_rigid_task_draws_the_robot_from_shared_vertices_with_the_same_pictures():
    stock_vertices, stock = _episode(shared=False)
    shared_vertices, shared = _episode(shared=True)
    assert stock_vertices == 404_784  # ManiSkill2's Panda: three vertices per triangle
    assert shared_vertices < stock_vertices / 5  # every link rebuilt, also after a reconfigure
    moved = recoloured = pixels = 0
    for before, after in zip(stock, shared, strict=True):
        moved += int((np.abs(after["xyzw"] - before["xyzw"]).max(axis=1) > 1e-5).sum())
        recoloured += int((np.abs(after["rgb"].astype(int) - before["rgb"]).max(axis=1) > 1).sum())
        pixels += len(before["xyzw"])
    assert moved <= 0.001 * pixels  # a pixel on a silhouette edge may fall the other way
    assert recoloured <= 0.001 * pixels


@pytest.mark.slow
def test_envs_without_pictures_and_other_threads_keep_the_stock_meshes():
    """No pictures, no gain: the demo generator's obs_mode="none" env loads the stock robot; and the
    switch is per thread, so an env another thread makes meanwhile (an in-process actor) is untouched."""
    config = EnvConfig(task="PickCube-v0", sim_device="cpu")
    unrendered = make_raw_env(config, obs_mode="none")
    try:
        assert robot_vertex_count(unrendered) == 404_784
    finally:
        unrendered.close()
    made_elsewhere = {}

    def make_in_another_thread() -> None:
        env = make_raw_env(config, shared_vertex_robot=False)
        made_elsewhere["vertices"] = robot_vertex_count(env)
        env.close()

    with shared_vertex_robots():
        thread = threading.Thread(target=make_in_another_thread)
        thread.start()
        thread.join()
    assert made_elsewhere["vertices"] == 404_784

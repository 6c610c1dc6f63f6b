"""The MPM grid kernels launched over the occupied x-slabs only: the same steps, bit for bit."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from common.envs.mpm_grid import SPARE_SLABS, GridTrimmedLaunch, reachable_cells


class HostArray:
    def __init__(self, values):
        self.values = np.asarray(values)

    def numpy(self):
        return self.values


def grid_model(particles: int, dims=(100, 100, 100), dx=0.005):
    return SimpleNamespace(n_particles=particles, grid_dim_x=dims[0], grid_dim_y=dims[1], grid_dim_z=dims[2],
                           dx=dx, inv_dx=1 / dx)


def grid_state(xs, lower_x: int):
    positions = np.zeros((len(xs) + 5, 3), np.float32)
    positions[:len(xs), 0] = xs
    positions[len(xs):, 0] = 10.0  # past n_particles: unused slots must not count
    return SimpleNamespace(particle_q=HostArray(positions), grid_lower=HostArray([lower_x, 0, 0]),
                           grid_m=SimpleNamespace())


def test_reachable_cells_end_past_the_highest_slab_a_particle_scatters_into():
    model = grid_model(2)
    state = grid_state([0.02, 0.051], lower_x=-4)  # 0.051 m is local 14.2 cells: base slab 13, reaches 15
    assert reachable_cells(model, state) == (15 + SPARE_SLABS + 1) * 100 * 100
    assert reachable_cells(grid_model(2), grid_state([0.02, 0.6], lower_x=-4)) == 100 ** 3  # capped
    assert reachable_cells(grid_model(0), grid_state([], lower_x=0)) == 0
    assert reachable_cells(grid_model(1), grid_state([np.nan], lower_x=0)) == 100 ** 3


def test_the_clearing_kernel_covers_what_the_last_grid_kernel_filled_and_every_particle_and_body():
    launched = []
    launch = GridTrimmedLaunch(lambda kernel, dim, inputs, **kwargs: launched.append((kernel.key, dim)))
    model, state = grid_model(3), grid_state([0.01, 0.02, 0.03], lower_x=-4)
    kernel = {name: SimpleNamespace(key=name) for name in ("zero_everything", "grid_op_with_contact", "p2g")}
    clear_inputs = [state, None, None, None, 100, 100, 100, 3, 2]
    launch(kernel["zero_everything"], dim=100 ** 3, inputs=clear_inputs)  # a grid never filled: all of it
    launch(kernel["p2g"], dim=3, inputs=[model, state])
    launch(kernel["grid_op_with_contact"], dim=100 ** 3, inputs=[model, state])
    launch(kernel["zero_everything"], dim=100 ** 3, inputs=clear_inputs)
    filled = reachable_cells(model, state)
    assert launched == [("zero_everything", 100 ** 3), ("p2g", 3), ("grid_op_with_contact", filled),
                        ("zero_everything", filled)]
    launch.enabled = False
    launch(kernel["grid_op_with_contact"], dim=100 ** 3, inputs=[model, state])
    assert launched[-1] == ("grid_op_with_contact", 100 ** 3)


def played(env, actions, seed: int) -> list[dict[str, np.ndarray]]:
    """Observations, rewards and particle states along ``actions`` from a reset with ``seed``."""
    obs, _ = env.reset(seed=seed)
    frames = []
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        particles = env.unwrapped.get_mpm_state()
        frames.append({**obs, "reward": np.array(reward), "x": particles["x"], "v": particles["v"]})
    return frames


@pytest.mark.slow
@pytest.mark.parametrize("task", ["Fill-v0", "Pinch-v0"])  # an adaptive grid and a fixed one
def test_trimmed_grid_launches_give_the_steps_of_full_ones_bit_for_bit(task, tmp_path):
    from common.envs import EnvConfig, make_env
    from common.envs.levels import write_synthetic_pinch_levels

    level_dir = str(write_synthetic_pinch_levels(tmp_path / "pinch", count=1)) if task == "Pinch-v0" else None
    env = make_env(EnvConfig(task=task, sim_device="cpu", obs_frame="world", n_points=256,
                             level_dir=level_dir))
    launch = sys.modules["warp_maniskill.mpm.mpm_simulator"].wp.launch
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(3, *env.action_space.shape)).astype(np.float32)
    try:
        assert isinstance(launch, GridTrimmedLaunch) and launch.enabled
        trimmed = played(env, actions, seed=5)
        launch.enabled = False
        full = played(env, actions, seed=5)
    finally:
        launch.enabled = True
        env.close()
    assert not np.array_equal(trimmed[0]["x"], trimmed[-1]["x"])  # the particles moved
    for trimmed_frame, full_frame in zip(trimmed, full, strict=True):
        assert trimmed_frame.keys() == full_frame.keys()
        for key in full_frame:
            np.testing.assert_array_equal(trimmed_frame[key], full_frame[key], err_msg=key)

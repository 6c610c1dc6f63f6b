"""The MPM grid kernels launched over the cells the particles reach: the same steps, bit for bit."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from common.envs.mpm_grid import SPARE_CELLS, GridTrimmedLaunch, box_tids, reachable_box


class HostArray:
    def __init__(self, values):
        self.values = np.asarray(values)

    def numpy(self):
        return self.values


def grid_model(particles: int, dims=(100, 100, 100), dx=0.005):
    return SimpleNamespace(n_particles=particles, grid_dim_x=dims[0], grid_dim_y=dims[1], grid_dim_z=dims[2],
                           dx=dx, inv_dx=1 / dx)


def grid_state(positions, lower=(0, 0, 0)):
    stored = np.full((len(positions) + 5, 3), 10.0, np.float32)  # past n_particles: unused slots
    stored[:len(positions)] = np.reshape(positions, (-1, 3))
    return SimpleNamespace(particle_q=HostArray(stored), grid_lower=HostArray(lower),
                           grid_m=SimpleNamespace())


def test_the_reachable_box_holds_every_cell_a_particle_scatters_into():
    # 0.051 m is local cell 14.2 at lower -4: base cell int(14.2 - 0.5) = 13, stencil 13..15
    state = grid_state([[0.02, 0.1, 0.2], [0.051, 0.1, 0.2]], lower=(-4, 0, 0))
    (x0, x1), (y0, y1), (z0, z1) = reachable_box(grid_model(2), state)
    assert (x0, x1) == (7 - SPARE_CELLS, 15 + SPARE_CELLS)  # 0.02 m: local 8, base 7
    assert (y0, y1) == (19 - SPARE_CELLS, 21 + SPARE_CELLS)
    assert (z0, z1) == (39 - SPARE_CELLS, 41 + SPARE_CELLS)
    clamped = reachable_box(grid_model(1), grid_state([[0.0, 0.0, 0.49]]))  # cells -1..1 and 97..99
    assert clamped == ((0, 1 + SPARE_CELLS), (0, 1 + SPARE_CELLS), (97 - SPARE_CELLS, 99))
    assert reachable_box(grid_model(1), grid_state([[np.nan, 0.0, 0.0]])) is None
    assert box_tids(reachable_box(grid_model(0), grid_state([])), grid_model(0)).size == 0


def test_box_cells_are_the_indices_the_kernels_decode_in_ascending_order():
    model = grid_model(1, dims=(4, 5, 6))
    tids = box_tids(((1, 2), (0, 1), (3, 5)), model)
    decoded = [(t // 6 // 5, (t // 6) % 5, t % 6) for t in tids]
    assert decoded == [(x, y, z) for x in (1, 2) for y in (0, 1) for z in (3, 4, 5)]
    assert list(tids) == sorted(tids)


class ListedLaunches:
    """A kernel module stand-in: records the launch list set at each launch."""

    class Setter:  # a ctypes function takes argtypes; a bound method does not
        def __init__(self, module):
            self.module = module
            self.argtypes = None

        def __call__(self, pointer, count):
            listed = np.ctypeslib.as_array(pointer, shape=(count,)).copy() if pointer else None
            self.module.current = listed

    def __init__(self):
        self.current, self.launched = None, []
        self.dll = SimpleNamespace(gp2e_set_launch_tids=self.Setter(self))

    def load(self, device):
        return True

    def launch(self, kernel, dim, inputs, **kwargs):
        self.launched.append((kernel.key, dim, self.current))


def test_the_clearing_kernel_covers_the_last_filled_box_and_every_particle_and_body():
    module = ListedLaunches()
    launch = GridTrimmedLaunch(module.launch)
    model = grid_model(3, dims=(10, 10, 10))
    state = grid_state([[0.01, 0.01, 0.01], [0.012, 0.011, 0.01], [0.015, 0.01, 0.012]])
    kernel = {name: SimpleNamespace(key=name, module=module)
              for name in ("zero_everything", "grid_op_with_contact", "p2g")}
    clear_inputs = [state, None, None, None, 10, 10, 10, 3, 2]
    launch(kernel["zero_everything"], dim=1000, inputs=clear_inputs)  # a grid never filled: all of it
    launch(kernel["p2g"], dim=3, inputs=[model, state])
    launch(kernel["grid_op_with_contact"], dim=1000, inputs=[model, state])
    launch(kernel["zero_everything"], dim=1000, inputs=clear_inputs)
    filled = box_tids(reachable_box(model, state), model)
    assert [(key, dim) for key, dim, _ in module.launched] == [
        ("zero_everything", 1000), ("p2g", 3), ("grid_op_with_contact", 1000), ("zero_everything", 1000)]
    assert module.launched[0][2] is None and module.launched[1][2] is None  # whole ranges
    np.testing.assert_array_equal(module.launched[2][2], filled)
    np.testing.assert_array_equal(module.launched[3][2], np.union1d(np.arange(3), filled))
    assert module.current is None  # reset after each listed launch
    launch.enabled = False
    launch(kernel["grid_op_with_contact"], dim=1000, inputs=[model, state])
    assert module.launched[-1][2] is None
    launch.enabled = True  # the grid was filled by a full launch: the next clearing covers all of it
    launch(kernel["zero_everything"], dim=1000, inputs=clear_inputs)
    assert module.launched[-1] == ("zero_everything", 1000, None)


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
    from common.envs.levels import synthetic_level_dir

    level_dir = synthetic_level_dir(task, tmp_path / "pinch")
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

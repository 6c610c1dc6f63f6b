"""Run ManiSkill2's MPM grid kernels only over the cells the particles can reach.

Each MPM substep launches two kernels over every cell of the dense grid (100^3 for the soft-body
tasks): ``zero_everything`` clears the cells holding mass and ``grid_op``/``grid_op_with_contact``
turns their momentum into velocity. Cells without mass do nothing in either, yet on the CPU visiting
them cost three quarters of a Fill-v0 step, since the clay fills a few percent of the grid.

On the CPU path every kernel module carries a launch list (``cpu_path``'s templates): when one is set,
a launch runs only the thread indices in it, in its order. Here the grid kernels get the cells of the
box that the particles' 3x3x3 stencils reach, in ascending index order, so they visit the same cells
with mass in the same order as a full launch, and the step is bit for bit the one of the full launch
(the test compares them). The clearing kernel gets the box the last grid kernel on the same grid used
(recorded on the grid's array, which starts as zeros) plus the particles and bodies it also resets.
Only the CPU path uses it; on a GPU the empty cells run in parallel and cost little.
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import numpy as np

GRID_KERNELS = frozenset({"grid_op", "grid_op_with_contact"})
CLEAR_KERNEL = "zero_everything"
SET_LAUNCH_TIDS = "gp2e_set_launch_tids"
"""The setter every CPU kernel module exports (``cpu_path._launch_list_templates``)."""
SPARE_CELLS = 2
"""Cells added on each side of the box computed on the host, for float32/float64 rounding there."""

Box = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]


def reachable_box(model: Any, state: Any) -> Box | None:
    """Per axis, the first and last local cell that ``state``'s particles scatter into in p2g, or None
    when a position is not finite (a crashing step: the kernels then see every cell, as they always did).

    A particle at ``x`` scatters into cells ``int(x / dx - lower - 0.5) + {0, 1, 2}`` along each axis
    (``lower`` is the grid's corner in cells, set by the bound kernel just before)."""
    count = int(model.n_particles)
    positions = state.particle_q.numpy()[:count]
    if count == 0:
        return (0, -1), (0, -1), (0, -1)
    if not np.isfinite(positions).all():
        return None
    lower = state.grid_lower.numpy()
    dims = (int(model.grid_dim_x), int(model.grid_dim_y), int(model.grid_dim_z))
    box = []
    for axis, dim in enumerate(dims):
        first = math.floor(float(positions[:, axis].min()) * model.inv_dx - int(lower[axis]) - 0.5)
        last = math.floor(float(positions[:, axis].max()) * model.inv_dx - int(lower[axis]) - 0.5) + 2
        box.append((max(0, first - SPARE_CELLS), min(dim - 1, last + SPARE_CELLS)))
    return box[0], box[1], box[2]


def box_tids(box: Box, model: Any) -> np.ndarray:
    """The box's cells as launch indices (x-major, z fastest, as the kernels decode them), ascending."""
    (x0, x1), (y0, y1), (z0, z1) = box
    dim_y, dim_z = int(model.grid_dim_y), int(model.grid_dim_z)
    x = np.arange(x0, x1 + 1, dtype=np.int64)[:, None, None]
    y = np.arange(y0, y1 + 1, dtype=np.int64)[None, :, None]
    z = np.arange(z0, z1 + 1, dtype=np.int64)[None, None, :]
    return ((x * dim_y + y) * dim_z + z).reshape(-1).astype(np.int32)


class GridTrimmedLaunch:
    """Stands in for ``wp.launch`` in ManiSkill2's MPM simulator module; ``enabled = False`` launches
    every kernel over its whole range again (the benchmark's and the test's reference)."""

    FILLED = "_gp2e_filled_cells"

    def __init__(self, launch):
        self._launch = launch
        self.enabled = True

    def __call__(self, kernel, dim, inputs=(), *args, **kwargs):
        tids = None
        if kernel.key in GRID_KERNELS:
            model, state = inputs[0], inputs[1]
            box = reachable_box(model, state) if self.enabled else None  # None: the whole grid
            tids = box_tids(box, model) if box is not None else None
            setattr(state.grid_m, self.FILLED, tids)  # the clearing kernel's cells next time
        elif self.enabled and kernel.key == CLEAR_KERNEL:
            state, *_, particles, bodies = inputs
            cells = getattr(state.grid_m, self.FILLED, None)
            if cells is not None:
                resets = max(int(particles), int(bodies), 1)
                tids = np.concatenate([np.arange(resets, dtype=np.int32), cells[cells >= resets]])
        if tids is None:
            return self._launch(kernel, dim, inputs, *args, **kwargs)
        set_tids = launch_list_setter(kernel.module, kwargs.get("device", "cpu"))
        set_tids(tids.ctypes.data_as(ctypes.POINTER(ctypes.c_int)), len(tids))
        try:
            return self._launch(kernel, dim, inputs, *args, **kwargs)
        finally:
            set_tids(None, 0)


def launch_list_setter(module: Any, device: str):
    """The loaded CPU kernel module's ``gp2e_set_launch_tids(tids, count)``."""
    module.load(device)
    setter = getattr(module.dll, SET_LAUNCH_TIDS)
    if setter.argtypes is None:
        setter.argtypes = [ctypes.POINTER(ctypes.c_int), ctypes.c_int]
        setter.restype = None
    return setter

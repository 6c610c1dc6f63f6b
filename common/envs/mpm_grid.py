"""Run ManiSkill2's MPM grid kernels only over the part of the grid the particles can reach.

Each MPM substep launches two kernels over every cell of the dense grid (100^3 for the soft-body
tasks): ``zero_everything`` clears the cells holding mass and ``grid_op``/``grid_op_with_contact``
turns their momentum into velocity. Cells without mass do nothing in either, yet on the CPU visiting
them cost three quarters of a Fill-v0 step, since the clay fills a few percent of the grid.

Cells are laid out x-major (``tid = (x * dim_y + y) * dim_z + z``), so the x-slabs up to the highest one
a particle's 3x3x3 stencil touches are a prefix of the launch range: launching the same kernels with
that prefix as ``dim`` visits the same cells with mass in the same order, and the step is bit for bit
the one of the full launch (the test compares them). Only the CPU path uses it; on a GPU the empty
cells run in parallel and cost little.
"""

from __future__ import annotations

import math
import types
from typing import Any

GRID_KERNELS = frozenset({"grid_op", "grid_op_with_contact"})
CLEAR_KERNEL = "zero_everything"
SPARE_SLABS = 2
"""Slabs launched past the highest one computed on the host, for float32/float64 rounding there."""


def reachable_cells(model: Any, state: Any) -> int:
    """Cells from the grid's start through the last x-slab that ``state``'s particles reach in p2g.

    A particle at ``x`` scatters into local cells ``int((x - lower) / dx - 0.5) + {0, 1, 2}`` along x
    (``lower`` is the grid's corner in cells, set by the bound kernel just before)."""
    slab = int(model.grid_dim_y) * int(model.grid_dim_z)  # numpy integers in a struct: launch wants int
    full = int(model.grid_dim_x) * slab
    count = int(model.n_particles)
    if count == 0:
        return 0
    highest = float(state.particle_q.numpy()[:count, 0].max())
    if not math.isfinite(highest):
        return full  # a crashing step: let the kernels see what they always saw
    lower = int(state.grid_lower.numpy()[0])
    last_slab = int(math.floor(highest * model.inv_dx - lower - 0.5)) + 2 + SPARE_SLABS
    return max(0, min(full, (last_slab + 1) * slab))


class GridTrimmedLaunch:
    """Stands in for ``wp.launch`` in ManiSkill2's MPM simulator module.

    A grid kernel runs over ``reachable_cells``; the clearing kernel over the cells the last grid
    kernel on the same grid reached (recorded on the grid's array, which starts as zeros), and never
    fewer than the particles and bodies it also resets."""

    FILLED = "_gp2e_filled_cells"

    def __init__(self, launch):
        self._launch = launch
        self.enabled = True

    def __call__(self, kernel, dim, inputs=(), *args, **kwargs):
        if self.enabled and kernel.key in GRID_KERNELS:
            model, state = inputs[0], inputs[1]
            dim = reachable_cells(model, state)
            setattr(state.grid_m, self.FILLED, dim)
        elif self.enabled and kernel.key == CLEAR_KERNEL:
            state, *_, particles, bodies = inputs
            filled = getattr(state.grid_m, self.FILLED, None)
            if filled is not None:
                dim = max(int(particles), int(bodies), filled, 1)
        return self._launch(kernel, dim, inputs, *args, **kwargs)


def trim_grid_launches(simulator_module: types.ModuleType, warp: types.ModuleType) -> GridTrimmedLaunch:
    """Give ``simulator_module`` (warp_maniskill's ``mpm_simulator``) a ``wp`` whose ``launch`` trims."""
    launch = GridTrimmedLaunch(warp.launch)
    standin = types.ModuleType(warp.__name__)
    standin.__dict__.update(warp.__dict__)
    standin.launch = launch
    simulator_module.wp = standin
    return launch

"""The OP's local environment model: a plane plus a stiffness map over plane coordinates.

The stiffness map is a regular grid of ``nu x nv`` cells over plane coordinates
``u = (u1, u2)`` [m] (see ``core.geometry.plane_coords``): cell (i, j) covers
``u0 + i*cell_u <= u1 < u0 + (i+1)*cell_u`` and likewise for u2; points outside the grid
use the nearest cell. The map array has one row per cell (flat index ``i * nv + j``)
with the columns below. A cell starts with the prior ``k_init`` and is replaced by a
measured value from the TOP's model updates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

MAP_K = 0  # stiffness to render [N/m]
MAP_MEASURED = 1  # 1.0 measured, 0.0 prior
MAP_REL_STD = 2  # relative std of the measured value
MAP_T_UPDATE = 3  # OP time of the last update [s]
MAP_COLS = 4


def new_map(n_cells: int, k_init_n_per_m: float | np.ndarray) -> np.ndarray:
    """A map of ``n_cells`` rows filled with the prior stiffness (scalar or per cell)."""
    m = np.zeros((n_cells, MAP_COLS))
    m[:, MAP_K] = k_init_n_per_m
    return m


@njit(cache=True, error_model="numpy", inline="always")
def _axis_cell(u: float, u0: float, cell: float, n: int) -> int:
    """Cell of coordinate ``u`` [m] along one grid axis of ``n`` cells of ``cell`` [m] from ``u0``, clamped."""
    # a grid one cell wide (or deep) puts every point in its cell 0 on that axis: no division
    # (called every tick by the world, the OP and the TOP; most grids are one cell deep)
    if n <= 1:
        return 0
    f = (u - u0) / cell
    i = 0 if not (f > 0.0) else int(f)
    return n - 1 if i > n - 1 else i


@njit(cache=True, error_model="numpy")
def cell_index(u1: float, u2: float, u0: float, v0: float, cell_u: float, cell_v: float, nu: int, nv: int) -> int:
    """Flat cell index of plane coordinates (u1, u2) [m], clamped to the grid."""
    return _axis_cell(u1, u0, cell_u, nu) * nv + _axis_cell(u2, v0, cell_v, nv)

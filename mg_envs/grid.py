"""The public face of :mod:`mg_envs.grids`: grids, grid files and pandapower conversion by one name.

A thin module, as PettingZoo's ``pistonball_v6``: the code lives in :mod:`mg_envs.grids` (the
grid's data in :mod:`~mg_envs.grids.grid`, its files in :mod:`~mg_envs.grids.grid_io`, the
pandapower converters in :mod:`~mg_envs.grids.pandapower_import` and
:mod:`~mg_envs.grids.pandapower_export`); this module hands their names on, so that
``from mg_envs.grid import load_grid, from_pandapower`` keeps working. The pandapower converters
import pandapower only when called (the ``pandapower`` extra).
"""

from mg_envs.grids.grid import (
    GRID_FORMAT_VERSION, GRID_NAME, MAX_NAME_LENGTH, FrozenMapping, Grid, Line, adjacency_from_edges, check_grid_name,
    electrical_neighbours,
)
from mg_envs.grids.grid_io import grid_from_dict, grid_to_dict, load_grid, shipped_grids
from mg_envs.grids.pandapower_export import to_pandapower
from mg_envs.grids.pandapower_import import from_pandapower

__all__ = [
    "GRID_FORMAT_VERSION", "GRID_NAME", "MAX_NAME_LENGTH", "FrozenMapping", "Grid", "Line", "check_grid_name",
    "adjacency_from_edges", "electrical_neighbours", "from_pandapower", "grid_from_dict", "grid_to_dict", "load_grid",
    "shipped_grids", "to_pandapower",
]

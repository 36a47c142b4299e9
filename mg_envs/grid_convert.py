"""``python -m mg_envs.grid_convert``: write the shipped benchmark grids and their scenarios.

A thin module that keeps the command's name; the code is :mod:`mg_envs.grids.benchmark_grids`
(needs the ``pandapower`` extra).
"""

from mg_envs.grids.benchmark_grids import main

__all__ = ["main"]

if __name__ == "__main__":
    main()

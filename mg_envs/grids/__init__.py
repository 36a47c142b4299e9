"""mg_envs.grids: the grid as data and the algebra of its network.

One job: what a microgrid *is*, before any scenario or simulation. The grid's buses, lines,
inverters and communication graphs (:mod:`~mg_envs.grids.grid`), its parameter presets
(:mod:`~mg_envs.grids.presets`), grid files and the shipped grids (:mod:`~mg_envs.grids.grid_io`),
synthetic grids (:mod:`~mg_envs.grids.synthetic`), the conversion from and to pandapower
(:mod:`~mg_envs.grids.pandapower_import`, :mod:`~mg_envs.grids.pandapower_export`) and the
writer of the shipped benchmark grids (:mod:`~mg_envs.grids.benchmark_grids`), and the network
algebra: admittance matrices, Kron reduction (also without tripped inverters), the nominal
network's base loads (:mod:`~mg_envs.grids.network`) and the sparse factored network
(:mod:`~mg_envs.grids.sparse_network`).

May import: :mod:`mg_envs.errors`, :mod:`mg_envs.validate` and its own modules; never a
scenario, the simulator, an env face, a policy or the evaluation (the layer order is checked
by ``tests/test_layers.py``). Users import its names from :mod:`mg_envs.grid`.
"""

"""mg_envs.sim: the batched simulator, ``n_envs`` microgrids stepped together.

One job: advance the droop-controlled network by one control period, for every row at once, and
say what each inverter observes and is rewarded. The simulator's state and its step
(:mod:`~mg_envs.sim.core`), the network in force in each row (:mod:`~mg_envs.sim.networks`), each
row's episode bookkeeping (:mod:`~mg_envs.sim.rows`), the physics written once and its droop law
(:mod:`~mg_envs.sim.physics`, :mod:`~mg_envs.sim.droop_law`), the numba kernels of the dense and
the sparse network (:mod:`~mg_envs.sim.kernels`, :mod:`~mg_envs.sim.sparse_kernels`), the RK4
substep from the grid's stiffness (:mod:`~mg_envs.sim.substep`, per row after a network change
:mod:`~mg_envs.sim.row_substeps`), the observation and the checks of actions and seeds
(:mod:`~mg_envs.sim.observation`, :mod:`~mg_envs.sim.actions`), the fault models at run time
(:mod:`~mg_envs.sim.fault_channel`) and the reward, whose stage cost the metrics share
(:mod:`~mg_envs.sim.reward`).

May import: :mod:`mg_envs.scenarios`, :mod:`mg_envs.grids`, :mod:`mg_envs.errors`,
:mod:`mg_envs.validate` and its own modules; never an env face, a policy or the evaluation
(checked by ``tests/test_layers.py``). numba is imported by the kernel modules only; ``import
mg_envs`` does not load them.
"""

"""mg_envs.envs: the env faces over the simulator, and their rendering.

One job: convert between a library's env API and the simulator's arrays, nothing else (the
dynamics, events, observation, reward and termination are computed once, in :mod:`mg_envs.sim`).
The PettingZoo parallel and AEC env (:mod:`~mg_envs.envs.pettingzoo_env`, public as
:mod:`mg_envs.microgrid_v0`), the Gymnasium env with one controller for every inverter
(:mod:`~mg_envs.envs.gym_env`), the natively batched Gymnasium vector env
(:mod:`~mg_envs.envs.vector_env`), what the three share (keywords, spaces, infos:
:mod:`~mg_envs.envs.faces`) and the ``ansi`` / ``rgb_array`` rendering (:mod:`~mg_envs.envs.render`).

May import: :mod:`mg_envs.sim`, :mod:`mg_envs.scenarios`, :mod:`mg_envs.grids`,
:mod:`mg_envs.errors`, :mod:`mg_envs.validate` and its own modules; never a policy or the
evaluation (checked by ``tests/test_layers.py``). matplotlib only inside ``rgb_array`` rendering.
"""

"""The post-step numba kernel called on a :class:`~mg_envs.sim.core.MicrogridCore`'s arrays.

One call computes every row's observation, reward, consensus error and failure code
(:func:`mg_envs.sim.kernels.post_step`); the loading column, which the kernel does not compute,
is filled after it (:func:`mg_envs.sim.observation.loading_column`). Kept apart from
:mod:`mg_envs.sim.observation` (the fields and their numpy reference), which the kernels import.
"""

from __future__ import annotations

import numpy as np

from mg_envs.sim.observation import LOADING, OBS_DIM, loading_column


def post_step_numba(core):
    """(obs, reward, (L V), bad codes) of a :class:`~mg_envs.sim.core.MicrogridCore`'s state from the
    numba kernel (:func:`mg_envs.sim.kernels.post_step`), the loading column filled after it."""
    from mg_envs.sim.kernels import post_step

    nb, n = core.v.shape
    obs = np.empty((nb, n, OBS_DIM), dtype=np.float32)
    rew = np.empty((nb, n))
    lv = np.empty((nb, n))
    bad = np.empty(nb, dtype=np.int8)
    # the sparse network reads neighbour lists; the dense one the adjacency (empty lists)
    net = core.networks
    post_step(core.v, core.p, core.q, core.omega, core.u, core.u_prev, net.adjacency, net.neighbour_lists(), net.degree,
              core.params.n_v_per_var, core.v_ref, core.u_max, core._post_consts,
              core.band_lo, core.band_hi, obs, rew, lv, bad)
    obs[..., LOADING] = loading_column(core.p, core.q, core.s_rated)
    return obs, rew, lv, bad


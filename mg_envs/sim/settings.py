"""The simulator's keywords checked and resolved before any array is built.

:class:`~mg_envs.sim.core.MicrogridCore` calls these in its constructor: the keywords' types and
ranges (:func:`check_keywords`), the network it runs on with the current limit
(:func:`network_and_limit`: the sparse network from a size on, dense when inverters may trip or
their current is limited) and the episode length's two names (:func:`episode_steps`). Each
error names the keyword, the value and what was expected.
"""

from __future__ import annotations

import math

import numpy as np

from mg_envs.errors import did_you_mean
from mg_envs.sim.networks import NETWORKS, auto_network
from mg_envs.sim.physics import HAVE_NUMBA, PHYSICS
from mg_envs.validate import check_core_keywords


def check_keywords(n_envs, u_max_frac, max_substep_s, physics, backend, network, current_limit) -> None:
    """Raise ValueError naming the first keyword of the core that is out of its range."""
    check_core_keywords(n_envs, u_max_frac, max_substep_s, physics=physics, backend=backend, network=network)
    if not isinstance(current_limit, (bool, np.bool_)):
        raise ValueError(f"current_limit={current_limit!r}; expected True or False")
    if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
        raise ValueError(f"n_envs={n_envs!r}: expected an integer >= 1")
    if physics not in PHYSICS:
        raise ValueError(f"physics={physics!r}{did_you_mean(str(physics), PHYSICS)}; expected one of {PHYSICS}")
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"backend={backend!r}; expected 'auto', 'numba' or 'numpy'")
    if network not in NETWORKS:
        raise ValueError(f"network={network!r}{did_you_mean(str(network), NETWORKS)}; expected one of {NETWORKS}")
    if network == "sparse" and (backend == "numpy" or not HAVE_NUMBA):
        raise ValueError(f"network='sparse' runs on the numba kernels; backend={backend!r} "
                         f"(numba installed: {HAVE_NUMBA}) cannot run it: use network='dense'")
    if max_substep_s != "auto" and not (
        isinstance(max_substep_s, (int, float)) and math.isfinite(max_substep_s) and max_substep_s > 0
    ):
        raise ValueError(f"max_substep_s={max_substep_s!r}: expected 'auto' or a positive number of seconds")


def network_and_limit(network: str, n_inv: int, backend: str, trips: bool, current_limit: bool, vf: bool,
                      inverters, preset_name: str, scenario_name: str):
    """(the network that runs, each inverter's current limit or None).

    ``inverters`` is the preset's per-inverter parameters (``s_rated_va``, ``i_max_pu``,
    ``i_rated``). The current limit runs on the dense network, in the voltage task, with ratings;
    a scenario that trips inverters runs dense too (a tripped inverter's reduced network is
    dense, :func:`mg_envs.grids.network.reduce_without`)."""
    i_max = None
    if current_limit:
        if vf:
            raise ValueError("current_limit=True runs the voltage task only; task='voltage_frequency' with the "
                             "current limit is not built yet: use current_limit=False")
        if inverters.s_rated_va is None:
            raise ValueError(f"current_limit=True needs inverter ratings, but preset {preset_name!r} has "
                             "no s_rated_va; give one (VA, one value or one per inverter)")
        if network == "sparse":
            raise ValueError("current_limit=True runs on the dense network; network='sparse' cannot run it: "
                             "use network='dense' or 'auto'")
        network = "dense"
        i_max = inverters.i_max_pu * inverters.i_rated
    if network == "auto":
        network = auto_network(n_inv, HAVE_NUMBA and backend != "numpy" and not trips)
    elif network == "sparse" and trips:
        raise ValueError(f"network='sparse' cannot run scenario {scenario_name!r}: it trips inverters, "
                         "whose reduced network is dense; use network='dense' or 'auto'")
    return network, i_max


def episode_steps(max_cycles, max_episode_steps):
    """``max_cycles``, or Gymnasium's name for it; both given must agree."""
    if max_episode_steps is not None:
        if max_cycles is not None and max_cycles != max_episode_steps:
            raise ValueError(
                f"max_cycles={max_cycles!r} and max_episode_steps={max_episode_steps!r} disagree; "
                "they are the same setting, give one"
            )
        return max_episode_steps
    return max_cycles

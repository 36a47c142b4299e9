"""What a controller may know before an episode starts: the context, and the nominal network model.

:func:`make_context` reads only static facts of a reset env of this package (the grid, the
preset, the scenario's control period and ``controller`` block, the communication graph at
t = 0) into a read-only :class:`PolicyContext`; a model-based controller also gets the
:class:`NominalModel` (:func:`nominal_model`): every line closed and the preset's base load,
Kron-reduced onto the inverters. Nothing here depends on the scenario's events.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any

import numpy as np

from mg_envs.grids.network import base_loads, reduce_network
from mg_envs.sim.observation import ObservationSpec
from mg_envs.sim.physics import DroopParams


@dataclass(frozen=True)
class NominalModel:
    """The nominal network, given only to model-based controllers (``needs_model = True``).

    A static fact of the grid and preset, the same for every scenario: every line of the grid
    closed and the preset's base load (:func:`mg_envs.grids.network.base_loads`, drawn at the
    nominal voltage) at every load bus of the grid (``Grid.load_buses``), nothing elsewhere. It is
    what a designer knows from the single-line diagram; it says nothing of the episode's realised
    loads, open lines or events, so a model-based controller has to learn the actual network from
    its measurements like any other.

    Attributes:
        g, b: (n_inv, n_inv) real and imaginary parts of that network Kron-reduced onto the
            inverter buses (S), read-only.
        params: the inverters' droop parameters (set points, gains, V_ref, filter constant),
            read-only copies.
        physics: ``"phasor"`` or ``"paper"``, the plant model of the env.
    """

    g: np.ndarray
    b: np.ndarray
    params: DroopParams
    physics: str


@dataclass(frozen=True)
class PolicyContext:
    """What a controller may know before the episode starts: static facts only.

    Nothing here depends on the scenario's events, their times, buses or load levels, nor on the
    realised initial loads and line status. Arrays are read-only copies.

    Attributes:
        agents: agent names in inverter order.
        control_period_s: T_s (s).
        u_max_v: (n_inv,) input scale: action 1 means u = u_max (V).
        v_ref_v: (n_inv,) voltage references (V).
        adjacency: (n_inv, n_inv) 0/1 communication graph at t = 0 (what the message layer knows
            of its own links when the episode starts). Later changes arrive through the
            observation (its ``degree``, ``v_nbr_dev``, ``consensus_err`` and ``q_share_err``
            fields) and through :meth:`Policy.set_communication_graph`.
        obs_spec: decodes observation vectors into physical quantities (its own read-only copy).
        controller: read-only mapping of the scenario's ``controller`` block (per-scenario
            settings such as ``horizon``, ``q_weight``, ``v_min_v``); empty when it has none.
        preset_name: ``"paper"``, ``"stressed"`` or a custom preset's name.
        model: the :class:`NominalModel`, or None (given only to policies that ask for it).
        task: ``"voltage"``, or ``"voltage_frequency"`` (actions (a_V, a_omega) per agent; the
            observation has the fields of :data:`mg_envs.sim.vf_task.VF_FIELDS` appended).
        u_omega_max_rad_s: the V+f task's frequency-input scale (rad/s); None in the voltage task.
    """

    agents: tuple[str, ...]
    control_period_s: float
    u_max_v: np.ndarray
    v_ref_v: np.ndarray
    adjacency: np.ndarray
    obs_spec: ObservationSpec
    preset_name: str
    controller: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    model: NominalModel | None = None
    task: str = "voltage"
    u_omega_max_rad_s: float | None = None

    @property
    def n_agents(self) -> int:
        return len(self.agents)


def _frozen(value):
    """A read-only deep copy of a JSON-like value: mappings -> MappingProxyType, lists -> tuples."""
    if isinstance(value, Mapping):
        return MappingProxyType({str(k): _frozen(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, np.ndarray):
        return read_only(value)
    return value


def read_only(a) -> np.ndarray:
    """A read-only float copy of ``a``."""
    out = np.array(a, dtype=float, copy=True)
    out.flags.writeable = False
    return out


def nominal_model(env) -> NominalModel:
    """The :class:`NominalModel` of an env of this package: all lines closed, base load at every load bus."""
    core = env.core
    grid, preset = core.grid, core.preset
    p, q = base_loads(grid, preset)
    red = reduce_network(grid, np.ones(grid.n_lines, dtype=bool), p, q, core.v_nominal)
    params = DroopParams(*(read_only(x) for x in core.params))
    return NominalModel(read_only(red.y_red.real), read_only(red.y_red.imag), params, core.physics)


def make_context(env, with_model: bool = False) -> PolicyContext:
    """The :class:`PolicyContext` of a reset PettingZoo env of this package.

    Reads only static facts: the grid, the preset, the scenario's control period and
    ``controller`` block, and the communication graph in force at t = 0 (after any t = 0
    events). ``with_model`` adds the :func:`nominal_model`.
    """
    core = env.core
    if core.needs_reset[0] or core.compiled[0] is None:
        raise RuntimeError("make_context: reset the env first (the communication graph at t = 0 is set by reset)")
    return PolicyContext(
        agents=tuple(core.agents), control_period_s=float(core.dt), u_max_v=read_only(core.u_max),
        v_ref_v=read_only(core.v_ref), adjacency=read_only(core.adjacency[0]),
        obs_spec=replace(core.obs_spec, v_ref_v=read_only(core.obs_spec.v_ref_v),
                         u_max_v=read_only(core.obs_spec.u_max_v)),
        preset_name=core.preset.name, controller=_frozen(core.scenario.controller or {}),
        model=nominal_model(env) if with_model else None,
        task=core.task, u_omega_max_rad_s=core.u_omega_max if core.vf else None,
    )

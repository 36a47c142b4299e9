"""Grids to pandapower networks, so that pandapower's AC power flow can check the simulator
(needs the ``pandapower`` extra: ``pip install mg-envs[pandapower]``).

:func:`to_pandapower` turns a grid (and a load level) into a pandapower network whose loads are
constant-impedance shunts (and whose pi models' shunt halves are shunts at the branches' ends); :func:`add_injections` puts the inverters' powers in;
:func:`bus_voltages` rebuilds every bus voltage from the inverters' voltages (the Kron
reduction's eliminated buses carry no injection), for comparison with pandapower's result.
The other direction, a pandapower network to a grid, is :mod:`mg_envs.grids.pandapower_import`.
"""

from __future__ import annotations

import math

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.network import admittance_matrix, energized_buses, load_admittances, shunt_injections
from mg_envs.grids.pandapower_import import require_pandapower
from mg_envs.grids.presets import Preset, get_preset
from mg_envs.grids.network import base_loads


def to_pandapower(
    grid: Grid,
    *,
    preset: "str | Preset | dict | None" = None,
    load_p_w: "np.ndarray | None" = None,
    load_q_var: "np.ndarray | None" = None,
    line_closed: "np.ndarray | None" = None,
    v_nominal_v: float | None = None,
):
    """A pandapower network of ``grid`` with its loads as shunts (constant impedance; no sources yet).

    Args:
        grid: the grid.
        preset: the preset whose base load is used when ``load_p_w`` is not given, and whose
            mean V_ref is the nominal voltage (the one at which loads draw their rating).
        load_p_w, load_q_var: (n_buses,) loads (W, var) at the nominal voltage.
        line_closed: bool (n_lines,) line status (default: the grid's normal state).
        v_nominal_v: the buses' ``vn_kv`` times 1000 (default: the preset's mean V_ref, as in
            the simulator).

    Lines keep their names; pandapower bus ``k`` is grid bus ``k + 1``. Add the inverters with
    :func:`add_injections` and run ``pandapower.runpp``.
    """
    pp = require_pandapower()
    p = get_preset(preset, grid)
    if load_p_w is None:
        load_p_w, load_q_var = base_loads(grid, p)
    load_q_var = np.zeros(grid.n_buses) if load_q_var is None else load_q_var
    closed = grid.normally_closed() if line_closed is None else np.asarray(line_closed, dtype=bool)
    v_nom = float(np.mean(p.per_inverter(grid.n_inverters).v_ref_v)) if v_nominal_v is None else float(v_nominal_v)
    net = pp.create_empty_network(name=grid.name, f_hz=grid.f0_hz)
    names = grid.bus_names or tuple(f"bus {k + 1}" for k in range(grid.n_buses))
    for k in range(grid.n_buses):
        pp.create_bus(net, vn_kv=v_nom / 1e3, name=names[k], index=k)
    omega0 = 2 * math.pi * grid.f0_hz
    for k, ln in enumerate(grid.lines):
        pp.create_line_from_parameters(
            net, ln.from_bus - 1, ln.to_bus - 1, length_km=1.0, r_ohm_per_km=ln.r_ohm,
            x_ohm_per_km=omega0 * ln.l_mh * 1e-3, c_nf_per_km=0.0, max_i_ka=1e6, name=ln.name,
            in_service=bool(closed[k]), index=k,
        )
    # the pi models' shunt halves (line charging, magnetising branches) as shunts at both ends:
    # pandapower's shunt draws p_mw + j q_mvar at vn_kv, so y = (p - j q) / vn^2 gives p = g vn^2
    # and q = -b vn^2
    # (an open line switched at one end only keeps its charging at the other: shunt_injections)
    for bus, y_sh in enumerate(shunt_injections(grid, closed)):
        if y_sh != 0:
            s_mva = y_sh * v_nom**2 / 1e6
            pp.create_shunt(net, bus, p_mw=s_mva.real, q_mvar=-s_mva.imag, name=f"bus {bus + 1} pi shunts")
    # constant-impedance loads as shunts: pandapower puts them into its admittance matrix. (A
    # voltage-dependent pandapower load at a bus that also has an sgen is scaled together with
    # the sgen's power in pandapower 3.5, which is not a constant impedance.)
    for b in np.flatnonzero((np.asarray(load_p_w) != 0) | (np.asarray(load_q_var) != 0)):
        pp.create_shunt(net, int(b), p_mw=float(load_p_w[b]) / 1e6, q_mvar=float(load_q_var[b]) / 1e6,
                        name=f"load {b + 1}")
    return net


def add_injections(net, grid: Grid, p_w, q_var, v_slack_v: float, theta_slack_rad: float = 0.0,
                   slack: int = 0) -> None:
    """Put the inverters into ``net`` (from :func:`to_pandapower`): inverter ``slack`` (0-based) as
    the reference bus at voltage ``v_slack_v`` (V) and angle ``theta_slack_rad``, every other one
    as a fixed injection ``p_w[k]``, ``q_var[k]`` (W, var)."""
    pp = require_pandapower()
    vn = float(net.bus.vn_kv.iat[0]) * 1e3
    for k, b in enumerate(grid.inverter_buses):
        if k == slack:
            pp.create_ext_grid(net, b - 1, vm_pu=v_slack_v / vn, va_degree=math.degrees(theta_slack_rad))
        else:
            pp.create_sgen(net, b - 1, p_mw=float(p_w[k]) / 1e6, q_mvar=float(q_var[k]) / 1e6,
                           name=f"inverter_{k + 1}")


def bus_voltages(grid: Grid, e_inverter: np.ndarray, load_p_w, load_q_var, v_nominal_v: float,
                 line_closed=None) -> np.ndarray:
    """Complex voltage (n_buses,) of every bus, rebuilt from the inverters' voltages (V).

    The Kron reduction's eliminated buses carry no injection, so ``V_e = -Y_ee^{-1} Y_ek E``
    (``E`` = ``e_inverter``, (n_inverters,)). Buses cut off from every inverter are NaN.
    """
    closed = grid.normally_closed() if line_closed is None else np.asarray(line_closed, dtype=bool)
    y = admittance_matrix(grid, closed, load_admittances(load_p_w, load_q_var, v_nominal_v))
    alive = energized_buses(grid, closed)
    inv = np.array(grid.inverter_buses) - 1
    is_inv = np.zeros(grid.n_buses, dtype=bool)
    is_inv[inv] = True
    elim = np.flatnonzero(alive & ~is_inv)
    out = np.full(grid.n_buses, np.nan + 0j)
    out[inv] = e_inverter
    if elim.size:
        out[elim] = -np.linalg.solve(y[np.ix_(elim, elim)], y[np.ix_(elim, inv)] @ e_inverter)
    return out

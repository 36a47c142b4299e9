"""Network algebra: bus admittance matrix, constant-impedance loads, Kron reduction, Laplacians.

Every branch is a pi model: its series admittance between its ends and half its shunt admittance
(line charging, a transformer's magnetising branch) at each end; a grid whose ``line_charging``
is off, or whose branches have no shunt (the paper's), has the series branches only.

All functions are pure; arrays are indexed from 0 (bus b of a file is row b - 1). Besides the
reduction of a grid onto its inverter buses (:func:`reduce_network`) there are the reduction onto
the inverters that are still connected when some have tripped (:func:`reduce_without`), the
loads of the nominal network (:func:`base_loads`) and the graph Laplacian of a communication graph.
The same network without the dense reduced matrix, factored sparsely, is
:mod:`mg_envs.grids.sparse_network`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.presets import Preset


def line_admittances(grid: Grid) -> np.ndarray:
    """Series admittance y_k = 1 / (r_k + j*2*pi*f0*L_k) of every line (S), shape (n_lines,)."""
    omega0 = 2.0 * math.pi * grid.f0_hz
    z = np.array([ln.r_ohm + 1j * omega0 * ln.l_mh * 1e-3 for ln in grid.lines])
    return 1.0 / z


def line_shunts(grid: Grid) -> np.ndarray:
    """Whole shunt admittance g + j b of every branch's pi model (S), shape (n_lines,); zeros when
    ``grid.line_charging`` is off. Half of it sits at each end of the branch."""
    if not grid.has_shunts:
        return np.zeros(grid.n_lines, dtype=complex)
    return np.array([complex(ln.g_shunt_us, ln.b_shunt_us) * 1e-6 for ln in grid.lines])


def shunt_injections(grid: Grid, line_closed: np.ndarray) -> np.ndarray:
    """complex (n_buses,): the shunt admittance (S) the pi models put at every bus for one line status.

    A closed branch puts half its shunt at each end. An open line whose switch sits at one end only
    (``open_at`` ``"from"`` or ``"to"``) still hangs from its other end: that bus sees half the
    shunt plus the other half through the series impedance, ``y/2 + (y/2) / (1 + z y/2)``.
    """
    out = np.zeros(grid.n_buses, dtype=complex)
    if not grid.has_shunts:
        return out
    y_sh = line_shunts(grid)
    z = 1.0 / line_admittances(grid)
    for k, ln in enumerate(grid.lines):
        half = 0.5 * y_sh[k]
        if half == 0:
            continue
        if line_closed[k]:
            out[ln.from_bus - 1] += half
            out[ln.to_bus - 1] += half
        elif ln.open_at != "both":
            out[(ln.to_bus if ln.open_at == "from" else ln.from_bus) - 1] += half + half / (1.0 + z[k] * half)
    return out


def load_admittances(p_w: np.ndarray, q_var: np.ndarray, v_ref_v: float) -> np.ndarray:
    """Constant-impedance load admittance (P - jQ) / V_ref^2 (S) that draws P + jQ at V_ref."""
    return (np.asarray(p_w, dtype=float) - 1j * np.asarray(q_var, dtype=float)) / v_ref_v**2


def admittance_matrix(
    grid: Grid, line_closed: np.ndarray, bus_load_y: np.ndarray
) -> np.ndarray:
    """Bus admittance matrix Y (n_buses, n_buses) with the loads on its diagonal.

    Args:
        line_closed: bool (n_lines,), True where the line is in service.
        bus_load_y: complex (n_buses,), shunt load admittance at every bus (S).
    """
    y_line = line_admittances(grid)
    n = grid.n_buses
    y = np.zeros((n, n), dtype=complex)
    for k, ln in enumerate(grid.lines):
        if not line_closed[k]:
            continue
        a, b = ln.from_bus - 1, ln.to_bus - 1
        y[a, a] += y_line[k]
        y[b, b] += y_line[k]
        y[a, b] -= y_line[k]
        y[b, a] -= y_line[k]
    if grid.has_shunts:  # the series-only grids (the paper's) keep their arithmetic bit for bit
        y[np.diag_indices(n)] += shunt_injections(grid, line_closed)
    y[np.diag_indices(n)] += bus_load_y
    return y


def admittance_matrix_sparse(grid: Grid, line_closed: np.ndarray, bus_load_y: np.ndarray):
    """:func:`admittance_matrix` as a scipy CSR matrix, built in O(n_lines + n_buses)."""
    from scipy.sparse import coo_matrix

    y_line = line_admittances(grid)[np.asarray(line_closed, dtype=bool)]
    ends = np.array([(ln.from_bus - 1, ln.to_bus - 1) for ln in grid.lines], dtype=np.int64).reshape(-1, 2)
    a, b = ends[np.asarray(line_closed, dtype=bool)].T
    diag = np.arange(grid.n_buses)
    rows = np.concatenate([a, b, a, b, diag])
    cols = np.concatenate([a, b, b, a, diag])
    data = np.concatenate([y_line, y_line, -y_line, -y_line, np.asarray(bus_load_y, dtype=complex)])
    if grid.has_shunts:
        rows = np.concatenate([rows, diag])
        cols = np.concatenate([cols, diag])
        data = np.concatenate([data, shunt_injections(grid, line_closed)])
    return coo_matrix((data, (rows, cols)), shape=(grid.n_buses, grid.n_buses)).tocsr()


def energized_buses(grid: Grid, line_closed: np.ndarray) -> np.ndarray:
    """bool (n_buses,): True for buses connected, through closed lines, to some inverter."""
    n = grid.n_buses
    neighbours: list[list[int]] = [[] for _ in range(n)]
    for k, ln in enumerate(grid.lines):
        if line_closed[k]:
            neighbours[ln.from_bus - 1].append(ln.to_bus - 1)
            neighbours[ln.to_bus - 1].append(ln.from_bus - 1)
    seen = np.zeros(n, dtype=bool)
    stack = [b - 1 for b in grid.inverter_buses]
    seen[stack] = True
    while stack:
        b = stack.pop()
        for c in neighbours[b]:
            if not seen[c]:
                seen[c] = True
                stack.append(c)
    return seen


#: Up to this many buses :func:`reduce_network` solves with the dense Y_ee (numpy's LU, O(n_buses^3),
#: as it always did: the recorded trajectories stay bit-identical); beyond, with a sparse LU of
#: Y_ee and one solve per inverter, O(nnz(L + U) n_inverters): a grid of few inverters on many
#: buses keeps the dense n_inv x n_inv network, cheap to step, without the cubic reduction.
DENSE_SOLVE_MAX_BUSES = 200


def kron_reduce_sparse(y_bus, keep: np.ndarray, eliminate: np.ndarray) -> np.ndarray:
    """:func:`kron_reduce` of a scipy sparse ``y_bus``: Y_ee factored by a sparse LU (SuperLU), the
    (n_eliminated, n_keep) block Y_ee^{-1} Y_ek solved column by column. Dense (n_keep, n_keep)."""
    from scipy.sparse.linalg import splu

    y = y_bus.tocsr()
    rows_k = y[keep]
    y_kk = rows_k[:, keep].toarray()
    if eliminate.size == 0:
        return y_kk
    rows_e = y[eliminate]
    y_ee = rows_e[:, eliminate].tocsc()
    y_ek = rows_e[:, keep].toarray()
    return y_kk - rows_k[:, eliminate] @ splu(y_ee).solve(y_ek)


def kron_reduce(y_bus: np.ndarray, keep: np.ndarray, eliminate: np.ndarray) -> np.ndarray:
    """Kron reduction Y_red = Y_kk - Y_ke Y_ee^{-1} Y_ek onto the ``keep`` buses.

    Exact for constant-impedance loads: the eliminated buses carry no current injection.
    """
    y_kk = y_bus[np.ix_(keep, keep)]
    if eliminate.size == 0:
        return y_kk.copy()
    y_ke = y_bus[np.ix_(keep, eliminate)]
    y_ee = y_bus[np.ix_(eliminate, eliminate)]
    return y_kk - y_ke @ np.linalg.solve(y_ee, y_bus[np.ix_(eliminate, keep)])


@dataclass(frozen=True)
class ReducedNetwork:
    """The network seen from the inverters.

    Attributes:
        y_red: complex (n_inverters, n_inverters) Kron-reduced admittance (S).
        dropped_buses: 1-based buses cut off from every inverter (dropped with their loads).
    """

    y_red: np.ndarray
    dropped_buses: tuple[int, ...]


def reduce_network(
    grid: Grid, line_closed: np.ndarray, load_p_w: np.ndarray, load_q_var: np.ndarray, v_ref_v: float
) -> ReducedNetwork:
    """Kron-reduce the grid onto its inverter buses for one line status and load level.

    Args:
        line_closed: bool (n_lines,).
        load_p_w, load_q_var: (n_buses,) load at every bus at V_ref (W, var).
        v_ref_v: the voltage at which the loads draw their rated power (V).

    A bus isolated from every inverter by open lines is dropped with its load and reported. Beyond
    :data:`DENSE_SOLVE_MAX_BUSES` buses the reduction runs on the sparse admittance matrix
    (:func:`kron_reduce_sparse`; equal to the dense one up to rounding).
    """
    alive = energized_buses(grid, line_closed)
    inv = np.array([b - 1 for b in grid.inverter_buses])
    is_inv = np.zeros(grid.n_buses, dtype=bool)
    is_inv[inv] = True
    eliminate = np.flatnonzero(alive & ~is_inv)
    dropped = tuple(int(b) + 1 for b in np.flatnonzero(~alive))
    loads = load_admittances(load_p_w, load_q_var, v_ref_v)
    if grid.n_buses > DENSE_SOLVE_MAX_BUSES:
        y_red = kron_reduce_sparse(admittance_matrix_sparse(grid, line_closed, loads), inv, eliminate)
        return ReducedNetwork(y_red, dropped)
    return ReducedNetwork(kron_reduce(admittance_matrix(grid, line_closed, loads), inv, eliminate), dropped)


def laplacian(adjacency: np.ndarray) -> np.ndarray:
    """Graph Laplacian L = D - A of a symmetric adjacency matrix."""
    adjacency = np.asarray(adjacency, dtype=float)
    return np.diag(adjacency.sum(axis=1)) - adjacency


def base_loads(grid: Grid, preset: Preset) -> tuple[np.ndarray, np.ndarray]:
    """(P, Q) (n_buses,) of the preset's base load at every load bus of the grid (W, var).

    The nominal network of a model-based controller; per-bus presets resolve bus by bus.
    """
    p = np.zeros(grid.n_buses)
    q = np.zeros(grid.n_buses)
    for bus in grid.load_buses:
        p[bus - 1], q[bus - 1] = preset.load("base", bus)
    return p, q


def reduce_without(grid: Grid, line_closed: np.ndarray, load_p_w: np.ndarray, load_q_var: np.ndarray,
                   active: np.ndarray, v_ref_v: float):
    """(G, B, bus map, dropped buses) of the network Kron-reduced onto the connected inverters.

    Args:
        line_closed: bool (n_lines,).
        load_p_w, load_q_var: (n_buses,) load at every bus at V_ref (W, var).
        active: bool (n_inverters,), False for a tripped inverter.
        v_ref_v: the voltage at which the loads draw their rated power (V).

    A tripped inverter's bus becomes an ordinary bus (eliminated with its load, if any); its row
    and column of the (n_inv, n_inv) G and B are zero, so it injects no current (P = Q = 0).
    Buses that no connected inverter reaches through closed lines are dropped with their loads.
    The bus map M (complex (n_inv, n_inv)) gives the voltage at a tripped inverter's bus,
    ``V_bus,i = (M E)_i`` from the inverter voltages E (rows of connected inverters zero; NaN
    for a tripped inverter whose bus is dropped).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_b = grid.n_buses
    ends = np.array([(ln.from_bus - 1, ln.to_bus - 1) for ln in grid.lines], dtype=np.int64).reshape(-1, 2)
    ends = ends[np.asarray(line_closed, dtype=bool)]
    links = coo_matrix((np.ones(len(ends)), (ends[:, 0], ends[:, 1])), shape=(n_b, n_b))
    _, label = connected_components(links, directed=False)
    src = np.array([b - 1 for b in grid.inverter_buses])[active]
    alive = np.isin(label, label[src])
    y_bus = admittance_matrix(grid, line_closed, load_admittances(load_p_w, load_q_var, v_ref_v))
    keep = np.zeros(n_b, dtype=bool)
    keep[src] = True
    rest = np.flatnonzero(alive & ~keep)
    y_red = kron_reduce(y_bus, src, rest)
    n = grid.n_inverters
    full = np.zeros((n, n), dtype=complex)
    idx = np.flatnonzero(active)
    full[np.ix_(idx, idx)] = y_red
    bus_map = np.zeros((n, n), dtype=complex)
    if rest.size:
        inner = -np.linalg.solve(y_bus[np.ix_(rest, rest)], y_bus[np.ix_(rest, src)])  # V_rest = inner E_src
        where = {int(b): k for k, b in enumerate(rest)}
        for i in np.flatnonzero(~active):
            bus = grid.inverter_buses[i] - 1
            bus_map[i, idx] = inner[where[bus]] if bus in where else np.nan
    dropped = tuple(int(b) + 1 for b in np.flatnonzero(~alive))
    return np.ascontiguousarray(full.real), np.ascontiguousarray(full.imag), bus_map, dropped

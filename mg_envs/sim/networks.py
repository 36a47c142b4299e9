"""The network in force in every row of the simulator: each configuration's network, built once.

A row's network changes at reset and at events (loads, lines, trips, communication graphs). A
:class:`~mg_envs.scenarios.schedule.NetworkConfig` becomes the electrical network the kernels
step (the dense Kron-reduced admittance G + jB, or the factored sparse network of
:mod:`mg_envs.grids.sparse_network`) and the communication graph the observation reads (adjacency,
Laplacian, degree, neighbour lists). :class:`RowNetworks` holds both for every row and keeps the
built networks in an LRU cache keyed on the configuration, so rows and episodes that share a
configuration share one network.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.network import laplacian, reduce_network, reduce_without
from mg_envs.grids.sparse_network import SparseNetwork, sparse_network
from mg_envs.scenarios.schedule import NetworkConfig, effective_adjacency

#: Networks remembered by :meth:`RowNetworks.lookup` (per simulator).
CACHE_SIZE = 512
#: ``network="auto"`` uses the sparse factored network from this many inverters on, the dense
#: Kron-reduced matrix below (measured crossover, docs/model.md and docs/performance.md).
SPARSE_MIN_INVERTERS = 10
NETWORKS = ("auto", "dense", "sparse")


def auto_network(n_inverters: int, sparse_possible: bool) -> str:
    """The network ``network="auto"`` picks: ``"sparse"`` for :data:`SPARSE_MIN_INVERTERS` inverters
    or more when the sparse kernels can run it (numba, not the numpy backend, no inverter trips),
    ``"dense"`` otherwise, whatever the buses. The buses decide how the dense network is built: on
    more than :data:`mg_envs.grids.network.DENSE_SOLVE_MAX_BUSES` buses by a sparse LU, O(nnz n_inv) per
    configuration instead of O(n_buses^3), so a grid of few inverters on many buses builds fast and
    steps its small n_inv x n_inv network (the sparse network would step it far slower: every
    evaluation runs over all its buses). Every shipped grid keeps the network it had: the paper grid
    and small6 dense, cigre_lv, ieee33, cigre_mv sparse."""
    return "sparse" if n_inverters >= SPARSE_MIN_INVERTERS and sparse_possible else "dense"


class RowNetworks:
    """The configuration in force in each of ``n_envs`` rows, and the arrays built from it.

    Args:
        grid: the grid.
        n_envs: rows.
        sparse: the factored sparse network (True) or the dense Kron-reduced one (False).
        v_nominal_v: the voltage at which every load draws its rated power (V).

    Attributes (per row r; n = n_inverters):
        config: the :class:`NetworkConfig` in force (None before the first reset).
        dropped: 1-based buses cut off from every inverter.
        g, b: (n_envs, n, n) real and imaginary parts of the reduced admittance (S); None when sparse.
        g_t, b_t: the same with rows innermost, (n, n, n_envs), as the SIMD kernels read them.
        nets: the row's :class:`SparseNetwork` (sparse mode; None otherwise).
        adjacency, lap: (n_envs, n, n) communication graph (without tripped inverters' links) and
            its Laplacian.
        degree: (n_envs, n) neighbours of each inverter.
        nbr: (n_envs, n, max degree) neighbour lists padded with -1 (sparse mode's post-step input).
    """

    def __init__(self, grid: Grid, n_envs: int, sparse: bool, v_nominal_v: float):
        self.grid, self.n_envs, self.sparse, self.v_nominal_v = grid, n_envs, sparse, v_nominal_v
        n = self.n_inv = grid.n_inverters
        self._cache: OrderedDict[bytes, tuple] = OrderedDict()
        if sparse:
            self.g = self.b = self.g_t = self.b_t = None
        else:
            self.g = np.zeros((n_envs, n, n))
            self.b = np.zeros((n_envs, n, n))
            self.g_t = np.zeros((n, n, n_envs))
            self.b_t = np.zeros((n, n, n_envs))
        self.nets: list[SparseNetwork | None] = [None] * n_envs
        self._groups: list[tuple[SparseNetwork, np.ndarray]] | None = None
        self.nbr = np.full((n_envs, n, 1), -1, dtype=np.int64)
        self._no_lists = np.empty((n_envs, n, 0), dtype=np.int64)
        self.adjacency = np.zeros((n_envs, n, n))
        self.lap = np.zeros((n_envs, n, n))
        self.degree = np.zeros((n_envs, n))
        self.config: list[NetworkConfig | None] = [None] * n_envs
        self.dropped: list[tuple[int, ...]] = [()] * n_envs

    def build(self, config: NetworkConfig) -> tuple:
        """The network of ``config``, built afresh: ``(g, b, dropped)`` dense, ``(net, dropped)``
        sparse, ``(g, b, bus map, dropped)`` with tripped inverters (always dense)."""
        grid = self.grid
        if config.active is not None:  # tripped inverters (dense only, see MicrogridCore)
            return reduce_without(grid, config.line_closed, config.load_p_w, config.load_q_var, config.active,
                                  self.v_nominal_v)
        if self.sparse:
            net = sparse_network(grid, config.line_closed, config.load_p_w, config.load_q_var, self.v_nominal_v)
            return net, net.dropped_buses
        red = reduce_network(grid, config.line_closed, config.load_p_w, config.load_q_var, self.v_nominal_v)
        return np.ascontiguousarray(red.y_red.real), np.ascontiguousarray(red.y_red.imag), red.dropped_buses

    def lookup(self, config: NetworkConfig) -> tuple:
        """:meth:`build` through the LRU cache of the last :data:`CACHE_SIZE` configurations."""
        key = config.network_key()
        hit = self._cache.get(key)
        if hit is None:
            hit = self.build(config)
            self._cache[key] = hit
            if len(self._cache) > CACHE_SIZE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return hit

    def assign(self, rows, config: NetworkConfig) -> tuple:
        """Give ``rows`` (an index or an index array) the configuration ``config``; returns its network."""
        hit = self.lookup(config)
        adjacency = config.adjacency if config.active is None else effective_adjacency(config)
        for r in np.atleast_1d(rows):
            self.config[r] = config
            self.dropped[r] = hit[-1]
        if self.sparse:
            for r in np.atleast_1d(rows):
                self.nets[r] = hit[0]
            self._groups = None
            self._set_neighbours(rows, adjacency)
        else:
            g, b = hit[0], hit[1]
            self.g[rows] = g
            self.b[rows] = b
            self.g_t[:, :, rows] = g[..., None] if np.ndim(rows) else g
            self.b_t[:, :, rows] = b[..., None] if np.ndim(rows) else b
        self.adjacency[rows] = adjacency
        self.lap[rows] = laplacian(adjacency)
        self.degree[rows] = adjacency.sum(axis=1)
        return hit

    def _set_neighbours(self, rows, adjacency: np.ndarray) -> None:
        """Write the communication graph ``adjacency`` (n_inv, n_inv) of ``rows`` as neighbour lists
        into :attr:`nbr`, padded with -1."""
        deg = int(adjacency.sum(axis=1).max()) if adjacency.size else 0
        if deg > self.nbr.shape[2]:
            grown = np.full((self.n_envs, self.n_inv, deg), -1, dtype=np.int64)
            grown[:, :, :self.nbr.shape[2]] = self.nbr
            self.nbr = grown
        lists = np.full((self.n_inv, self.nbr.shape[2]), -1, dtype=np.int64)
        for i in range(self.n_inv):
            js = np.flatnonzero(adjacency[i])
            lists[i, :js.size] = js
        self.nbr[rows] = lists

    def neighbour_lists(self) -> np.ndarray:
        """The post-step kernel's neighbour lists: :attr:`nbr` when sparse; empty lists when dense,
        whose kernel reads the adjacency."""
        return self.nbr if self.sparse else self._no_lists

    def groups(self) -> list[tuple[SparseNetwork, np.ndarray]]:
        """Sparse mode: (network, rows that share it) pairs, rebuilt after a configuration change."""
        if self._groups is None:
            by_id: dict[int, tuple[SparseNetwork, list[int]]] = {}
            for r, net in enumerate(self.nets):
                if net is not None:
                    by_id.setdefault(id(net), (net, []))[1].append(r)
            self._groups = [(net, np.array(rows, dtype=np.int64)) for net, rows in by_id.values()]
        return self._groups

"""The network seen from the inverters without forming the dense Kron-reduced matrix.

The Kron-reduced admittance ``Y_red = Y_kk - Y_kl Y_ll^{-1} Y_lk`` (k: inverter buses, l: the
other energized buses) is dense even when the grid is sparse, so a step costs O(n^2) per row.
Here ``Y_ll`` is factored once per network configuration with a sparse LU (SuperLU through
:func:`scipy.sparse.linalg.splu`: minimum-degree order on the pattern of Y_ll + Y_ll^T, threshold
pivoting that prefers the diagonal, no equilibration) as
``P_r Y_ll P_c = L U``, and the inverter currents are evaluated in O(nnz) as::

    I = Y_kk E - (Y_kl P_c) U^{-1} L^{-1} (P_r Y_lk) E

which is the same linear map as ``Y_red E`` (exact for constant-impedance loads; round-off
only). The permutations are folded into ``Y_kl`` and ``Y_lk`` when the network is built, so the
kernels (:mod:`mg_envs.sim.sparse_kernels`) do two sparse products and two triangular solves.

All matrices are packed into one int64 array (CSR pointers and column indices) and one float64
array (real and imaginary parts), with a table of offsets, so that a numba kernel takes three
arguments for the whole network.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.network import admittance_matrix_sparse, energized_buses, load_admittances

#: Order of the CSR blocks in :attr:`SparseNetwork.meta`.
BLOCKS = ("kk", "lk", "lower", "upper", "kl")


@dataclass(frozen=True)
class SparseNetwork:
    """A factored network configuration.

    Attributes:
        n_inv: number of inverters (rows of ``Y_kk``).
        n_int: number of energized non-inverter buses (size of ``Y_ll``).
        ints: int64, the CSR pointers and column indices of every block, concatenated.
        vals: float64, the real and imaginary values of every block, concatenated, then the
            real and imaginary parts of ``1 / diag(U)``.
        meta: int64 (len(BLOCKS), 4): per block the offsets of its pointer array and index
            array in ``ints`` and of its real and imaginary values in ``vals``; one more row
            holds the offsets of ``1 / diag(U)`` (real, imaginary) in ``vals``.
        dropped_buses: 1-based buses cut off from every inverter (dropped with their loads).
        nnz_lu: non-zeros of L and U (a measure of fill-in).
    """

    n_inv: int
    n_int: int
    ints: np.ndarray
    vals: np.ndarray
    meta: np.ndarray
    dropped_buses: tuple[int, ...]
    nnz_lu: int

    def csr(self, block: str):
        """The block ``block`` (one of :data:`BLOCKS`) as a complex scipy CSR matrix."""
        from scipy.sparse import csr_matrix

        k = BLOCKS.index(block)
        po, io, ro, im = self.meta[k]
        rows = self.n_int if block in ("lk", "lower", "upper") else self.n_inv
        cols = self.n_inv if block in ("kk", "lk") else self.n_int
        ptr = self.ints[po:po + rows + 1]
        nnz = int(ptr[-1])
        data = self.vals[ro:ro + nnz] + 1j * self.vals[im:im + nnz]
        return csr_matrix((data, self.ints[io:io + nnz], ptr), shape=(rows, cols))

    def currents(self, e: np.ndarray) -> np.ndarray:
        """Complex inverter currents I = Y_red E (n_inv,) for complex voltages ``e`` (n_inv,).

        The scipy twin of the numba kernels (used by the tests and the eigenvalue estimate).
        """
        from scipy.sparse.linalg import spsolve_triangular

        out = self.csr("kk") @ e
        if self.n_int == 0:
            return out
        c = self.csr("lk") @ e
        lower = self.csr("lower")
        lower.setdiag(1.0)
        y = spsolve_triangular(lower.tocsr(), c, lower=True)
        upper = self.csr("upper")
        ro, im = self.meta[len(BLOCKS), :2]
        upper.setdiag(1.0 / (self.vals[ro:ro + self.n_int] + 1j * self.vals[im:im + self.n_int]))
        x = spsolve_triangular(upper.tocsr(), y, lower=False)
        return out - self.csr("kl") @ x

    def dense(self) -> np.ndarray:
        """The dense Kron-reduced admittance (n_inv, n_inv), column by column (for tests)."""
        eye = np.eye(self.n_inv, dtype=complex)
        return np.stack([self.currents(eye[:, j]) for j in range(self.n_inv)], axis=1)


def _pack(blocks: list, diag_inv: np.ndarray, n_inv: int, n_int: int, dropped, nnz_lu) -> SparseNetwork:
    ints, vals, meta = [], [], []
    ipos = vpos = 0
    for mat in blocks:
        mat = mat.tocsr()
        mat.sort_indices()
        ptr = mat.indptr.astype(np.int64)
        idx = mat.indices.astype(np.int64)
        data = np.asarray(mat.data, dtype=complex)
        meta.append([ipos, ipos + ptr.size, vpos, vpos + data.size])
        ints += [ptr, idx]
        vals += [data.real, data.imag]
        ipos += ptr.size + idx.size
        vpos += 2 * data.size
    meta.append([vpos, vpos + diag_inv.size, 0, 0])
    vals += [diag_inv.real, diag_inv.imag]
    return SparseNetwork(
        n_inv, n_int, np.ascontiguousarray(np.concatenate(ints)), np.ascontiguousarray(np.concatenate(vals)),
        np.ascontiguousarray(np.array(meta, dtype=np.int64)), tuple(dropped), int(nnz_lu),
    )


def sparse_network(
    grid: Grid, line_closed: np.ndarray, load_p_w: np.ndarray, load_q_var: np.ndarray, v_ref_v: float
) -> SparseNetwork:
    """Factor the network of one line status and load level (same arguments as
    :func:`mg_envs.grids.network.reduce_network`).

    A bus isolated from every inverter by open lines is dropped with its load and reported.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import splu

    alive = energized_buses(grid, line_closed)
    y = admittance_matrix_sparse(grid, line_closed, load_admittances(load_p_w, load_q_var, v_ref_v))
    inv = np.array([b - 1 for b in grid.inverter_buses])
    is_inv = np.zeros(grid.n_buses, dtype=bool)
    is_inv[inv] = True
    elim = np.flatnonzero(alive & ~is_inv)
    dropped = [int(b) + 1 for b in np.flatnonzero(~alive)]
    n, m = inv.size, elim.size
    y_kk = y[inv][:, inv]
    if m == 0:
        empty = csr_matrix((0, n), dtype=complex)
        return _pack([y_kk, empty, csr_matrix((0, 0), dtype=complex), csr_matrix((0, 0), dtype=complex),
                      csr_matrix((n, 0), dtype=complex)], np.zeros(0, dtype=complex), n, 0, dropped, 0)
    y_ll = y[elim][:, elim].tocsc()
    lu = splu(y_ll, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1,
              options={"SymmetricMode": True, "Equil": False})
    # P_r Y_ll P_c = L U with (P_r c)[perm_r[i]] = c[i] and (A P_c)[:, perm_c[j]] = A[:, j]
    y_lk = y[elim][:, inv].tocsr()
    order = np.empty(m, dtype=np.int64)
    order[lu.perm_r] = np.arange(m)
    lk = y_lk[order]
    order_c = np.empty(m, dtype=np.int64)
    order_c[lu.perm_c] = np.arange(m)
    kl = y[inv][:, elim].tocsc()[:, order_c]
    lower = lu.L.tocsr()
    upper = lu.U.tocsr()
    diag = upper.diagonal()
    if np.any(diag == 0):
        raise np.linalg.LinAlgError(f"grid {grid.name!r}: the internal-bus admittance matrix is singular")
    strict_lower = lower - csr_matrix((lower.diagonal(), (np.arange(m), np.arange(m))), shape=(m, m))
    strict_upper = upper - csr_matrix((diag, (np.arange(m), np.arange(m))), shape=(m, m))
    strict_lower.eliminate_zeros()
    strict_upper.eliminate_zeros()
    return _pack([y_kk, lk, strict_lower, strict_upper, kl], 1.0 / diag, n, m, dropped,
                 lower.nnz + upper.nnz)

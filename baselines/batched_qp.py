"""Batches of small dense convex QPs in one compiled call: a dual active-set (Goldfarb-Idnani) solver.

Each problem is::

    min  1/2 x' P x + q' x    s.t.   l <= A x <= u

with ``P`` positive definite. Problems come in *kinds*: ``P`` and ``A`` are fixed per kind and ``P``
is factored once when the kind is added (``P = L L'``, kept as ``J0 = L^-T``); every solve passes,
per problem, its kind and its own ``q``, ``l`` and ``u``. That is the shape of the condensed MPC
QPs of :mod:`baselines.qp`: the Hessian is fixed per inverter (and communication degree), only
the linear term and the bounds change each step.

Why a dual active-set method: from the unconstrained minimum ``-P^-1 q`` it adds the most
violated constraint, one at a time, keeping the dual feasible (Goldfarb and Idnani, "A
numerically stable dual method for solving strictly convex quadratic programs", Math.
Programming 27, 1983). The answer is the exact optimum up to rounding, not an iterate within a
tolerance; a problem with no active bound costs one triangular mat-vec pair and one pass over
the constraints, which is the common case of the MPC (its soft voltage box and input bounds are
seldom active). ``benchmarks/bench_batched_dmpc.py`` compares it with OSQP, proxsuite and
others on the controller's own QPs.

A bound beyond :data:`INF_BOUND` in magnitude counts as absent (OSQP's 1e30 works). A problem
that cannot be solved is reported per row in ``status`` (:data:`STATUS_NAMES`), never raised:
infeasible constraints, non-finite data, a kind whose ``P`` is not positive definite, or the
iteration cap. numba compiles the kernels on first use (a few seconds, said once on stderr) and
caches them next to their module.

This module is the solver's Python face (:class:`BatchedDenseQp`, :func:`factor_hessian`); the
compiled algorithm lives in :mod:`baselines.batched_qp_kernel`, the threads and the compile
notice in :mod:`baselines.numba_runtime`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from baselines.batched_qp_kernel import INF_BOUND, SOLVED, STATUS_NAMES, solve_range, gi_solve
from baselines.numba_runtime import compile_notice, run_chunks

__all__ = ["INF_BOUND", "STATUS_NAMES", "BatchSolution", "BatchedDenseQp", "factor_hessian", "gi_solve"]


# ----------------------------------------------------------------------------- Python face
def factor_hessian(P: np.ndarray) -> np.ndarray | None:
    """``J0 = L^-T`` for ``P = L L'`` (n, n), or None when ``P`` is not (numerically) positive definite."""
    P = np.asarray(P, dtype=float)
    if not np.isfinite(P).all():
        return None
    try:
        L = np.linalg.cholesky(0.5 * (P + P.T))
    except np.linalg.LinAlgError:
        return None
    diag = np.diag(L)
    if diag.min() <= 1e-10 * diag.max():
        return None
    return np.ascontiguousarray(np.linalg.inv(L).T)


class BatchSolution(NamedTuple):
    """Outcome of :meth:`BatchedDenseQp.solve`.

    Attributes:
        x: solutions (n_qp, n); rows that failed are all nan.
        status: (n_qp,) int8 codes, names in :data:`STATUS_NAMES` (0 is solved).
        iterations: (n_qp,) constraints added or dropped (0 when the last active set was taken).
        n_active: (n_qp,) constraint sides active at the solution.
    """

    x: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    n_active: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.status == SOLVED

    def status_names(self) -> list[str]:
        return [STATUS_NAMES[s] for s in self.status.tolist()]


class BatchedDenseQp:
    """A batched solver for QPs of ``n_vars`` variables and ``n_cons`` two-sided constraint rows.

    Add each kind once (:meth:`add_kind`: its ``P`` and ``A``); then :meth:`solve` takes, per
    problem, its kind and its ``q``, ``l``, ``u`` and solves every problem in one compiled call
    (on every core from :data:`baselines.numba_runtime.PARALLEL_MIN` problems on).

    Args:
        n_vars, n_cons: problem sizes (n, m).
        tol: a constraint counts as violated beyond this (its own units).
        max_iter: cap on constraint additions and drops per problem (default ``4 (n + 2 m)``).
        warm_start: try each problem's last active set first (problem ``k`` of this call against
            problem ``k`` of the last call with as many problems): in an MPC loop it is usually
            still the optimum's, which is then checked and taken without iterating. The answer
            is the same either way.
    """

    def __init__(self, n_vars: int, n_cons: int, *, tol: float = 1e-9, max_iter: int | None = None,
                 warm_start: bool = True):
        for name, value in (("n_vars", n_vars), ("n_cons", n_cons)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < (1 if name == "n_vars" else 0):
                raise ValueError(f"expected {name} as an integer >= {1 if name == 'n_vars' else 0} but found {value!r}")
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"expected tol as a finite number > 0 but found {tol!r}")
        self.n_vars, self.n_cons = int(n_vars), int(n_cons)
        self.tol = float(tol)
        self.max_iter = 4 * (self.n_vars + 2 * self.n_cons) if max_iter is None else int(max_iter)
        if self.max_iter < 1:
            raise ValueError(f"expected max_iter >= 1 but found {max_iter!r}")
        self._J0 = np.zeros((4, self.n_vars, self.n_vars))
        self._A = np.zeros((4, self.n_cons, self.n_vars))
        self._ok = np.zeros(4, dtype=np.bool_)
        self.n_kinds = 0
        if not isinstance(warm_start, bool):
            raise ValueError(f"expected warm_start as True or False but found {warm_start!r}")
        self.warm_start = warm_start
        self._active = np.zeros((0, self.n_vars), dtype=np.int64)
        self._n_active = np.zeros(0, dtype=np.int64)

    def add_kind(self, P: np.ndarray, A: np.ndarray) -> int:
        """Factor ``P`` (n, n) and store it with ``A`` (m, n); returns the kind's index.

        A ``P`` that is not positive definite is kept (no error): every problem of that kind
        then reports ``"hessian not positive definite"``.
        """
        P, A = np.asarray(P, dtype=float), np.asarray(A, dtype=float)
        n, m = self.n_vars, self.n_cons
        if P.shape != (n, n):
            raise ValueError(f"expected P of shape ({n}, {n}) but found {P.shape}")
        if A.shape != (m, n):
            raise ValueError(f"expected A of shape ({m}, {n}) but found {A.shape}")
        if not np.isfinite(A).all():
            raise ValueError(f"expected A finite but found {int((~np.isfinite(A)).sum())} non-finite entries")
        k = self.n_kinds
        if k == len(self._ok):
            self._J0 = np.concatenate([self._J0, np.zeros_like(self._J0)])
            self._A = np.concatenate([self._A, np.zeros_like(self._A)])
            self._ok = np.concatenate([self._ok, np.zeros_like(self._ok)])
        J0 = factor_hessian(P)
        self._ok[k] = J0 is not None
        self._J0[k] = 0.0 if J0 is None else J0
        self._A[k] = A
        self.n_kinds += 1
        return k

    def solve(self, kinds, q, l, u) -> BatchSolution:
        """Solve problem ``k`` of kind ``kinds[k]`` with ``q[k]`` (n,), ``l[k]``, ``u[k]`` (m,).

        ``kinds`` (n_qp,) ints; ``q`` (n_qp, n); ``l``, ``u`` (n_qp, m). Never raises for a
        problem that cannot be solved: see ``status``.
        """
        kinds = np.ascontiguousarray(kinds, dtype=np.int64)
        n_qp = kinds.shape[0] if kinds.ndim == 1 else -1
        shapes = {"q": (n_qp, self.n_vars), "l": (n_qp, self.n_cons), "u": (n_qp, self.n_cons)}
        arrays = {}
        for name, value in (("q", q), ("l", l), ("u", u)):
            arr = np.ascontiguousarray(value, dtype=float)
            if arr.shape != shapes[name] or n_qp < 0:
                raise ValueError(f"expected {name} of shape {shapes[name]} (one row per entry of kinds, "
                                 f"kinds 1-D) but found {arr.shape}")
            arrays[name] = arr
        if n_qp and (kinds.min() < 0 or kinds.max() >= self.n_kinds):
            raise ValueError(f"expected kinds in [0, {self.n_kinds}) (add_kind first) but found "
                             f"{int(kinds.min())}..{int(kinds.max())}")
        x = np.empty((n_qp, self.n_vars))
        status = np.empty(n_qp, dtype=np.int8)
        iterations = np.empty(n_qp, dtype=np.int32)
        warm = self.warm_start and len(self._n_active) == n_qp
        if not warm:
            self._active = np.zeros((n_qp, self.n_vars), dtype=np.int64)
            self._n_active = np.zeros(n_qp, dtype=np.int64)
        with compile_notice("batched QP solver"):
            run_chunks(solve_range, n_qp, kinds, self._J0, self._A, self._ok, arrays["q"], arrays["l"], arrays["u"],
                       x, status, iterations, self._active, self._n_active, warm, self.tol, self.max_iter)
        return BatchSolution(x, status, iterations, self._n_active.copy())

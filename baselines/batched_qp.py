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
caches them next to this module.
"""

from __future__ import annotations

import math
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numba
import numpy as np
from numba.core import event

__all__ = ["INF_BOUND", "STATUS_NAMES", "BatchSolution", "BatchedDenseQp", "factor_hessian", "gi_solve"]

#: Bounds at or beyond this magnitude are absent (no constraint on that side).
INF_BOUND = 1e20
SOLVED, INFEASIBLE, MAX_ITER, NON_FINITE, NOT_CONVEX = range(5)
#: ``status`` codes by index, in the words :class:`baselines.qp.QpResult` uses where they overlap.
STATUS_NAMES = ("solved", "infeasible", "maximum iterations reached", "non-finite problem data",
                "hessian not positive definite")
#: Linear dependence test of a new constraint on the active ones: ``|J2' n|^2 <= DEPENDENT * |J' n|^2``.
DEPENDENT = 1e-14
#: Batches of at least this many problems are split over the cores (smaller ones stay serial).
PARALLEL_MIN = 256


# ----------------------------------------------------------------------------- one problem
@numba.njit(cache=True, nogil=True, error_model="numpy")
def _rotate_columns(J, a, b, c, s):
    """Columns a, b of J <- (c J_a + s J_b, -s J_a + c J_b)."""
    for i in range(J.shape[0]):
        ja, jb = J[i, a], J[i, b]
        J[i, a] = c * ja + s * jb
        J[i, b] = c * jb - s * ja


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _most_violated(A, lo, hi, x, tol):
    """(side, value) of the most violated constraint side beyond ``tol``, or (-1, 0)."""
    n, m = A.shape[1], A.shape[0]
    worst = -tol
    p = -1
    for c in range(m):
        lo_c, hi_c = lo[c], hi[c]
        if lo_c <= -INF_BOUND and hi_c >= INF_BOUND:
            continue
        ax = 0.0
        for i in range(n):
            ax += A[c, i] * x[i]
        if lo_c > -INF_BOUND and ax - lo_c < worst:
            worst, p = ax - lo_c, c
        if hi_c < INF_BOUND and hi_c - ax < worst:
            worst, p = hi_c - ax, m + c
    return p, worst


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _try_active_set(J0, A, q, lo, hi, x, B, G, lam, c, active, k, tol):
    """Is the optimum the point where the sides ``active[:k]`` hold with equality? Solves that
    equality-constrained QP (``(B'B) lam = b + B'c`` with ``B = J0' N``, ``c = J0' q``,
    ``x = J0 (B lam - c)``) into ``x`` and accepts it when every multiplier is >= 0 and every
    constraint holds: then it is the KKT point, the unique optimum."""
    n, m = A.shape[1], A.shape[0]
    if k > n:
        return False
    for j in range(n):
        acc = 0.0
        for i in range(j + 1):
            acc += J0[i, j] * q[i]
        c[j] = acc
    for t in range(k):
        side = active[t]
        row = side if side < m else side - m
        sign = 1.0 if side < m else -1.0
        b = lo[row] if side < m else -hi[row]
        if abs(b) >= INF_BOUND:
            return False
        for j in range(n):
            acc = 0.0
            for i in range(j + 1):
                acc += J0[i, j] * A[row, i]
            B[j, t] = sign * acc
        acc = b
        for j in range(n):
            acc += B[j, t] * c[j]
        lam[t] = acc
    # Cholesky of B'B (k x k) into G's lower triangle, then solve for lam
    for a in range(k):
        for b2 in range(a + 1):
            acc = 0.0
            for j in range(n):
                acc += B[j, a] * B[j, b2]
            whole = acc
            for t in range(b2):
                acc -= G[a, t] * G[b2, t]
            if a == b2:
                if acc <= 1e-12 * whole:
                    return False  # dependent sides: not an active set the dual method keeps
                G[a, a] = math.sqrt(acc)
            else:
                G[a, b2] = acc / G[b2, b2]
    for a in range(k):
        acc = lam[a]
        for t in range(a):
            acc -= G[a, t] * lam[t]
        lam[a] = acc / G[a, a]
    scale = 0.0
    for a in range(k - 1, -1, -1):
        acc = lam[a]
        for t in range(a + 1, k):
            acc -= G[t, a] * lam[t]
        lam[a] = acc / G[a, a]
        scale += abs(lam[a])
    for a in range(k):
        if lam[a] < -1e-12 * (1.0 + scale):
            return False
    for j in range(n):
        acc = -c[j]
        for t in range(k):
            acc += B[j, t] * lam[t]
        c[j] = acc
    for i in range(n):
        acc = 0.0
        for j in range(i, n):
            acc += J0[i, j] * c[j]
        x[i] = acc
    p, _ = _most_violated(A, lo, hi, x, tol)
    return p < 0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def gi_solve(J0, A, q, lo, hi, x, J, R, d, z, r, mult, active, n_warm, tol, max_iter):
    """Solve one QP ``min 1/2 x'Px + q'x, lo <= A x <= hi`` with ``J0 = L^-T``, ``P = L L'``.

    ``x`` (n,) receives the solution; ``J`` (n, n), ``R`` (n, n), ``d``, ``z``, ``r`` (n,),
    ``mult`` (n + 1,) are workspace; ``active`` (n,) int64 receives the active constraint
    sides, numbered ``c < m`` for ``A_c x >= lo_c`` and ``m + c`` for ``-A_c x >= -hi_c``.
    With ``n_warm > 0``, ``active[:n_warm]`` is a guess (the last solve's active set): when it
    is the optimum's, that is checked and returned without iterating. Returns
    ``(status, iterations, n_active)``; the iterations count the constraints added or dropped.
    """
    n, m = A.shape[1], A.shape[0]
    for i in range(n):
        if not math.isfinite(q[i]):
            return NON_FINITE, 0, 0
    for c in range(m):
        if math.isnan(lo[c]) or math.isnan(hi[c]) or lo[c] >= INF_BOUND or hi[c] <= -INF_BOUND:
            return NON_FINITE, 0, 0
    if n_warm > 0 and _try_active_set(J0, A, q, lo, hi, x, J, R, d, z, active, n_warm, tol):
        for i in range(n):
            if not math.isfinite(x[i]):
                return NON_FINITE, 0, 0
        return SOLVED, 0, n_warm
    # unconstrained minimum x = -J0 J0' q (J0 upper triangular)
    for j in range(n):
        acc = 0.0
        for i in range(j + 1):
            acc += J0[i, j] * q[i]
        d[j] = acc
    for i in range(n):
        acc = 0.0
        for j in range(i, n):
            acc += J0[i, j] * d[j]
        x[i] = -acc
    n_act = 0
    iterations = 0
    copied = False  # J starts as J0, copied only once a constraint is violated
    while True:
        # step 1: the most violated constraint side
        p, worst = _most_violated(A, lo, hi, x, tol)
        if p < 0:
            for i in range(n):
                if not math.isfinite(x[i]):
                    return NON_FINITE, iterations, n_act
            return SOLVED, iterations, n_act
        if not copied:  # element by element: a slice assignment compiles numba's shape-error formatting
            for i in range(n):
                for j in range(n):
                    J[i, j] = J0[i, j]
            copied = True
        sign = 1.0 if p < m else -1.0
        row = p if p < m else p - m
        slack = worst  # n_p' x - b_p < 0
        mult[n_act] = 0.0
        # step 2: move towards satisfying constraint p, dropping constraints whose multiplier hits 0
        while True:
            if iterations >= max_iter:
                return MAX_ITER, iterations, n_act
            iterations += 1
            total = 0.0
            for j in range(n):
                acc = 0.0
                for i in range(n):
                    acc += J[i, j] * A[row, i]
                d[j] = sign * acc
                total += d[j] * d[j]
            zz = 0.0
            for j in range(n_act, n):
                zz += d[j] * d[j]
            for i in range(n):
                acc = 0.0
                for j in range(n_act, n):
                    acc += J[i, j] * d[j]
                z[i] = acc
            for i in range(n_act - 1, -1, -1):
                acc = d[i]
                for k in range(i + 1, n_act):
                    acc -= R[i, k] * r[k]
                r[i] = acc / R[i, i]
            t_partial, k_drop = math.inf, -1
            for j in range(n_act):
                if r[j] > 0.0:
                    ratio = mult[j] / r[j]
                    if ratio < t_partial:
                        t_partial, k_drop = ratio, j
            t_full = -slack / zz if zz > DEPENDENT * total else math.inf
            if t_full == math.inf and t_partial == math.inf:
                return INFEASIBLE, iterations, n_act
            t = min(t_full, t_partial)
            if t_full < math.inf:
                for i in range(n):
                    x[i] += t * z[i]
                slack += t * zz
            for j in range(n_act):
                mult[j] -= t * r[j]
            mult[n_act] += t
            if t_full <= t_partial:
                # add p: rotate d (and J's columns) so that d is zero below position n_act
                for j in range(n - 1, n_act, -1):
                    a, b = d[j - 1], d[j]
                    if b != 0.0:
                        h = math.hypot(a, b)
                        c, s = a / h, b / h
                        d[j - 1], d[j] = h, 0.0
                        _rotate_columns(J, j - 1, j, c, s)
                for i in range(n_act + 1):
                    R[i, n_act] = d[i]
                active[n_act] = p
                n_act += 1
                break
            # drop constraint k_drop: delete its column of R, restore the triangle by rotations
            for col in range(k_drop, n_act - 1):
                for i in range(col + 2):
                    R[i, col] = R[i, col + 1]
            for col in range(k_drop, n_act - 1):
                a, b = R[col, col], R[col + 1, col]
                h = math.hypot(a, b)
                if h == 0.0:
                    continue
                c, s = a / h, b / h
                for k in range(col, n_act - 1):
                    ra, rb = R[col, k], R[col + 1, k]
                    R[col, k] = c * ra + s * rb
                    R[col + 1, k] = c * rb - s * ra
                _rotate_columns(J, col, col + 1, c, s)
            for j in range(k_drop, n_act):
                active[j] = active[j + 1]
                mult[j] = mult[j + 1]
            n_act -= 1


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve_range(i0, i1, kinds, J0s, As, ok, q, lo, hi, x, status, iterations, active_sets, n_active, warm, tol,
                 max_iter):
    n = q.shape[1]
    J = np.empty((n, n))
    R = np.empty((n, n))
    d = np.empty(n)
    z = np.empty(n)
    r = np.empty(n)
    mult = np.empty(n + 1)
    for k in range(i0, i1):
        kind = kinds[k]
        if not ok[kind]:
            status[k], iterations[k], n_active[k] = NOT_CONVEX, 0, 0
            x[k].fill(np.nan)
            continue
        st, it, n_act = gi_solve(J0s[kind], As[kind], q[k], lo[k], hi[k], x[k], J, R, d, z, r, mult, active_sets[k],
                                 n_active[k] if warm else 0, tol, max_iter)
        status[k], iterations[k] = st, it
        n_active[k] = n_act if st == SOLVED else 0
        if st != SOLVED:
            x[k].fill(np.nan)


def run_chunks(kernel, n_items: int, *args, min_items: int = PARALLEL_MIN) -> None:
    """``kernel(i0, i1, *args)`` over ``[0, n_items)``: in one call below ``min_items`` items,
    else in one chunk per thread on ``numba.get_num_threads()`` threads (the kernels release the
    GIL; ``numba.set_num_threads`` limits them as it limits the env's kernels)."""
    n_threads = numba.get_num_threads()
    if n_items < min_items or n_threads < 2:
        kernel(0, n_items, *args)
        return
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=numba.config.NUMBA_NUM_THREADS, thread_name_prefix="batched-qp")
    bounds = [n_items * c // n_threads for c in range(n_threads + 1)]
    futures = [_POOL.submit(kernel, bounds[c], bounds[c + 1], *args) for c in range(1, n_threads)]
    kernel(bounds[0], bounds[1], *args)
    for f in futures:
        f.result()


_POOL: ThreadPoolExecutor | None = None


# ----------------------------------------------------------------------------- compile notice
_announced: set[str] = set()


class _CompileNotice(event.Listener):
    """Says once on stderr that numba is compiling (not when it loads the cache)."""

    def __init__(self, what: str):
        self.what = what

    def on_start(self, ev):
        if self.what not in _announced:
            _announced.add(self.what)
            print(f"[mg-envs] numba is compiling the {self.what} (once; cached for later runs)",
                  file=sys.stderr, flush=True)

    def on_end(self, ev):
        pass


def compile_notice(what: str):
    """A context manager that prints one line on stderr if numba compiles inside it."""
    return event.install_listener("numba:compile", _CompileNotice(what))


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
    (on every core from :data:`PARALLEL_MIN` problems on).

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
            run_chunks(_solve_range, n_qp, kinds, self._J0, self._A, self._ok, arrays["q"], arrays["l"], arrays["u"],
                       x, status, iterations, self._active, self._n_active, warm, self.tol, self.max_iter)
        return BatchSolution(x, status, iterations, self._n_active.copy())

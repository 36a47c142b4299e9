"""The compiled dual active-set (Goldfarb-Idnani) solve of one small dense QP, and of a range of them.

The algorithm of :mod:`baselines.batched_qp` (whose docstring explains the method and the problem
form): :func:`gi_solve` solves one problem from its factored Hessian ``J0 = L^-T``; ``solve_range``
solves problems ``i0:i1`` of a batch, each with its kind's ``J0`` and ``A``. The status codes and
tolerances below are shared with the Python face and with :mod:`baselines.batched_dmpc_kernel`,
which calls :func:`gi_solve` inside its own kernel.
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: Bounds at or beyond this magnitude are absent (no constraint on that side).
INF_BOUND = 1e20
SOLVED, INFEASIBLE, MAX_ITER, NON_FINITE, NOT_CONVEX = range(5)
#: ``status`` codes by index, in the words :class:`baselines.qp.QpResult` uses where they overlap.
STATUS_NAMES = ("solved", "infeasible", "maximum iterations reached", "non-finite problem data",
                "hessian not positive definite")
#: Linear dependence test of a new constraint on the active ones: ``|J2' n|^2 <= DEPENDENT * |J' n|^2``.
DEPENDENT = 1e-14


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
def solve_range(i0, i1, kinds, J0s, As, ok, q, lo, hi, x, status, iterations, active_sets, n_active, warm, tol,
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

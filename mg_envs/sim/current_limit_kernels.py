"""numba kernel of the RK4 with the current limiter (:mod:`mg_envs.sim.current_limit`).

The RK4 of :func:`mg_envs.sim.kernels.rk4_kernel_rows` (state (n_rows, n_inv), g and b
(n_rows, n_inv, n_inv)) with the inverters' powers evaluated under the saturating current limiter
at every stage; the droop laws are the same compiled functions. Kept apart from the unlimited
kernels, which stay bit for bit as they were: this one runs only with ``current_limit`` on.
"""

import numba
import numpy as np

from mg_envs.sim.kernels import HELPER, domega_dt, dv_dt


@HELPER
def _limited_row_powers(x, g, b, i_max, e, cur, fixed, lim, idx, mat, rhs, p, q, i_mag):
    """P, Q and |I| of one row with the current limit (:func:`mg_envs.sim.current_limit.limited_currents`)."""
    n = x.shape[1]
    for i in range(n):
        e[i] = x[3, i] * x[0, i] + 1j * (x[3, i] * x[1, i])
        lim[i] = False
    for i in range(n):
        acc = 0j
        for j in range(n):
            acc += (g[i, j] + 1j * b[i, j]) * e[j]
        cur[i] = acc
    for _ in range(n):
        new = False
        for i in range(n):
            a = abs(cur[i])
            if not lim[i] and a > i_max[i]:
                fixed[i] = cur[i] * (i_max[i] / a)
                lim[i] = True
                new = True
        if not new:
            break
        m = 0
        for i in range(n):
            if lim[i]:
                idx[m] = i
                m += 1
        # Y_CC E_C = I_C - Y_CF E_F, by Gaussian elimination with partial pivoting
        for a in range(m):
            ia = idx[a]
            acc = fixed[ia]
            for j in range(n):
                if not lim[j]:
                    acc -= (g[ia, j] + 1j * b[ia, j]) * e[j]
            rhs[a] = acc
            for c in range(m):
                mat[a, c] = g[ia, idx[c]] + 1j * b[ia, idx[c]]
        for c in range(m):
            piv = c
            for a in range(c + 1, m):
                if abs(mat[a, c]) > abs(mat[piv, c]):
                    piv = a
            if piv != c:
                for k in range(m):
                    t = mat[c, k]
                    mat[c, k] = mat[piv, k]
                    mat[piv, k] = t
                t = rhs[c]
                rhs[c] = rhs[piv]
                rhs[piv] = t
            for a in range(c + 1, m):
                f = mat[a, c] / mat[c, c]
                for k in range(c, m):
                    mat[a, k] -= f * mat[c, k]
                rhs[a] -= f * rhs[c]
        for c in range(m - 1, -1, -1):
            acc = rhs[c]
            for k in range(c + 1, m):
                acc -= mat[c, k] * rhs[k]
            rhs[c] = acc / mat[c, c]
        for a in range(m):
            e[idx[a]] = rhs[a]
        for i in range(n):
            if lim[i]:
                cur[i] = fixed[i]
            else:
                acc = 0j
                for j in range(n):
                    acc += (g[i, j] + 1j * b[i, j]) * e[j]
                cur[i] = acc
    for i in range(n):
        s = e[i] * np.conj(cur[i])
        p[i] = s.real
        q[i] = s.imag
        i_mag[i] = abs(cur[i])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def rk4_kernel_rows_limited(zr, zi, om, v, u, g, b, par, i_max, dt, n_sub, phasor, p_out, q_out, i_out):
    """In-place RK4 of every row with the current limit ``i_max`` (n_inv,); the end powers into
    ``p_out``, ``q_out`` and the end current magnitudes into ``i_out`` (n_rows, n_inv)."""
    p_ref, q_ref, m, nq, v_ref, tau = par[0], par[1], par[2], par[3], par[4], par[5]
    nb, n = v.shape
    h = dt / n_sub
    sixth = h / 6.0
    x = np.empty((4, n))
    k = np.empty((4, 4, n))
    e = np.empty(n, dtype=np.complex128)
    cur = np.empty(n, dtype=np.complex128)
    fixed = np.empty(n, dtype=np.complex128)
    lim = np.empty(n, dtype=np.bool_)
    idx = np.empty(n, dtype=np.int64)
    mat = np.empty((n, n), dtype=np.complex128)
    rhs = np.empty(n, dtype=np.complex128)
    p = np.empty(n)
    q = np.empty(n)
    i_mag = np.empty(n)
    for r in range(nb):
        for _ in range(n_sub):
            for s in range(4):
                c = 0.0 if s == 0 else (h if s == 3 else 0.5 * h)
                for i in range(n):
                    if s == 0:
                        x[0, i] = zr[r, i]
                        x[1, i] = zi[r, i]
                        x[2, i] = om[r, i]
                        x[3, i] = v[r, i]
                    else:
                        x[0, i] = zr[r, i] + c * k[s - 1, 0, i]
                        x[1, i] = zi[r, i] + c * k[s - 1, 1, i]
                        x[2, i] = om[r, i] + c * k[s - 1, 2, i]
                        x[3, i] = v[r, i] + c * k[s - 1, 3, i]
                _limited_row_powers(x, g[r], b[r], i_max, e, cur, fixed, lim, idx, mat, rhs, p, q, i_mag)
                for i in range(n):
                    k[s, 3, i] = dv_dt(x[3, i], v_ref[i], u[r, i], nq[i], q[i], q_ref[i], tau[i])
                    if phasor:
                        k[s, 0, i] = -x[2, i] * x[1, i]
                        k[s, 1, i] = x[2, i] * x[0, i]
                        k[s, 2, i] = domega_dt(x[2, i], m[i], p[i], p_ref[i], tau[i])
                    else:
                        k[s, 0, i] = 0.0
                        k[s, 1, i] = 0.0
                        k[s, 2, i] = 0.0
            for i in range(n):
                zr[r, i] = zr[r, i] + sixth * (k[0, 0, i] + 2.0 * k[1, 0, i] + 2.0 * k[2, 0, i] + k[3, 0, i])
                zi[r, i] = zi[r, i] + sixth * (k[0, 1, i] + 2.0 * k[1, 1, i] + 2.0 * k[2, 1, i] + k[3, 1, i])
                om[r, i] = om[r, i] + sixth * (k[0, 2, i] + 2.0 * k[1, 2, i] + 2.0 * k[2, 2, i] + k[3, 2, i])
                v[r, i] = v[r, i] + sixth * (k[0, 3, i] + 2.0 * k[1, 3, i] + 2.0 * k[2, 3, i] + k[3, 3, i])
        for i in range(n):
            norm = np.sqrt(zr[r, i] * zr[r, i] + zi[r, i] * zi[r, i])
            zr[r, i] = zr[r, i] / norm
            zi[r, i] = zi[r, i] / norm
            x[0, i] = zr[r, i]
            x[1, i] = zi[r, i]
            x[3, i] = v[r, i]
        _limited_row_powers(x, g[r], b[r], i_max, e, cur, fixed, lim, idx, mat, rhs, p, q, i_mag)
        for i in range(n):
            p_out[r, i] = p[i]
            q_out[r, i] = q[i]
            i_out[r, i] = i_mag[i]

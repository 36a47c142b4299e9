"""numba kernels of :func:`mg_envs.physics.rk4_step_numpy` (the same arithmetic, in loops).

Kept apart so that ``import mg_envs`` stays light: numba compiles these on first use and caches
the machine code next to the module. The parallel kernel splits the rows into one chunk per
thread; every row sees exactly the serial arithmetic, so both give bit-identical results.
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def _powers(zr, zi, vv, g, b, n, er, ei, p, q):
    for i in range(n):
        er[i] = vv[i] * zr[i]
        ei[i] = vv[i] * zi[i]
    for i in range(n):
        ir = 0.0
        ii = 0.0
        for j in range(n):
            ir += g[i, j] * er[j] - b[i, j] * ei[j]
            ii += g[i, j] * ei[j] + b[i, j] * er[j]
        p[i] = er[i] * ir + ei[i] * ii
        q[i] = ei[i] * ir - er[i] * ii


@numba.njit(cache=True, nogil=True)
def _rows(r0, r1, zr, zi, omega, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, dt, n_sub, phasor,
          p_out, q_out):
    n = v.shape[1]
    h = dt / n_sub
    w = h / 6.0
    x = np.empty((4, n))
    k = np.empty((4, 4, n))  # stage, state component, inverter
    er = np.empty(n)
    ei = np.empty(n)
    p = np.empty(n)
    q = np.empty(n)
    for r in range(r0, r1):
        gr = g[r]
        br = b[r]
        for _ in range(n_sub):
            for s in range(4):
                c = 0.0 if s == 0 else (h if s == 3 else 0.5 * h)
                for i in range(n):
                    if s == 0:
                        x[0, i] = zr[r, i]
                        x[1, i] = zi[r, i]
                        x[2, i] = omega[r, i]
                        x[3, i] = v[r, i]
                    else:
                        x[0, i] = zr[r, i] + c * k[s - 1, 0, i]
                        x[1, i] = zi[r, i] + c * k[s - 1, 1, i]
                        x[2, i] = omega[r, i] + c * k[s - 1, 2, i]
                        x[3, i] = v[r, i] + c * k[s - 1, 3, i]
                _powers(x[0], x[1], x[3], gr, br, n, er, ei, p, q)
                for i in range(n):
                    k[s, 3, i] = (-x[3, i] + v_ref[i] + u[r, i] - nq[i] * (q[i] - q_ref[i])) / tau[i]
                    if phasor:
                        k[s, 0, i] = -x[2, i] * x[1, i]
                        k[s, 1, i] = x[2, i] * x[0, i]
                        k[s, 2, i] = (-x[2, i] - m[i] * (p[i] - p_ref[i])) / tau[i]
                    else:
                        k[s, 0, i] = 0.0
                        k[s, 1, i] = 0.0
                        k[s, 2, i] = 0.0
            for i in range(n):
                zr[r, i] = zr[r, i] + w * (k[0, 0, i] + 2.0 * k[1, 0, i] + 2.0 * k[2, 0, i] + k[3, 0, i])
                zi[r, i] = zi[r, i] + w * (k[0, 1, i] + 2.0 * k[1, 1, i] + 2.0 * k[2, 1, i] + k[3, 1, i])
                omega[r, i] = omega[r, i] + w * (k[0, 2, i] + 2.0 * k[1, 2, i] + 2.0 * k[2, 2, i] + k[3, 2, i])
                v[r, i] = v[r, i] + w * (k[0, 3, i] + 2.0 * k[1, 3, i] + 2.0 * k[2, 3, i] + k[3, 3, i])
        for i in range(n):
            norm = np.sqrt(zr[r, i] * zr[r, i] + zi[r, i] * zi[r, i])
            zr[r, i] = zr[r, i] / norm
            zi[r, i] = zi[r, i] / norm
            x[0, i] = zr[r, i]
            x[1, i] = zi[r, i]
            x[3, i] = v[r, i]
        _powers(x[0], x[1], x[3], gr, br, n, er, ei, p, q)
        for i in range(n):
            p_out[r, i] = p[i]
            q_out[r, i] = q[i]


@numba.njit(cache=True, nogil=True)
def rk4_kernel(zr, zi, omega, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, dt, n_sub, phasor,
               p_out, q_out):
    """In-place RK4 over every row of (zr, zi, omega, v); end-of-step powers into p_out, q_out."""
    _rows(0, v.shape[0], zr, zi, omega, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, dt, n_sub,
          phasor, p_out, q_out)


@numba.njit(cache=False, nogil=True, parallel=True)  # parallel kernels cannot be cached
def rk4_kernel_parallel(zr, zi, omega, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, dt, n_sub,
                        phasor, p_out, q_out):
    """:func:`rk4_kernel` with the rows split in one chunk per thread."""
    nb = v.shape[0]
    n_chunks = numba.get_num_threads()
    for c in numba.prange(n_chunks):
        r0 = nb * c // n_chunks
        r1 = nb * (c + 1) // n_chunks
        _rows(r0, r1, zr, zi, omega, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, dt, n_sub,
              phasor, p_out, q_out)

"""numba kernels of the droop RK4 on a factored sparse network (:mod:`mg_envs.grids.sparse_network`).

The same RK4 as :func:`mg_envs.sim.physics.rk4_step_numpy` (classical four stages per substep, the
unit phasor renormalised at the end of the interval, P and Q at the end); only the inverter
currents come from two sparse products and two sparse triangular solves instead of a dense
Kron-reduced matrix, so one evaluation costs O(nnz) instead of O(n_inv^2).

The kernels take the env's arrays in its layout, state (n_envs, n_inv), plus ``rows``: the rows
that share the network. Those rows are copied to local buffers with rows innermost, (n, w), so
that every sparse loop runs over w rows with unit stride (SIMD over environments); chunks of
rows go to threads in the parallel kernel. Each row's arithmetic does not depend on the chunk
it is in, so serial and parallel results are bit-identical.

Compile time: numba compiles a kernel together with everything it calls, so the network's
products are written once, inside the RK4 kernel, which also evaluates a state (the reset, the
stiffness estimate); the one helper, :func:`_spmv`, is compiled once (one signature) and marked
for LLVM to inline (:data:`mg_envs.sim.kernels.HELPER`). Each variant of the kernel (chunk width,
serial or parallel) is a closure of its own, compiled and cached on its first call
(:func:`_rk4_kernel`), so a run compiles only what it uses: a single env the serial kernel of
width 1.
"""

import numba
import numpy as np
from numba import types as nt

from mg_envs.sim.kernels import HELPER, domega_dt, domega_u_dt, dv_dt

#: At most this many rows share one chunk of local buffers.
CHUNK = 32
#: Chunk widths compiled with a literal width (LLVM unrolls their row loops): one row runs at
#: 31 ns per inverter and evaluation against 120 ns with a run-time width of 1, two rows 25 ns
#: against 42, four 21 against 28; from 8 rows on a run-time width vectorises well (13 ns at 32).
LITERAL_WIDTHS = (4, 2, 1)


_I1, _F1, _I2, _F2 = nt.int64[::1], nt.float64[::1], nt.int64[:, ::1], nt.float64[:, ::1]


@HELPER(nt.void(_I1, _F1, _I2, nt.int64, nt.int64, _F2, _F2, _F2, _F2, nt.int64, nt.int64))
def _spmv(ints, vals, meta, blk, n_out, xr, xi, outr, outi, w, sign):
    """out (+)= sign * M x for the CSR block ``blk``; out is overwritten when sign is 0."""
    po, io, ro, im = meta[blk, 0], meta[blk, 1], meta[blk, 2], meta[blk, 3]
    for i in range(n_out):
        if sign == 0:
            for r in range(w):
                outr[i, r] = 0.0
                outi[i, r] = 0.0
        for k in range(ints[po + i], ints[po + i + 1]):
            j = ints[io + k]
            a = vals[ro + k]
            b = vals[im + k]
            if sign < 0:
                a = -a
                b = -b
            for r in range(w):
                outr[i, r] += a * xr[j, r] - b * xi[j, r]
                outi[i, r] += a * xi[j, r] + b * xr[j, r]


def _rk4_kernel(width: int, parallel: bool):
    """The sparse RK4 kernel in chunks of ``width`` rows, ``width`` a compile-time constant
    (1, 2 or 4: LLVM unrolls the row loops; the number of rows must be a multiple of it), or
    of ``chunk`` rows, a run-time width, when ``width`` is 0 (the last chunk may be narrower);
    ``parallel``: the chunks are shared among threads.

    The returned kernel ``(zr, zi, om, v, u, rows, ints, vals, meta, m, par, dt, n_sub, phasor,
    p_out, q_out, rates, chunk)`` advances, in place, ``rows`` of the state (n_envs, n_inv) by
    ``dt`` with ``n_sub`` RK4 substeps on the network (``ints``, ``vals``, ``meta``, ``m``
    internal buses); P and Q at the end go to ``p_out``, ``q_out``; ``par`` (6, n_inv) as
    :func:`mg_envs.sim.physics.pack_params`. With ``n_sub = 0`` it only evaluates (:func:`evaluate`):
    P and Q of the state as it is, and ``rates`` (3, n_envs, n_inv) receives the droop
    right-hand side there, d(theta)/dt, d(omega)/dt, dV/dt (the first RK4 stage); ``rates`` is
    not read otherwise (an empty (3, 0, 0) array will do). ``uw``: None (the voltage task) or the
    frequency inputs u_omega (n_envs, n_inv) (rad/s) of the voltage-and-frequency task; numba
    compiles one specialisation per type and prunes the other's branches, so the voltage task's
    arithmetic is unchanged and the V+f specialisation compiles only when that task steps.

    Each variant is a closure that numba compiles (and caches) on its first call. The network's
    products and solves are written once, at one place in the loop of evaluations, and compiled
    into the one function that runs them (a parallel kernel that called the serial one would
    compile the serial code twice more, in numba's parallel function and around it, and ran
    slower).
    """
    variant = (width, parallel)  # both in the closure: numba's cache keys on the closure's values

    @numba.njit(cache=True, nogil=True, parallel=parallel, error_model="numpy")
    def kernel(zr, zi, om, v, u, rows, ints, vals, meta, m, par, dt, n_sub, phasor, p_out, q_out, rates, chunk,
               uw=None):
        fixed = variant[0]
        step = fixed if fixed else chunk
        h = dt / n_sub
        sixth = h / 6.0
        p_ref, q_ref, mp, nq, v_ref, tau = par[0], par[1], par[2], par[3], par[4], par[5]
        nr, n = rows.shape[0], v.shape[1]
        # the CSR blocks of the network (sparse_network.BLOCKS) and 1 / diag(U)
        lpo, lio, lro, lim = meta[2, 0], meta[2, 1], meta[2, 2], meta[2, 3]
        upo, uio, uro, uim = meta[3, 0], meta[3, 1], meta[3, 2], meta[3, 3]
        dr, di = meta[5, 0], meta[5, 1]
        for chunk_index in numba.prange((nr + step - 1) // step):
            c0 = chunk_index * step
            w = fixed if fixed else min(nr, c0 + step) - c0
            s0 = np.empty((4, n, w))
            x = np.empty((4, n, w))
            k = np.empty((4, 4, n, w))
            er = np.empty((n, w))
            ei = np.empty((n, w))
            ir = np.empty((n, w))
            ii = np.empty((n, w))
            cr = np.empty((m, w))
            ci = np.empty((m, w))
            p = np.empty((n, w))
            q = np.empty((n, w))
            uu = np.empty((n, w))
            for r in range(w):
                row = rows[c0 + r]
                for i in range(n):
                    s0[0, i, r] = zr[row, i]
                    s0[1, i, r] = zi[row, i]
                    s0[2, i, r] = om[row, i]
                    s0[3, i, r] = v[row, i]
                    uu[i, r] = u[row, i]
            if uw is not None:  # the voltage-and-frequency task's u_omega (pruned for the voltage task)
                uo = np.empty((n, w))
                for r in range(w):
                    for i in range(n):
                        uo[i, r] = uw[rows[c0 + r], i]
            # every evaluation of the network in one loop: four RK4 stages per substep, then the
            # end of the interval (unit phasor, P and Q there); n_sub = 0: the first stage only
            end = 4 * n_sub
            for e in range(end + 1):
                s = e % 4
                if e == end and n_sub > 0:
                    for i in range(n):
                        for r in range(w):
                            norm = np.sqrt(s0[0, i, r] * s0[0, i, r] + s0[1, i, r] * s0[1, i, r])
                            s0[0, i, r] = s0[0, i, r] / norm
                            s0[1, i, r] = s0[1, i, r] / norm
                c = 0.0 if s == 0 else (h if s == 3 else 0.5 * h)
                for f in range(4):
                    for i in range(n):
                        for r in range(w):
                            x[f, i, r] = s0[f, i, r] if s == 0 else s0[f, i, r] + c * k[s - 1, f, i, r]
                # P and Q (n, w) of x on the factored network
                for i in range(n):
                    for r in range(w):
                        er[i, r] = x[3, i, r] * x[0, i, r]
                        ei[i, r] = x[3, i, r] * x[1, i, r]
                _spmv(ints, vals, meta, 0, n, er, ei, ir, ii, w, 0)          # I = Y_kk E
                if m > 0:
                    _spmv(ints, vals, meta, 1, m, er, ei, cr, ci, w, 0)      # c = P_r Y_lk E
                    for i in range(m):                                       # L y = c (unit diagonal)
                        for t in range(ints[lpo + i], ints[lpo + i + 1]):
                            j = ints[lio + t]
                            a = vals[lro + t]
                            b = vals[lim + t]
                            for r in range(w):
                                cr[i, r] -= a * cr[j, r] - b * ci[j, r]
                                ci[i, r] -= a * ci[j, r] + b * cr[j, r]
                    for i in range(m - 1, -1, -1):                           # U x = y
                        for t in range(ints[upo + i], ints[upo + i + 1]):
                            j = ints[uio + t]
                            a = vals[uro + t]
                            b = vals[uim + t]
                            for r in range(w):
                                cr[i, r] -= a * cr[j, r] - b * ci[j, r]
                                ci[i, r] -= a * ci[j, r] + b * cr[j, r]
                        a = vals[dr + i]
                        b = vals[di + i]
                        for r in range(w):
                            tr = cr[i, r]
                            cr[i, r] = a * tr - b * ci[i, r]
                            ci[i, r] = a * ci[i, r] + b * tr
                    _spmv(ints, vals, meta, 4, n, cr, ci, ir, ii, w, -1)     # I -= (Y_kl P_c) x
                for i in range(n):
                    for r in range(w):
                        p[i, r] = er[i, r] * ir[i, r] + ei[i, r] * ii[i, r]
                        q[i, r] = ei[i, r] * ir[i, r] - er[i, r] * ii[i, r]
                if e == end and n_sub > 0:
                    break
                for i in range(n):
                    for r in range(w):
                        k[s, 3, i, r] = dv_dt(x[3, i, r], v_ref[i], uu[i, r], nq[i], q[i, r], q_ref[i], tau[i])
                        if phasor:
                            k[s, 0, i, r] = -x[2, i, r] * x[1, i, r]
                            k[s, 1, i, r] = x[2, i, r] * x[0, i, r]
                            if uw is None:
                                k[s, 2, i, r] = domega_dt(x[2, i, r], mp[i], p[i, r], p_ref[i], tau[i])
                            else:
                                k[s, 2, i, r] = domega_u_dt(x[2, i, r], mp[i], p[i, r], p_ref[i], tau[i], uo[i, r])
                        else:
                            k[s, 0, i, r] = 0.0
                            k[s, 1, i, r] = 0.0
                            k[s, 2, i, r] = 0.0
                if n_sub == 0:
                    for r in range(w):
                        row = rows[c0 + r]
                        for i in range(n):
                            rates[0, row, i] = x[2, i, r] if phasor else 0.0
                            rates[1, row, i] = k[0, 2, i, r]
                            rates[2, row, i] = k[0, 3, i, r]
                    break
                if s == 3:
                    for f in range(4):
                        for i in range(n):
                            for r in range(w):
                                s0[f, i, r] = s0[f, i, r] + sixth * (k[0, f, i, r] + 2.0 * k[1, f, i, r] + 2.0 * k[2, f, i, r] + k[3, f, i, r])
            for r in range(w):
                row = rows[c0 + r]
                for i in range(n):
                    zr[row, i] = s0[0, i, r]
                    zi[row, i] = s0[1, i, r]
                    om[row, i] = s0[2, i, r]
                    v[row, i] = s0[3, i, r]
                    p_out[row, i] = p[i, r]
                    q_out[row, i] = q[i, r]

    return kernel


#: (width, parallel) -> the kernel of :func:`_rk4_kernel`; each compiles on its first call
KERNELS = {(w, par): _rk4_kernel(w, par) for w in (0, *LITERAL_WIDTHS) for par in (False, True)}
#: the kernels of a run-time chunk width, serial and parallel
rk4_sparse, rk4_sparse_parallel = KERNELS[0, False], KERNELS[0, True]
#: ``rates`` for the kernels when they step (read only when they evaluate)
NO_RATES = np.empty((3, 0, 0))


def step_rows(zr, zi, om, v, u, rows, ints, vals, meta, m, par, dt, n_sub, phasor, p_out, q_out, chunk,
              parallel, uw=None):
    """Advance ``rows`` (int64 (n_rows,)) in chunks of ``chunk`` rows, the chunks shared among
    threads when ``parallel``; the other arguments as the kernels of :func:`_rk4_kernel` take them.

    A chunk of 1, 2 or 4 rows runs the kernel of that literal width; the rows beyond a multiple
    of it run in literal chunks of 2 and 1 (serially: fewer than 4 rows), except in parallel,
    where all rows then run the run-time width. Wider chunks run the run-time width. A row's
    arithmetic is the same in every kernel and chunk, so the split changes no bit. ``uw``: None or
    u_omega (n_envs, n_inv), as the kernels take it.
    """
    n_rows = rows.shape[0]
    if chunk not in LITERAL_WIDTHS or (parallel and n_rows % chunk):
        KERNELS[0, parallel](zr, zi, om, v, u, rows, ints, vals, meta, m, par, dt, n_sub, phasor, p_out, q_out,
                             NO_RATES, chunk, uw)
        return
    start = 0
    for width in LITERAL_WIDTHS:
        full = (n_rows - start) // width * width if width <= chunk else 0
        if full:
            KERNELS[width, parallel](zr, zi, om, v, u, rows[start:start + full], ints, vals, meta, m, par, dt,
                                     n_sub, phasor, p_out, q_out, NO_RATES, width, uw)
            start += full


def evaluate(zr, zi, om, v, u, rows, ints, vals, meta, m, par, phasor, p_out, q_out, rates, uw=None) -> None:
    """P and Q (into ``p_out``, ``q_out``) of ``rows`` of the state (n_envs, n_inv) as it is, on the
    factored network, and the droop right-hand side there into ``rates`` (3, n_envs, n_inv):
    d(theta)/dt, d(omega)/dt, dV/dt (the first stage of the RK4 kernel, run with no substep; the
    reset and the stiffness estimate). The state is not changed. ``uw``: None or u_omega (n_envs, n_inv)."""
    KERNELS[1, False](zr, zi, om, v, u, rows, ints, vals, meta, m, par, 0.0, 0, phasor, p_out, q_out, rates, 1, uw)

"""numba kernels of :func:`mg_envs.sim.physics.rk4_step_numpy` (the same arithmetic, in loops).

Kept apart so that ``import mg_envs`` stays light: numba compiles these on first use and caches
the machine code next to the module.

Layout: the kernels take the state transposed, (n_inv, n_rows), and the admittances as
(n_inv, n_inv, n_rows), so that the innermost loop runs over rows with unit stride and LLVM
vectorises it (SIMD over environments). Rows are processed in blocks of ``BLOCK``; the parallel
kernel hands blocks to threads. Every row sees exactly the same arithmetic in either kernel, so
serial and parallel results are bit-identical.
"""

import logging
from functools import partial

import numba
import numpy as np
from numba.core import event

from mg_envs.sim.droop_law import frequency_input_law, frequency_law, voltage_law
from mg_envs.sim.observation import ALIVE
from mg_envs.sim.reward import quadratic_cost, scaled_reward

#: What a process says, once, when numba compiles a kernel of mg_envs: a warning of the
#: ``mg_envs`` logger, which Python prints on stderr when logging is not configured (silence it
#: with ``logging.getLogger("mg_envs").setLevel(logging.ERROR)``).
COMPILE_NOTICE = ("mg_envs: compiling the numba kernels for this machine, once (a few seconds; later runs "
                  "load them from numba's cache)...")


class _CompileNotice(event.Listener):
    """Logs :data:`COMPILE_NOTICE` at the first compilation of an mg_envs kernel in the process.

    numba fires its ``numba:compile`` event only when it compiles, not when it loads a kernel
    from its cache, so a process with a warm cache says nothing.
    """

    def __init__(self):
        self.said = False

    def on_start(self, ev):
        if not self.said:
            func = getattr(ev.data.get("dispatcher"), "py_func", None)
            if (getattr(func, "__module__", None) or "").startswith("mg_envs."):
                self.said = True
                logging.getLogger("mg_envs").warning(COMPILE_NOTICE)

    def on_end(self, ev):
        pass


event.register("numba:compile", _CompileNotice())

#: The decorator of a function that only other kernels call: compiled without the wrappers that
#: would let Python call it, and marked for LLVM to inline into every caller. numba's own
#: ``inline="always"`` pastes the callee's numba IR into each caller and types the caller again,
#: which made the first call of the sparse kernels cost a minute of compilation; LLVM inlines the
#: compiled callee, so the arithmetic and its rounding are the same either way.
HELPER = partial(numba.njit, cache=True, nogil=True, error_model="numpy", forceinline=True,
                 no_cpython_wrapper=True, no_cfunc_wrapper=True)
_cost = HELPER(quadratic_cost)
_reward = HELPER(scaled_reward)
dv_dt = HELPER(voltage_law)
domega_dt = HELPER(frequency_law)
domega_u_dt = HELPER(frequency_input_law)

BLOCK = 64


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _block(r0, r1, zr, zi, om, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, h, n_sub, phasor,
           p_out, q_out, uw):
    n = v.shape[0]
    w = r1 - r0
    x = np.empty((4, n, w))
    k = np.empty((4, 4, n, w))  # stage, component (zr, zi, omega, v), inverter, row
    er = np.empty((n, w))
    ei = np.empty((n, w))
    ir = np.empty(w)
    ii = np.empty(w)
    p = np.empty((n, w))
    q = np.empty((n, w))
    sixth = h / 6.0
    for _ in range(n_sub):
        for s in range(4):
            if s == 0:
                for i in range(n):
                    for r in range(w):
                        x[0, i, r] = zr[i, r0 + r]
                        x[1, i, r] = zi[i, r0 + r]
                        x[2, i, r] = om[i, r0 + r]
                        x[3, i, r] = v[i, r0 + r]
            else:
                c = h if s == 3 else 0.5 * h
                for i in range(n):
                    for r in range(w):
                        x[0, i, r] = zr[i, r0 + r] + c * k[s - 1, 0, i, r]
                        x[1, i, r] = zi[i, r0 + r] + c * k[s - 1, 1, i, r]
                        x[2, i, r] = om[i, r0 + r] + c * k[s - 1, 2, i, r]
                        x[3, i, r] = v[i, r0 + r] + c * k[s - 1, 3, i, r]
            _powers(x, g, b, r0, w, er, ei, ir, ii, p, q)
            for i in range(n):
                for r in range(w):
                    k[s, 3, i, r] = dv_dt(x[3, i, r], v_ref[i], u[i, r0 + r], nq[i], q[i, r], q_ref[i], tau[i])
            if phasor:
                if uw is None:  # the voltage task (numba prunes the other branch per signature)
                    for i in range(n):
                        for r in range(w):
                            k[s, 0, i, r] = -x[2, i, r] * x[1, i, r]
                            k[s, 1, i, r] = x[2, i, r] * x[0, i, r]
                            k[s, 2, i, r] = domega_dt(x[2, i, r], m[i], p[i, r], p_ref[i], tau[i])
                else:  # the voltage-and-frequency task: u_omega in the frequency droop
                    for i in range(n):
                        for r in range(w):
                            k[s, 0, i, r] = -x[2, i, r] * x[1, i, r]
                            k[s, 1, i, r] = x[2, i, r] * x[0, i, r]
                            k[s, 2, i, r] = domega_u_dt(x[2, i, r], m[i], p[i, r], p_ref[i], tau[i], uw[i, r0 + r])
            else:
                for i in range(n):
                    for r in range(w):
                        k[s, 0, i, r] = 0.0
                        k[s, 1, i, r] = 0.0
                        k[s, 2, i, r] = 0.0
        for i in range(n):
            for r in range(w):
                zr[i, r0 + r] = zr[i, r0 + r] + sixth * (k[0, 0, i, r] + 2.0 * k[1, 0, i, r] + 2.0 * k[2, 0, i, r] + k[3, 0, i, r])
                zi[i, r0 + r] = zi[i, r0 + r] + sixth * (k[0, 1, i, r] + 2.0 * k[1, 1, i, r] + 2.0 * k[2, 1, i, r] + k[3, 1, i, r])
                om[i, r0 + r] = om[i, r0 + r] + sixth * (k[0, 2, i, r] + 2.0 * k[1, 2, i, r] + 2.0 * k[2, 2, i, r] + k[3, 2, i, r])
                v[i, r0 + r] = v[i, r0 + r] + sixth * (k[0, 3, i, r] + 2.0 * k[1, 3, i, r] + 2.0 * k[2, 3, i, r] + k[3, 3, i, r])
    for i in range(n):
        for r in range(w):
            norm = np.sqrt(zr[i, r0 + r] * zr[i, r0 + r] + zi[i, r0 + r] * zi[i, r0 + r])
            zr[i, r0 + r] = zr[i, r0 + r] / norm
            zi[i, r0 + r] = zi[i, r0 + r] / norm
            x[0, i, r] = zr[i, r0 + r]
            x[1, i, r] = zi[i, r0 + r]
            x[3, i, r] = v[i, r0 + r]
    _powers(x, g, b, r0, w, er, ei, ir, ii, p, q)
    for i in range(n):
        for r in range(w):
            p_out[i, r0 + r] = p[i, r]
            q_out[i, r0 + r] = q[i, r]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _powers(x, g, b, r0, w, er, ei, ir, ii, p, q):
    n = x.shape[1]
    for i in range(n):
        for r in range(w):
            er[i, r] = x[3, i, r] * x[0, i, r]
            ei[i, r] = x[3, i, r] * x[1, i, r]
    for i in range(n):
        for r in range(w):
            ir[r] = 0.0
            ii[r] = 0.0
        for j in range(n):
            for r in range(w):
                gij = g[i, j, r0 + r]
                bij = b[i, j, r0 + r]
                ir[r] += gij * er[j, r] - bij * ei[j, r]
                ii[r] += gij * ei[j, r] + bij * er[j, r]
        for r in range(w):
            p[i, r] = er[i, r] * ir[r] + ei[i, r] * ii[r]
            q[i, r] = ei[i, r] * ir[r] - er[i, r] * ii[r]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def rk4_kernel_blocks(zr, zi, om, v, u, g, b, par, dt, n_sub, phasor, p_out, q_out, uw=None):
    """In-place RK4 on transposed arrays: state (n_inv, n_rows), g and b (n_inv, n_inv, n_rows).

    ``uw``: None (the voltage task) or the frequency inputs u_omega (n_inv, n_rows) (rad/s) of the
    voltage-and-frequency task. numba compiles one specialisation per type of ``uw`` and prunes
    the branch of the other, so the voltage task runs exactly the arithmetic it always ran and
    the second specialisation is compiled only when the V+f task first steps.

    ``par`` (6, n_inv) packs p_ref, q_ref, m, n, v_ref, tau (one argument instead of six: numba's
    dispatch costs per argument).
    """
    p_ref, q_ref, m, nq, v_ref, tau = par[0], par[1], par[2], par[3], par[4], par[5]
    nb = v.shape[1]
    h = dt / n_sub
    for r0 in range(0, nb, BLOCK):
        _block(r0, min(nb, r0 + BLOCK), zr, zi, om, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, h,
               n_sub, phasor, p_out, q_out, uw)


@numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def rk4_kernel_blocks_parallel(zr, zi, om, v, u, g, b, par, dt, n_sub, phasor, p_out, q_out, uw=None):
    """:func:`rk4_kernel_blocks` with the blocks of rows shared among threads."""
    p_ref, q_ref, m, nq, v_ref, tau = par[0], par[1], par[2], par[3], par[4], par[5]
    nb = v.shape[1]
    h = dt / n_sub
    n_blocks = (nb + BLOCK - 1) // BLOCK
    for blk in numba.prange(n_blocks):
        r0 = blk * BLOCK
        _block(r0, min(nb, r0 + BLOCK), zr, zi, om, v, u, g, b, p_ref, q_ref, m, nq, v_ref, tau, h,
               n_sub, phasor, p_out, q_out, uw)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def rk4_kernel_rows(zr, zi, om, v, u, g, b, par, dt, n_sub, phasor, p_out, q_out, uw=None):
    """The same RK4 on the API layout, state (n_rows, n_inv), g and b (n_rows, n_inv, n_inv).

    Used for small batches (no transposes); the arithmetic, operation by operation, is that of
    :func:`_block`, so the result is bit-identical to :func:`rk4_kernel_blocks`. ``uw``: None or
    u_omega (n_rows, n_inv), as in :func:`rk4_kernel_blocks`.
    """
    p_ref, q_ref, m, nq, v_ref, tau = par[0], par[1], par[2], par[3], par[4], par[5]
    nb, n = v.shape
    h = dt / n_sub
    sixth = h / 6.0
    x = np.empty((4, n))
    k = np.empty((4, 4, n))
    er = np.empty(n)
    ei = np.empty(n)
    p = np.empty(n)
    q = np.empty(n)
    for r in range(nb):
        for _ in range(n_sub):
            for s in range(4):
                if s == 0:
                    for i in range(n):
                        x[0, i] = zr[r, i]
                        x[1, i] = zi[r, i]
                        x[2, i] = om[r, i]
                        x[3, i] = v[r, i]
                else:
                    c = h if s == 3 else 0.5 * h
                    for i in range(n):
                        x[0, i] = zr[r, i] + c * k[s - 1, 0, i]
                        x[1, i] = zi[r, i] + c * k[s - 1, 1, i]
                        x[2, i] = om[r, i] + c * k[s - 1, 2, i]
                        x[3, i] = v[r, i] + c * k[s - 1, 3, i]
                _row_powers(x, g[r], b[r], er, ei, p, q)
                for i in range(n):
                    k[s, 3, i] = dv_dt(x[3, i], v_ref[i], u[r, i], nq[i], q[i], q_ref[i], tau[i])
                    if phasor:
                        k[s, 0, i] = -x[2, i] * x[1, i]
                        k[s, 1, i] = x[2, i] * x[0, i]
                        if uw is None:  # the voltage task (numba prunes the other branch per signature)
                            k[s, 2, i] = domega_dt(x[2, i], m[i], p[i], p_ref[i], tau[i])
                        else:  # the voltage-and-frequency task
                            k[s, 2, i] = domega_u_dt(x[2, i], m[i], p[i], p_ref[i], tau[i], uw[r, i])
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
        _row_powers(x, g[r], b[r], er, ei, p, q)
        for i in range(n):
            p_out[r, i] = p[i]
            q_out[r, i] = q[i]


@HELPER
def _row_powers(x, g, b, er, ei, p, q):
    n = x.shape[1]
    for i in range(n):
        er[i] = x[3, i] * x[0, i]
        ei[i] = x[3, i] * x[1, i]
    for i in range(n):
        ir = 0.0
        ii = 0.0
        for j in range(n):
            ir += g[i, j] * er[j] - b[i, j] * ei[j]
            ii += g[i, j] * ei[j] + b[i, j] * er[j]
        p[i] = er[i] * ir + ei[i] * ii
        q[i] = ei[i] * ir - er[i] * ii


@numba.njit(cache=True, nogil=True, error_model="numpy")
def post_step(v, p, q, om, u, u_prev, adj, nbr, deg, nq, v_ref, u_max, consts, band_lo, band_hi,
              obs, rew, lv_out, bad):
    """Everything after the integration, for every row, in one call. Its numpy twins are
    ``MicrogridCore.observations_numpy``, ``mg_envs.sim.reward.reward`` and
    ``MicrogridCore.failures`` (tests/test_post_step.py compares them).

    The communication graph is the adjacency ``adj`` (n_rows, n_inv, n_inv), or, when the last
    axis of ``nbr`` is not empty, the neighbour lists ``nbr`` int64 (n_rows, n_inv, max_degree),
    padded with -1, in increasing order (``adj`` is then not read): O(edges) instead of
    O(n_inv^2) per row, for the sparse network. The list sums skip only zero terms, so their
    finite results equal the adjacency's. One kernel for both, so that it compiles once.

    Writes ``obs`` (n_rows, n_inv, OBS_DIM) float32 (fields of :mod:`mg_envs.sim.observation`: the
    nine base fields, non-finite values set to 0 / +-clip, then clipped; ``alive`` = 1, a tripped
    inverter being observed only through :mod:`mg_envs.sim.fault_channel`), ``rew`` (n_rows,
    n_inv) (non-finite -> -1e6), ``lv_out`` = (L V)_i and ``bad`` per row: 0 fine, 1 non-finite state, 2 voltage outside
    [band_lo, band_hi] x V_ref. ``consts`` packs p_scale, q_scale, omega_scale, degree_scale,
    clip, Q, R, S, delta_u (1.0 or 0.0), band_frac, band_penalty, cost_scale.
    """
    nb, n = v.shape
    dmax = nbr.shape[2]
    sum_v = np.empty((nb, n))
    sum_nq = np.empty((nb, n))
    for r in range(nb):
        for i in range(n):
            nbr_v = 0.0
            nbr_nq = 0.0
            if dmax > 0:
                for t in range(dmax):
                    j = nbr[r, i, t]
                    if j < 0:
                        break
                    nbr_v += v[r, j]
                    nbr_nq += nq[j] * q[r, j]
            else:
                for j in range(n):
                    nbr_v += adj[r, i, j] * v[r, j]
                    nbr_nq += adj[r, i, j] * (nq[j] * q[r, j])
            sum_v[r, i] = nbr_v
            sum_nq[r, i] = nbr_nq
    p_scale, q_scale, w_scale, deg_scale, clip = consts[0], consts[1], consts[2], consts[3], consts[4]
    wq, wr, ws, delta_u = consts[5], consts[6], consts[7], consts[8] != 0.0
    band_frac, band_penalty, cost_scale = consts[9], consts[10], consts[11]
    nb, n = v.shape
    for r in range(nb):
        code = 0
        for i in range(n):
            if not (np.isfinite(v[r, i]) and np.isfinite(om[r, i]) and np.isfinite(p[r, i]) and np.isfinite(q[r, i])):
                code = 1
        for i in range(n):
            if code == 0:
                ratio = v[r, i] / v_ref[i]
                if ratio < band_lo[r] or ratio > band_hi[r]:
                    code = 2
            nbr_v = sum_v[r, i]
            nbr_nq = sum_nq[r, i]
            d = deg[r, i]
            vs = 0.05 * v_ref[i]
            v_nbr = nbr_v / d if d > 0 else v[r, i]
            lv = d * v[r, i] - nbr_v
            lv_out[r, i] = lv
            f0 = (v[r, i] - v_ref[i]) / vs
            f1 = p[r, i] / p_scale
            f2 = q[r, i] / q_scale
            f3 = om[r, i] / w_scale
            f4 = u[r, i] / u_max[i]
            f5 = (v_nbr - v_ref[i]) / vs
            f6 = lv / vs
            f7 = (d * (nq[i] * q[r, i]) - nbr_nq) / vs
            f8 = d / deg_scale
            k = 0
            for x in (f0, f1, f2, f3, f4, f5, f6, f7, f8):
                if np.isnan(x):
                    x = 0.0
                elif x > clip:
                    x = clip
                elif x < -clip:
                    x = -clip
                obs[r, i, k] = x
                k += 1
            obs[r, i, ALIVE] = 1.0
            dv = v[r, i] - v_ref[i]
            inp = u[r, i] - u_prev[r, i] if delta_u else u[r, i]
            outside = 1.0 if abs(dv) > band_frac * v_ref[i] else 0.0
            value = _reward(_cost(dv, inp, lv, wq, wr, ws), outside, cost_scale, band_penalty)
            rew[r, i] = value if np.isfinite(value) else -1e6
        bad[r] = code

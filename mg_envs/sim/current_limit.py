"""The grid-forming inverter's current limit: a saturating current limiter in the phasor model.

Every inverter i has a rating S_n,i and a current limit I_max,i = i_max_pu,i S_n,i / V_ref,i (the
rated current times ``i_max_pu``, typically 1.1-1.5). A grid-forming inverter imposes its droop
voltage E_i = V_i e^{j theta_i} through an inner current loop; when the current that voltage
demands, I_i = (Y_red E)_i, exceeds I_max,i, the current reference saturates: the inverter keeps
the direction of the demanded current and limits its magnitude, I_i = I_max,i I_i / |I_i|, and
behaves as a current source while it is limited. Its terminal voltage then follows from the
network: with C the limited inverters and F the free ones,

    E_C = Y_CC^{-1} (I_C - Y_CF E_F),        I_F = Y_FF E_F + Y_FC E_C.

A free inverter whose current now exceeds its limit joins C (with the direction of its current
then), and the network is solved again, until no free inverter is over its limit: at most n
rounds, and every inverter's current is at most its limit. The droop laws see the power at the
terminal, P_i + j Q_i = E_i conj(I_i) with the solved E_C. This is the quasi-static form of the
current-reference saturation studied for grid-forming inverters (e.g. Qoria et al., "Current
limiting algorithms and transient stability analysis of grid-forming VSCs", IEEE JESTPE 2020;
Fan, Miao et al., "A review of current-limiting control of grid-forming inverters under
symmetrical disturbances", IEEE OJPEL 2022), evaluated at every RK4 stage.

:func:`limited_currents` is the numpy reference (one row at a time); the numba kernel of the RK4
with the limiter is :mod:`mg_envs.sim.current_limit_kernels`; both are used only when the
simulator's ``current_limit`` is on, so that the unlimited arithmetic stays bit for bit as it was.
"""

from __future__ import annotations

import numpy as np


def limited_currents(e: np.ndarray, y: np.ndarray, i_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(terminal voltages E, currents I), complex (n,), of one network under the current limit.

    Args:
        e: complex (n,) droop voltages V_i e^{j theta_i}.
        y: complex (n, n) reduced admittance.
        i_max: (n,) current limits (|S| = |E| |I| units).
    """
    e_out = np.array(e, dtype=complex)
    cur = y @ e_out
    limited = np.zeros(e.shape[0], dtype=bool)
    fixed = np.zeros(e.shape[0], dtype=complex)
    for _ in range(e.shape[0]):
        new = ~limited & (np.abs(cur) > i_max)
        if not new.any():
            break
        fixed[new] = cur[new] * (i_max[new] / np.abs(cur[new]))
        limited |= new
        c, f = np.flatnonzero(limited), np.flatnonzero(~limited)
        e_out[c] = np.linalg.solve(y[np.ix_(c, c)], fixed[c] - y[np.ix_(c, f)] @ e_out[f])
        cur = y @ e_out
        cur[c] = fixed[c]
    return e_out, cur


def limited_powers(zr, zi, v, g, b, i_max):
    """(P, Q, |I|, |E|) (n_envs, n_inv) under the current limit: the numpy twin of
    :func:`mg_envs.sim.physics.bus_powers` with the limiter, row by row."""
    zr, zi, v = (np.broadcast_to(np.asarray(a, dtype=float), np.shape(v)) for a in (zr, zi, v))
    p, q, i_mag, e_mag = (np.empty(np.shape(v)) for _ in range(4))
    for r in range(v.shape[0]):
        e, cur = limited_currents(v[r] * (zr[r] + 1j * zi[r]), g[r] + 1j * b[r], i_max)
        s = e * np.conj(cur)
        p[r], q[r], i_mag[r], e_mag[r] = s.real, s.imag, np.abs(cur), np.abs(e)
    return p, q, i_mag, e_mag


def rk4_step_limited(zr, zi, omega, v, u, g, b, params, i_max, dt_s: float, n_sub: int, phasor: bool,
                     fast: bool):
    """The RK4 step of :func:`mg_envs.sim.physics.rk4_step` with the current limit ``i_max`` (n_inv,).

    Returns the new (zr, zi, omega, v, P, Q, |I|), each (n_envs, n_inv): the numba kernel when
    ``fast``, the numpy reference otherwise.
    """
    from mg_envs.sim.physics import pack_params, rk4_step_numpy

    i_max = np.ascontiguousarray(i_max, dtype=np.float64)
    if not fast:
        def powers(zr_, zi_, v_, g_, b_):
            return limited_powers(zr_, zi_, v_, g_, b_, i_max)[:2]

        zr, zi, omega, v, p, q = rk4_step_numpy(zr, zi, omega, v, u, g, b, params, dt_s, n_sub, phasor, powers)
        return zr, zi, omega, v, p, q, limited_powers(zr, zi, v, g, b, i_max)[2]
    from mg_envs.sim.current_limit_kernels import rk4_kernel_rows_limited

    zr, zi, omega, v = (np.array(a, dtype=np.float64, order="C") for a in (zr, zi, omega, v))
    p, q, i_mag = np.empty_like(v), np.empty_like(v), np.empty_like(v)
    rk4_kernel_rows_limited(zr, zi, omega, v, np.ascontiguousarray(u, dtype=np.float64),
                            np.ascontiguousarray(g, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                            pack_params(params), i_max, float(dt_s), int(n_sub), bool(phasor), p, q, i_mag)
    return zr, zi, omega, v, p, q, i_mag


__all__ = ["limited_currents", "limited_powers", "rk4_step_limited"]

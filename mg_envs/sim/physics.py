"""The droop dynamics, written once: pure numpy, batch-first, plus a numba kernel of the same RK4.

State per environment row b and inverter i: the unit phasor z_i = zr_i + j zi_i = e^{j theta_i}
of the angle theta (rad), the frequency deviation omega (rad/s) and the voltage amplitude v (V). With E_i = v_i e^{j theta_i} and the Kron-reduced admittance
Y_red = G + jB, the inverter injects P_i + jQ_i = E_i conj(sum_j Y_red,ij E_j) and (Schiffer's
droop model with the secondary input u)::

    theta_dot_i = omega_i
    tau_i omega_dot_i = -omega_i - m_i (P_i - P_ref,i)
    tau_i v_dot_i     = -v_i + V_ref,i + u_i - n_i (Q_i - Q_ref,i)

The voltage-and-frequency task adds the frequency input u_omega,i (rad/s) to the frequency droop,
tau_i omega_dot_i = -omega_i - m_i (P_i - P_ref,i) + u_omega,i (``u_omega`` below; None, the
voltage task, computes exactly the arithmetic of the equation without it).

``physics="paper"`` is the paper's voltage-only equation: the same network with every angle held
at zero and no omega state, so Q_i = -v_i sum_j v_j B_ij.

Shapes: ``zr, zi, omega, v, u`` are (n_envs, n_inv); ``g, b`` (real and imaginary part of Y_red)
are (n_envs, n_inv, n_inv); the parameters are (n_inv,).

The numpy functions are the reference; :func:`rk4_step` uses the numba kernel when numba is
installed (the tests compare the two to 1e-9 V).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mg_envs.sim.droop_law import frequency_input_law, frequency_law, voltage_law

PHYSICS = ("phasor", "paper")


class DroopParams(NamedTuple):
    """Per-inverter parameter arrays (n_inv,), float64, in SI units."""

    p_ref_w: np.ndarray
    q_ref_var: np.ndarray
    m_rad_s_per_w: np.ndarray
    n_v_per_var: np.ndarray
    v_ref_v: np.ndarray
    tau_s: np.ndarray


def _matvec(a, x):
    """a times x per row: einsum for numpy batches ((n_envs, n, n) by (n_envs, n)); ``a @ x`` for
    any other array type, e.g. an (n, n) matrix times an (n, 1) CasADi column (the NMPC's model)."""
    if isinstance(x, np.ndarray):
        return np.einsum("bij,bj->bi", a, x)
    return a @ x


def bus_powers(zr, zi, v, g, b):
    """Active and reactive power injected by every inverter (W, var), each (n_envs, n_inv).

    ``zr + j zi`` is the unit phasor e^{j theta} of every inverter, so E = v (zr + j zi).
    Written with elementwise operations and one matrix-vector product, so it also builds a
    CasADi expression when ``v`` is a CasADi (n_inv, 1) column and ``g``, ``b`` are (n_inv, n_inv).
    """
    e_re = v * zr
    e_im = v * zi
    i_re = _matvec(g, e_re) - _matvec(b, e_im)
    i_im = _matvec(g, e_im) + _matvec(b, e_re)
    p = e_re * i_re + e_im * i_im
    q = e_im * i_re - e_re * i_im
    return p, q


def voltage_rate(v, u, q, params: DroopParams):
    """dv/dt (V/s) of the voltage droop law tau v_dot = -v + V_ref + u - n (Q - Q_ref).

    Elementwise, so it works on numpy arrays (n_envs, n_inv) and on CasADi (n_inv, 1) columns.
    """
    return voltage_law(v, params.v_ref_v, u, params.n_v_per_var, q, params.q_ref_var, params.tau_s)


def voltage_only_rate(v, u, g, b, params: DroopParams):
    """dv/dt (V/s) of ``physics="paper"``: every angle held at zero (z = 1), Q_i = -v_i sum_j B_ij v_j.

    What :func:`droop_rhs` computes with ``phasor=False`` from the state z = 1; the NMPC's
    prediction model (numpy batches, or CasADi columns with (n_inv, n_inv) ``g``, ``b``).
    """
    _, q = bus_powers(1.0, 0.0, v, g, b)
    return voltage_rate(v, u, q, params)


def droop_rhs(zr, zi, omega, v, u, g, b, params: DroopParams, phasor: bool = True, powers=None, u_omega=None):
    """Time derivatives (zr_dot, zi_dot, omega_dot, v_dot) of the droop model, plus (P, Q).

    The angle enters through its unit phasor z = e^{j theta}, whose derivative is j omega z; this
    is Schiffer's model in other coordinates and keeps sin/cos out of the integrator. ``powers``
    replaces :func:`bus_powers` (same arguments, returns (P, Q)): the current limiter's
    (:mod:`mg_envs.sim.current_limit`). ``u_omega`` (rad/s, like ``u``) is the V+f task's frequency
    input, entering the frequency droop; None in the voltage task.
    """
    p, q = bus_powers(zr, zi, v, g, b) if powers is None else powers(zr, zi, v, g, b)
    dv = voltage_rate(v, u, q, params)
    if phasor:
        dzr = -omega * zi
        dzi = omega * zr
        if u_omega is None:
            domega = frequency_law(omega, params.m_rad_s_per_w, p, params.p_ref_w, params.tau_s)
        else:
            domega = frequency_input_law(omega, params.m_rad_s_per_w, p, params.p_ref_w, params.tau_s, u_omega)
    else:
        dzr = np.zeros_like(v)
        dzi = np.zeros_like(v)
        domega = np.zeros_like(v)
    return dzr, dzi, domega, dv, p, q


def rk4_step_numpy(zr, zi, omega, v, u, g, b, params: DroopParams, dt_s: float, n_sub: int,
                   phasor: bool = True, powers=None, u_omega=None):
    """Advance every row by ``dt_s`` with ``n_sub`` classical RK4 substeps (u held constant;
    ``u_omega`` (n_envs, n_inv) rad/s, the V+f task's frequency input, too, or None).

    Returns the new (zr, zi, omega, v), with z renormalised to |z| = 1 at the end of the interval,
    and (P, Q) there. ``powers`` as in :func:`droop_rhs`.
    """
    h = dt_s / n_sub
    x = (zr, zi, omega, v)
    for _ in range(n_sub):
        k1 = droop_rhs(*x, u, g, b, params, phasor, powers, u_omega)
        k2 = droop_rhs(*(x[i] + 0.5 * h * k1[i] for i in range(4)), u, g, b, params, phasor, powers, u_omega)
        k3 = droop_rhs(*(x[i] + 0.5 * h * k2[i] for i in range(4)), u, g, b, params, phasor, powers, u_omega)
        k4 = droop_rhs(*(x[i] + h * k3[i] for i in range(4)), u, g, b, params, phasor, powers, u_omega)
        x = tuple(
            x[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(4)
        )
    zr, zi, omega, v = x
    norm = np.sqrt(zr * zr + zi * zi)
    zr = zr / norm
    zi = zi / norm
    p, q = bus_powers(zr, zi, v, g, b) if powers is None else powers(zr, zi, v, g, b)
    return zr, zi, omega, v, p, q


try:  # numba is a core dependency, but the numpy path keeps working without it
    from mg_envs.sim.kernels import rk4_kernel_blocks as _rk4_blocks
    from mg_envs.sim.kernels import rk4_kernel_blocks_parallel as _rk4_blocks_parallel
    from mg_envs.sim.kernels import rk4_kernel_rows as _rk4_rows

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _rk4_blocks = _rk4_blocks_parallel = _rk4_rows = None
    HAVE_NUMBA = False

#: Batches of at least this many rows use the SIMD kernel (rows innermost); smaller ones the
#: row kernel (no transposes). Batches of at least PARALLEL_MIN_ROWS rows run on all cores.
#: All three kernels do the same operations in the same order: the results are bit-identical.
BLOCK_MIN_ROWS = 32
PARALLEL_MIN_ROWS = 512


def pack_params(params: DroopParams) -> np.ndarray:
    """(6, n_inv) float64: the parameters stacked in DroopParams order, as the kernels take them."""
    return np.ascontiguousarray(np.stack([np.asarray(a, dtype=np.float64) for a in params]))


def rk4_step(zr, zi, omega, v, u, g, b, params: DroopParams, dt_s: float, n_sub: int,
             phasor: bool = True, backend: str = "auto", u_omega=None):
    """Same contract as :func:`rk4_step_numpy`; ``backend`` is ``"auto"``, ``"numba"`` or ``"numpy"``."""
    if backend == "numpy" or (backend == "auto" and not HAVE_NUMBA):
        return rk4_step_numpy(zr, zi, omega, v, u, g, b, params, dt_s, n_sub, phasor, u_omega=u_omega)
    if not HAVE_NUMBA:
        raise ImportError("backend='numba' needs numba: pip install numba")
    zr, zi, omega, v = (np.array(a, dtype=np.float64, order="C") for a in (zr, zi, omega, v))
    p = np.empty_like(v)
    q = np.empty_like(v)
    rk4_step_into(zr, zi, omega, v, np.ascontiguousarray(u, dtype=np.float64), np.ascontiguousarray(g, dtype=np.float64),
                  np.ascontiguousarray(b, dtype=np.float64), pack_params(params), dt_s, n_sub, phasor, p, q,
                  u_omega=None if u_omega is None else np.ascontiguousarray(u_omega, dtype=np.float64))
    return zr, zi, omega, v, p, q


def rk4_step_into(zr, zi, omega, v, u, g, b, par, dt_s, n_sub, phasor, p_out, q_out, g_t=None, b_t=None,
                  u_omega=None) -> None:
    """The numba RK4 in place: (zr, zi, omega, v) advanced by ``dt_s``; end powers into p_out, q_out.

    All arrays C-contiguous float64: state, ``u``, ``p_out``, ``q_out`` (n_rows, n_inv); ``g``, ``b``
    (n_rows, n_inv, n_inv); ``par`` from :func:`pack_params`. ``g_t``, ``b_t`` optionally hold the
    admittances laid out (n_inv, n_inv, n_rows) for the SIMD kernels (the env keeps them so).
    This is the env's hot path: no copies for small batches. ``u_omega`` (n_rows, n_inv): the V+f
    task's frequency input (rad/s), or None (the voltage task: the kernels' own specialisation).
    """
    rows = v.shape[0]
    if rows < BLOCK_MIN_ROWS:
        _rk4_rows(zr, zi, omega, v, u, g, b, par, float(dt_s), int(n_sub), bool(phasor), p_out, q_out, u_omega)
        return
    # the block kernels want rows innermost: (n_inv, n_rows) state, (n_inv, n_inv, n_rows) admittances
    st = [np.ascontiguousarray(a.T) for a in (zr, zi, omega, v)]
    g_t = np.ascontiguousarray(np.moveaxis(g, 0, -1)) if g_t is None else g_t
    b_t = np.ascontiguousarray(np.moveaxis(b, 0, -1)) if b_t is None else b_t
    p_t = np.empty_like(st[3])
    q_t = np.empty_like(st[3])
    kernel = _rk4_blocks_parallel if rows >= PARALLEL_MIN_ROWS else _rk4_blocks
    uw_t = None if u_omega is None else np.ascontiguousarray(u_omega.T)
    kernel(*st, np.ascontiguousarray(u.T), g_t, b_t, par, float(dt_s), int(n_sub), bool(phasor), p_t, q_t, uw_t)
    for dst, src in zip((zr, zi, omega, v, p_out, q_out), (*st, p_t, q_t)):
        dst[...] = src.T


# ---------------------------------------------------------------- the sparse network's kernels
#: The parallel sparse kernel is used when rows * inverters reaches this (threads pay off).
SPARSE_PARALLEL_MIN_WORK = 2048


def chunk_width(rows: int, widest: int) -> int:
    """Rows per chunk of the sparse kernel for ``rows`` rows per thread: widths 1, 2 and 4 are
    compiled with a literal width (31, 25 and 21 ns per inverter and evaluation), wider chunks
    vectorise better still (13 ns at 32 rows); the rows beyond a multiple of 4 or 2 run in
    narrower literal chunks (:func:`mg_envs.sim.sparse_kernels.step_rows`)."""
    if rows >= 8:
        return min(widest, rows)
    return 4 if rows >= 4 else (2 if rows >= 2 else 1)


def numba_threads() -> int:
    """Threads the parallel numba kernels use."""
    import numba

    return int(numba.get_num_threads())


def rk4_step_sparse(zr, zi, omega, v, u, groups, par, dt_s: float, n_sub: int, phasor: bool, p_out, q_out,
                    only: np.ndarray | None = None, u_omega=None) -> None:
    """The numba RK4 on factored sparse networks, in place, like :func:`rk4_step_into`.

    ``groups`` lists (network, rows) pairs, each network a :class:`mg_envs.grids.sparse_network.SparseNetwork`
    and its rows an int64 index array (:meth:`mg_envs.sim.networks.RowNetworks.groups`); with
    ``only`` just those of the rows. Groups of enough rows run on all threads
    (:data:`SPARSE_PARALLEL_MIN_WORK`), in chunks of :func:`chunk_width` rows. ``u_omega``: None or
    the V+f task's frequency input (n_envs, n_inv) (rad/s).
    """
    from mg_envs.sim.sparse_kernels import CHUNK, step_rows

    threads = max(1, numba_threads())
    n_inv = v.shape[1]
    for net, rows in groups:
        if only is not None:
            rows = np.intersect1d(rows, only).astype(np.int64)
            if not rows.size:
                continue
        parallel = rows.size >= 2 and rows.size * n_inv >= SPARSE_PARALLEL_MIN_WORK and threads > 1
        share = -(-rows.size // threads) if parallel else rows.size
        step_rows(zr, zi, omega, v, u, rows, net.ints, net.vals, net.meta, net.n_int, par, dt_s, n_sub, phasor,
                  p_out, q_out, chunk_width(share, CHUNK), parallel, u_omega)


def sparse_bus_powers(zr, zi, omega, v, u, nets, rows, par, phasor: bool, p_out, q_out) -> None:
    """P, Q (W, var) of ``rows`` on their sparse networks ``nets[r]`` into ``p_out``, ``q_out``
    (each row evaluated alone; the state is left as it is)."""
    from mg_envs.sim.sparse_kernels import evaluate

    first, rates = np.zeros(1, dtype=np.int64), np.empty((3, 1, v.shape[1]))
    for r in rows:  # row r as a one-row state
        net, one = nets[r], slice(r, r + 1)
        evaluate(zr[one], zi[one], omega[one], v[one], u[one], first, net.ints, net.vals, net.meta, net.n_int,
                 par, phasor, p_out[one], q_out[one], rates)

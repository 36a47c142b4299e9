"""The rows a batched step could not finish as the batch did, set right after it.

A step runs every row with the batch's RK4 substep count ``n_sub``. A row whose network is stiffer
(after a line switching, a trip, a configuration drawn at reset: ``core.row_sub``) is stepped
again from the saved start of the step with its own count (:func:`rerun_uneven_rows`), and a
row that needs more than ``MAX_SUBSTEPS`` or diverged ends its episode with the start-of-step
state and a reason (:func:`end_failed_rows`). Functions of a
:class:`~mg_envs.sim.core.MicrogridCore`, in place on its arrays.
"""

from __future__ import annotations

import numpy as np

from mg_envs.sim import rows as row_book
from mg_envs.sim.current_limit import limited_powers
from mg_envs.sim.physics import rk4_step, rk4_step_into, rk4_step_sparse
from mg_envs.validate import MAX_SUBSTEPS


def rerun_uneven_rows(core) -> None:
    """Step again, from the saved start of the step, the rows whose ``row_sub`` is not ``n_sub``
    (the batch ran them with n_sub): each group of equal counts in one kernel call, a row alone
    giving the same numbers as inside a batch. Rows beyond MAX_SUBSTEPS keep the start state."""
    rows = np.flatnonzero(core.row_sub != core.n_sub)
    subs = core.row_sub[rows]
    pre = core._pre
    for k, a in enumerate((core.zr, core.zi, core.omega, core.v, core.p, core.q)):
        a[rows] = pre[k, rows]
    for n in np.unique(subs).tolist():
        sel = rows[subs == n]
        if n > MAX_SUBSTEPS:
            continue
        if core.current_limit:
            core._step_limited(sel, n)
            continue
        if core.sparse:
            rk4_step_sparse(core.zr, core.zi, core.omega, core.v, core.u, core.networks.groups(), core._par,
                            core.dt, n, core.phasor, core.p, core.q, only=sel, u_omega=core.u_omega)
            continue
        zr, zi, om, v = (np.ascontiguousarray(a[sel]) for a in (core.zr, core.zi, core.omega, core.v))
        u, g, b = (np.ascontiguousarray(a[sel]) for a in (core.u, core.g, core.b))
        uw = None if core.u_omega is None else np.ascontiguousarray(core.u_omega[sel])
        if core._fast:
            p, q = np.empty_like(v), np.empty_like(v)
            rk4_step_into(zr, zi, om, v, u, g, b, core._par, core.dt, n, core.phasor, p, q,
                          np.ascontiguousarray(core.g_t[:, :, sel]), np.ascontiguousarray(core.b_t[:, :, sel]),
                          u_omega=uw)
        else:
            zr, zi, om, v, p, q = rk4_step(zr, zi, om, v, u, g, b, core.params, core.dt, n, core.phasor,
                                           core.backend, u_omega=uw)
        core.zr[sel], core.zi[sel], core.omega[sel], core.v[sel], core.p[sel], core.q[sel] = zr, zi, om, v, p, q


def end_failed_rows(core, terminated: np.ndarray, failures: list) -> None:
    """Rows whose network needs more than MAX_SUBSTEPS end here (their state is the start of the
    step); rows that diverged get the start-of-step state back, so that infos and observations
    stay finite (in place on ``terminated`` and ``failures``)."""
    for r in np.flatnonzero(core.row_sub > MAX_SUBSTEPS).tolist():
        terminated[r] = True
        failures[r] = row_book.too_stiff_reason(core.row_sub[r], core.dt)
    rows = np.flatnonzero(terminated)
    state = (core.zr, core.zi, core.omega, core.v, core.p, core.q)
    bad = rows[~np.all([np.isfinite(a[rows]).all(axis=1) for a in state], axis=0)] if rows.size else rows
    if bad.size:
        for k, a in enumerate(state):
            a[bad] = core._pre[k, bad]
        if core.current_limit:  # the limited currents of the restored state
            core._i_mag[bad] = limited_powers(core.zr[bad], core.zi[bad], core.v[bad], core.g[bad], core.b[bad],
                                              core.i_max)[2]
        for r in bad.tolist():
            failures[r] = (failures[r] or row_book.DIVERGED) + row_book.KEPT_START
        core._last_obs = core._post_step_numba()[0] if core._fast else None

"""The compiled step of the batched Koopman-DMPC (:mod:`baselines.batched_dmpc`) and what it reads.

:func:`condensed_qp_terms` and :func:`controller_terms` read each reset per-inverter controller
(:class:`~baselines.koopman_dmpc.KoopmanMpcController` and its :class:`~baselines.qp.CondensedMpcQp`)
into dense arrays once; :func:`lift_codes` codes its observables for the kernel. ``_dmpc_rows``
(numba) steps rows ``r0:r1`` of every inverter: decode the observation, lift, update the
offset-free disturbance estimate, build the QP's linear term and bounds, solve with
:func:`baselines.batched_qp_kernel.gi_solve`, clip, predict. The layout of its arrays (the ``_C_*``
columns of the per-inverter constants, the ``_S_*`` fields of the per-(row, inverter) state) is
shared with the policy that fills them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from baselines.batched_qp_kernel import INF_BOUND, NON_FINITE, NOT_CONVEX, SOLVED, gi_solve
from baselines.koopman_dmpc import KoopmanMpcController
from baselines.observables import Constant, Difference, DifferencePower, NeighbourMean, OwnVoltage, OwnVoltagePower
from baselines.qp import CondensedMpcQp
from mg_envs.sim.observation import OBS_FIELDS

_I_V, _I_VNBR, _I_DEG = OBS_FIELDS.index("v_dev"), OBS_FIELDS.index("v_nbr_dev"), OBS_FIELDS.index("degree")
#: ``last_status`` of an inverter that is off (tripped: its degree field is negative); it is not computed.
OFF = -1
# lift term codes of the kernel
_LIFT_CODES = {OwnVoltage: 0, NeighbourMean: 1, Difference: 2, Constant: 3, DifferencePower: 4, OwnVoltagePower: 5}


# ----------------------------------------------------------------------------- adapters
@dataclass(frozen=True)
class QpTerms:
    """One inverter's condensed QP as dense arrays (the layout of :class:`~baselines.qp.CondensedMpcQp`).

    Variables ``z = [u_0..u_{H-1}, s_1..s_H]``; constraints ``lower <= a z <= upper`` with the
    rows [input bounds; V + s >= v_min; V - s <= v_max; s >= 0]. The linear term of the inputs
    and the voltage-box bounds are affine maps of ``d = [psi0, offset, offset_n, v_ref, u_prev,
    u_target, 1]``: ``q_u = map_q d``, ``lower_v = map_l d``, ``upper_v = map_u d``.
    """

    p: np.ndarray  # (2H, 2H) at the QP's current degree
    a: np.ndarray  # (4H, 2H)
    map_q: np.ndarray  # (H, n_lift + 6) at the QP's current degree
    map_l: np.ndarray  # (H, n_lift + 6)
    map_u: np.ndarray  # (H, n_lift + 6)
    q_slack: float
    u_min: float
    u_max: float


def condensed_qp_terms(qp: CondensedMpcQp) -> QpTerms:
    """The dense terms of ``qp`` at its current degree.

    The one place that reads :class:`~baselines.qp.CondensedMpcQp`'s private state (``_p_uu``,
    ``_map_q``, ``_map_l``, ``_map_u``: the u-block of the Hessian and the affine maps its
    ``solve_fast`` writes into OSQP's vectors); a public accessor there would replace it.
    """
    h = qp.horizon
    p = np.zeros((2 * h, 2 * h))
    p[:h, :h] = qp._p_uu
    p[h:, h:] = 2.0 * qp.slack_weight * np.eye(h)
    eye, zero = np.eye(h), np.zeros((h, h))
    a = np.block([[eye, zero], [qp.gamma_v, eye], [qp.gamma_v, -eye], [zero, eye]])
    return QpTerms(p, a, np.array(qp._map_q), np.array(qp._map_l), np.array(qp._map_u),
                   float(qp.slack_linear_weight), float(qp.u_min), float(qp.u_max))


@dataclass(frozen=True)
class ControllerTerms:
    """What the kernel needs of one reset :class:`~baselines.koopman_dmpc.KoopmanMpcController`."""

    scale_v: float
    scale_vnbr: float
    obs_v_ref: float
    scale_degree: float
    v_ref: float
    u_max: float
    degree: float
    gain: float
    offset_free: bool
    ca: np.ndarray  # (2, n_lift): one-step [V, Vbar] from psi
    cb: np.ndarray  # (2,): and from u


def controller_terms(ctrl: KoopmanMpcController) -> ControllerTerms:
    """The decode scales, one-step prediction and settings of a reset controller.

    The one place that reads the controller's private state (``_scale_v``, ``_scale_vnbr``,
    ``_obs_v_ref``, ``_scale_degree``, ``_ca_v``, ``_ca_n``, ``_cb_v``, ``_cb_n``,
    ``_offset_free``); a public accessor there would replace it.
    """
    return ControllerTerms(
        ctrl._scale_v, ctrl._scale_vnbr, ctrl._obs_v_ref, ctrl._scale_degree, ctrl.v_ref, ctrl.u_max,
        float(ctrl.degree), ctrl.gain, bool(ctrl._offset_free),
        np.array([ctrl._ca_v, ctrl._ca_n]), np.array([ctrl._cb_v, ctrl._cb_n]),
    )


def lift_codes(observables) -> np.ndarray:
    """(n_lift, 2) int64 ``[code, power]`` of each term, for the kernel; ValueError on a term it lacks."""
    rows = []
    for term in observables.terms:
        code = _LIFT_CODES.get(type(term))
        if code is None:
            raise ValueError(f"the batched Koopman-DMPC cannot lift observable term {term!r}; it knows "
                             f"{sorted(t.kind for t in _LIFT_CODES)}")
        rows.append((code, int(getattr(term, "power", 1))))
    return np.array(rows, dtype=np.int64)


# ----------------------------------------------------------------------------- the kernel
# per-inverter constants (columns of ``consts``)
_C_SCALE_V, _C_SCALE_VNBR, _C_OBS_V_REF, _C_V_REF, _C_U_MAX, _C_U_LO, _C_U_HI, _C_Q_SLACK, _C_GAIN, _C_SCALE_DEG = range(10)
# per (row, inverter) state (last axis of ``state``)
_S_U, _S_OFF_V, _S_OFF_N, _S_PRED_V, _S_PRED_N, _S_HAS_PRED, _S_DEGREE, _S_NEED = range(8)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _dmpc_rows(r0, r1, obs, consts, lift, ca, cb, map_l, map_u, a, map_q, free, j0, kind_ok, kind_table,
               offset_free, warm, tol, max_iter, state, kind, todo, n_fail, status, iterations, act_sets, n_act,
               actions):
    """One control step of rows r0..r1-1 for the entries with ``todo`` set (cleared when done).

    An entry whose degree changed to one without a factored kind is left ``todo`` with the
    degree in ``state[..., _S_NEED]`` and its state untouched: the caller factors it and calls again.

    ``act_sets[row, i, :n_act[row, i]]`` is the entry's last active set (the solver's warm start).
    ``free[kind] d`` is the unconstrained minimiser over the inputs with zero slacks and its
    voltage-box rows (``[u*; Gamma_v u*]``); when that point satisfies every constraint it is the
    QP's optimum (the slacks' multipliers, q_slack >= 0, are dual feasible) and the active-set
    solver is not called: the dual method's own first iterate, at less cost.
    """
    n_inv, n_lift, h = obs.shape[1], lift.shape[1], map_l.shape[1]
    n, m = 2 * h, 4 * h
    J = np.empty((n, n))
    R = np.empty((n, n))
    dw = np.empty(n)
    zw = np.empty(n)
    rw = np.empty(n)
    mult = np.empty(n + 1)
    x = np.empty(n)
    q = np.empty(n)
    lo = np.empty(m)
    hi = np.empty(m)
    dv = np.empty(n_lift + 6)
    for row in range(r0, r1):
        for i in range(n_inv):
            if todo[row, i] == 0:
                continue
            st, c = state[row, i], consts[i]
            if obs[row, i, _I_DEG] < 0:  # tripped: not computed, as DistributedPolicy
                actions[row, i] = 0.0
                status[row, i], iterations[row, i], todo[row, i] = OFF, 0, 0
                continue
            v = np.float64(obs[row, i, _I_V]) * c[_C_SCALE_V] + c[_C_OBS_V_REF]
            vbar = np.float64(obs[row, i, _I_VNBR]) * c[_C_SCALE_VNBR] + c[_C_OBS_V_REF]
            if not (math.isfinite(v) and math.isfinite(vbar)):
                n_fail[row, i] += 1
                st[_S_HAS_PRED] = 0.0
                status[row, i], iterations[row, i], todo[row, i] = NON_FINITE, 0, 0
                actions[row, i] = st[_S_U] / c[_C_U_MAX]
                continue
            degree = np.float64(obs[row, i, _I_DEG]) * c[_C_SCALE_DEG]
            if degree != st[_S_DEGREE] and math.isfinite(degree):
                degree = np.rint(degree)
                if degree != st[_S_DEGREE]:
                    k_new = kind_table[i, int(degree)] if degree < kind_table.shape[1] else -1
                    if k_new < 0:
                        st[_S_NEED] = degree
                        continue
                    st[_S_DEGREE], kind[row, i] = degree, k_new
            todo[row, i] = 0
            for t in range(n_lift):
                code, power = lift[i, t, 0], lift[i, t, 1]
                if code == 0:
                    dv[t] = v
                elif code == 1:
                    dv[t] = vbar
                elif code == 2:
                    dv[t] = v - vbar
                elif code == 3:
                    dv[t] = 1.0
                elif code == 4:
                    e = v - vbar
                    dv[t] = e * e if power == 2 else e**power
                else:
                    dv[t] = v * v if power == 2 else v**power
            if offset_free and st[_S_HAS_PRED] != 0.0:
                ev, en = v - st[_S_PRED_V], vbar - st[_S_PRED_N]
                if c[_C_GAIN] < 1.0:
                    st[_S_OFF_V] += c[_C_GAIN] * (ev - st[_S_OFF_V])
                    st[_S_OFF_N] += c[_C_GAIN] * (en - st[_S_OFF_N])
                else:
                    st[_S_OFF_V], st[_S_OFF_N] = ev, en
            # d = [psi0, offset, offset_n, v_ref, u_prev, u_target, 1] (baselines.qp's solve_fast)
            dv[n_lift], dv[n_lift + 1], dv[n_lift + 2] = st[_S_OFF_V], st[_S_OFF_N], c[_C_V_REF]
            dv[n_lift + 3], dv[n_lift + 4], dv[n_lift + 5] = st[_S_U], 0.0, 1.0
            check = 0.0
            for t in range(n_lift + 5):
                check += dv[t]
            k = kind[row, i]
            if not math.isfinite(check):
                code_st, its, n_act[row, i] = NON_FINITE, 0, 0
            elif not kind_ok[k]:
                code_st, its, n_act[row, i] = NOT_CONVEX, 0, 0
            else:
                feasible = True
                for j in range(2 * h):
                    acc = 0.0
                    for t in range(n_lift + 6):
                        acc += free[k, j, t] * dv[t]
                    x[j] = acc  # u* (j < h), then Gamma_v u*
                for j in range(h):
                    acc_l, acc_u = 0.0, 0.0
                    for t in range(n_lift + 6):
                        acc_l += map_l[i, j, t] * dv[t]
                        acc_u += map_u[i, j, t] * dv[t]
                    lo[h + j], hi[2 * h + j] = acc_l, acc_u
                    if (x[j] < c[_C_U_LO] - tol or x[j] > c[_C_U_HI] + tol
                            or x[h + j] < acc_l - tol or x[h + j] > acc_u + tol):
                        feasible = False
                if feasible:
                    code_st, its, n_act[row, i] = SOLVED, 0, 0
                else:
                    for j in range(h):
                        acc_q = 0.0
                        for t in range(n_lift + 6):
                            acc_q += map_q[k, j, t] * dv[t]
                        q[j], q[h + j] = acc_q, c[_C_Q_SLACK]
                        lo[j], hi[j] = c[_C_U_LO], c[_C_U_HI]
                        hi[h + j] = INF_BOUND
                        lo[2 * h + j] = -INF_BOUND
                        lo[3 * h + j], hi[3 * h + j] = 0.0, INF_BOUND
                    code_st, its, n_new = gi_solve(j0[k], a[i], q, lo, hi, x, J, R, dw, zw, rw, mult, act_sets[row, i],
                                                   n_act[row, i] if warm else 0, tol, max_iter)
                    n_act[row, i] = n_new if code_st == SOLVED else 0
            status[row, i], iterations[row, i] = code_st, its
            u_max = c[_C_U_MAX]
            if code_st == SOLVED:
                st[_S_U] = min(max(x[0], -u_max), u_max)
            else:
                n_fail[row, i] += 1
            pv, pn = 0.0, 0.0
            for t in range(n_lift):
                pv += ca[i, 0, t] * dv[t]
                pn += ca[i, 1, t] * dv[t]
            st[_S_PRED_V], st[_S_PRED_N], st[_S_HAS_PRED] = pv + cb[i, 0] * st[_S_U], pn + cb[i, 1] * st[_S_U], 1.0
            actions[row, i] = st[_S_U] / u_max

"""Koopman-DMPC for a whole vector env: every row x inverter in one compiled call.

The same controller as :mod:`baselines.koopman_dmpc` (one condensed QP per inverter on its
Koopman model, the same settings, the same per-inverter state), but held as arrays of shape
``(n_envs, n_inv)`` and stepped by one numba kernel: decode the observation, lift, update the
offset-free disturbance estimate, build the QP's linear term and bounds, solve it with the dual
active-set solver of :mod:`baselines.batched_qp`, clip, predict. Each inverter still reads only
its own observation.

The per-inverter controllers are built the usual way (:func:`~baselines.koopman_dmpc.koopman_dmpc_policy`
and its ``reset``), so every setting is resolved exactly as for the OSQP path; their QP data are
then read once (:func:`condensed_qp_terms`, :func:`controller_terms`). The Hessian depends on the
inverter's degree in the communication graph: each (inverter, degree) pair met is factored once
(a *kind*). The solver returns the QP's exact optimum, so the actions equal the OSQP path's to
OSQP's own tolerance (``tests/test_batched_dmpc.py``); a QP that cannot be solved holds the last
input and is counted, per row and inverter, as on the OSQP path. Exchange rounds of predicted
plans are not offered here.

Use with the vector env (``gym.make_vec("mg_envs/Microgrid-v0", num_envs=N)``)::

    policy = batched_koopman_dmpc_policy(preset="paper")
    obs, _ = env.reset(seed=0)
    policy.reset(make_context(env.unwrapped), n_envs=env.num_envs)
    ended = np.zeros(env.num_envs, dtype=bool)
    while ...:
        obs, rew, term, trunc, info = env.step(policy.act_batch(obs))
        policy.reset_rows(ended)  # rows that ended one step ago were autoreset by this step
        ended = term | trunc

(in Gymnasium's next-step autoreset a row that ends returns its last observation; the step
after resets it, ignoring its action, and returns the first observation of the new episode: the
row's controller starts afresh there). It is also a :class:`~mg_envs.policy.Policy` for one
PettingZoo env (``act`` on the observation dict), registered for ``mg-eval`` as
``koopman-dmpc-batched``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from baselines.batched_qp import (
    INF_BOUND,
    NON_FINITE,
    NOT_CONVEX,
    PARALLEL_MIN,
    SOLVED,
    STATUS_NAMES,
    compile_notice,
    factor_hessian,
    gi_solve,
    run_chunks,
)
from baselines.koopman import KoopmanBundle, load_bundle
from baselines.koopman_dmpc import KoopmanMpcController, koopman_dmpc_policy
from baselines.observables import Constant, Difference, DifferencePower, NeighbourMean, OwnVoltage, OwnVoltagePower
from baselines.qp import CondensedMpcQp
from mg_envs.evaluation import policy_factory
from mg_envs.sim.observation import OBS_DIM, OBS_FIELDS
from mg_envs.policy import PolicyContext

__all__ = ["BatchedKoopmanDmpc", "batched_koopman_dmpc_policy", "condensed_qp_terms", "controller_terms"]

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


# ----------------------------------------------------------------------------- the policy
class BatchedKoopmanDmpc:
    """Koopman-DMPC over ``(n_envs, n_inv)`` inverters at once (see the module docstring).

    Args:
        bundle: the fitted :class:`~baselines.koopman.KoopmanBundle` (one model per inverter).
        horizon, formulation, controller_kwargs: as :func:`~baselines.koopman_dmpc.koopman_dmpc_policy`.
        tol: the QP solver's feasibility tolerance (V, for the voltage box and the inputs).
        max_iter: cap on the active-set changes of one solve (default ``40 H``, far above the
            ``2 H`` or so a step needs); a solve that reaches it fails (input held, counted).
        warm_start: start each solve from the entry's last active set (checked; the answer is the
            same either way, and faster when the bounds bind step after step).
        name: the policy's name (default ``koopman-dmpc-batched``, or ``koopman-dmpc-paper-batched``).

    Attributes (after :meth:`reset`):
        n_failures: (n_envs, n_inv) int64, failed solves since each row's last reset (each held
            the last input).
        total_failures: failed solves since :meth:`reset`, every row.
        last_status: (n_envs, n_inv) int8 of the last step (:data:`baselines.batched_qp.STATUS_NAMES`,
            :data:`OFF` for an inverter that was off); ``last_iterations`` the active-set changes
            (0 when the last step's active set was still the optimum's), ``last_n_active`` the
            constraints active at the solution.
        u_v: (n_envs, n_inv) the inputs held (V).
    """

    def __init__(self, bundle: KoopmanBundle, horizon: int | None = None, *, formulation: str = "offset_free",
                 tol: float = 1e-9, max_iter: int | None = None, warm_start: bool = True, name: str | None = None,
                 **controller_kwargs):
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                    or horizon < 1):
            raise ValueError(f"horizon={horizon!r}: expected an integer >= 1 (control steps) or None")
        self._reference = koopman_dmpc_policy(bundle, horizon=horizon, formulation=formulation, **controller_kwargs)
        if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol={tol!r}: expected a finite number > 0 (V)")
        if max_iter is not None and (isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer))
                                     or max_iter < 0):
            raise ValueError(f"max_iter={max_iter!r}: expected an integer >= 0 or None")
        self._max_iter = max_iter
        if not isinstance(warm_start, bool):
            raise ValueError(f"warm_start={warm_start!r}: expected True or False")
        self.warm_start = warm_start
        self._lift = np.stack([lift_codes(m.observables) for m in bundle.models]) if _same_n_lift(bundle) else None
        self.bundle, self.horizon, self.formulation, self.tol = bundle, horizon, formulation, float(tol)
        self.name = name or ("koopman-dmpc-batched" if formulation == "offset_free" else "koopman-dmpc-paper-batched")
        self.n_envs = 0

    # -- set-up
    def reset(self, context: PolicyContext, n_envs: int = 1) -> None:
        """Build every inverter's QP for ``context`` (the checks and settings of the OSQP path) and
        start ``n_envs`` rows from the initial state (zero input, no disturbance estimate)."""
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"{self.name}: expected n_envs as an integer >= 1 but found {n_envs!r}")
        self._reference.reset(context)  # checks the bundle against the env, resolves the settings
        ctrls = self._reference.locals
        # the horizon the controllers resolved (the argument, else the scenario's controller block,
        # else the paper's), as the OSQP path does
        self.horizon = int(ctrls[0].horizon)
        self.max_iter = 40 * self.horizon if self._max_iter is None else int(self._max_iter)
        terms = [controller_terms(c) for c in ctrls]
        if self._lift is None:
            raise ValueError(f"{self.name}: the bundle's models lift to different sizes; one observable set expected")
        self.agents = context.agents
        self._controllers = ctrls
        n_inv = len(ctrls)
        qps = [condensed_qp_terms(c.qp) for c in ctrls]
        self._consts = np.zeros((n_inv, 10))
        for i, (t, qp) in enumerate(zip(terms, qps)):
            self._consts[i, [_C_SCALE_V, _C_SCALE_VNBR, _C_OBS_V_REF, _C_V_REF, _C_U_MAX]] = (
                t.scale_v, t.scale_vnbr, t.obs_v_ref, t.v_ref, t.u_max)
            self._consts[i, [_C_U_LO, _C_U_HI, _C_Q_SLACK, _C_GAIN, _C_SCALE_DEG]] = (
                qp.u_min, qp.u_max, qp.q_slack, t.gain, t.scale_degree)
        self._ca = np.stack([t.ca for t in terms])
        self._cb = np.stack([t.cb for t in terms])
        self._offset_free = terms[0].offset_free
        self._map_l = np.stack([t.map_l for t in qps])
        self._map_u = np.stack([t.map_u for t in qps])
        self._a = np.stack([t.a for t in qps])
        self._kind_table = np.full((n_inv, n_inv), -1, dtype=np.int64)  # degrees 0..N-1 (grown if needed)
        self._map_q = np.zeros((0, *qps[0].map_q.shape))
        self._free = np.zeros((0, 2 * self.horizon, qps[0].map_q.shape[1]))
        self._j0 = np.zeros((0, *qps[0].p.shape))
        self._kind_ok = np.zeros(0, dtype=np.bool_)
        self._initial_degree = np.array([t.degree for t in terms])
        self._initial_kind = np.array([self._kind(i, d) for i, d in enumerate(self._initial_degree)], dtype=np.int64)
        self.n_envs = int(n_envs)
        shape = (self.n_envs, n_inv)
        self._kind_of = np.empty(shape, dtype=np.int64)
        self._state = np.zeros((*shape, 8))
        self._todo = np.ones(shape, dtype=np.uint8)
        self._act_sets = np.zeros((*shape, 2 * self.horizon), dtype=np.int64)
        self._n_act = np.zeros(shape, dtype=np.int64)
        self.n_failures = np.zeros(shape, dtype=np.int64)
        self.last_status = np.zeros(shape, dtype=np.int8)
        self.last_iterations = np.zeros(shape, dtype=np.int32)
        self._failures_before = 0
        self.reset_rows(np.arange(self.n_envs))

    def reset_rows(self, rows) -> None:
        """Start ``rows`` (indices or a boolean mask) afresh: a new episode in those rows."""
        rows = np.asarray(rows)
        rows = np.flatnonzero(rows) if rows.dtype == bool else rows.astype(np.int64).ravel()
        if rows.size == 0:
            return
        self._failures_before += int(self.n_failures[rows].sum())
        self._state[rows] = 0.0
        self._state[rows, :, _S_DEGREE] = self._initial_degree
        self._kind_of[rows] = self._initial_kind
        self._n_act[rows] = 0
        self.n_failures[rows] = 0

    def _kind(self, i: int, degree: float) -> int:
        """The kind of inverter ``i`` at ``degree`` (an integer >= 0), factored the first time it is met."""
        d = int(degree)
        if d >= self._kind_table.shape[1]:
            grown = np.full((self._kind_table.shape[0], d + 1), -1, dtype=np.int64)
            grown[:, : self._kind_table.shape[1]] = self._kind_table
            self._kind_table = grown
        k = int(self._kind_table[i, d])
        if k < 0:
            qp = self._controllers[i].qp
            if qp.degree != degree:
                qp.set_degree(float(degree))
            t = condensed_qp_terms(qp)
            j0 = factor_hessian(t.p)
            k = len(self._kind_ok)
            h = self.horizon
            if j0 is None:
                free = np.zeros((2 * h, t.map_q.shape[1]))
            else:
                u_star = -np.linalg.solve(t.p[:h, :h], t.map_q)  # the unconstrained inputs, as a map of d
                free = np.vstack([u_star, t.a[h : 2 * h, :h] @ u_star])
            self._map_q = np.concatenate([self._map_q, t.map_q[None]])
            self._free = np.concatenate([self._free, free[None]])
            self._j0 = np.concatenate([self._j0, (np.zeros_like(t.p) if j0 is None else j0)[None]])
            self._kind_ok = np.append(self._kind_ok, j0 is not None)
            self._kind_table[i, d] = k
        return k

    # -- stepping
    @property
    def total_failures(self) -> int:
        return self._failures_before + int(self.n_failures.sum())

    @property
    def u_v(self) -> np.ndarray:
        return self._state[:, :, _S_U].copy()

    @property
    def last_n_active(self) -> np.ndarray:
        """(n_envs, n_inv) constraints active at the last step's solution (0: the unconstrained optimum)."""
        return self._n_act.copy()

    @property
    def degree(self) -> np.ndarray:
        """(n_envs, n_inv) each controller's degree (the one its Hessian is built for)."""
        return self._state[:, :, _S_DEGREE].copy()

    def act_batch(self, observations) -> np.ndarray:
        """Actions (n_envs, n_inv) float32 in [-1, 1] for observations (n_envs, n_inv, OBS_DIM)
        or the vector env's (n_envs, n_inv * OBS_DIM)."""
        if self.n_envs == 0:
            raise RuntimeError(f"{self.name}: call reset(context, n_envs) before act_batch")
        n_inv = len(self.agents)
        obs = np.asarray(observations)
        if obs.shape == (self.n_envs, n_inv * OBS_DIM):
            obs = obs.reshape(self.n_envs, n_inv, OBS_DIM)
        if obs.shape != (self.n_envs, n_inv, OBS_DIM):
            raise ValueError(f"{self.name}: expected observations of shape ({self.n_envs}, {n_inv}, {OBS_DIM}) "
                             f"or ({self.n_envs}, {n_inv * OBS_DIM}) but found {obs.shape}")
        if obs.dtype != np.float32:
            obs = obs.astype(np.float32)
        obs = np.ascontiguousarray(obs)
        actions = np.empty((self.n_envs, n_inv))
        self._step(obs, actions)
        if self._todo.any():  # degrees met for the first time: factor them, then finish those entries
            for row, i in zip(*np.nonzero(self._todo)):
                self._kind(int(i), self._state[row, i, _S_NEED])
            self._step(obs, actions)
        self._todo.fill(1)
        return actions.astype(np.float32)

    def _step(self, obs: np.ndarray, actions: np.ndarray) -> None:
        with compile_notice("batched Koopman-DMPC kernel"):
            run_chunks(_dmpc_rows, self.n_envs, obs, self._consts, self._lift, self._ca, self._cb, self._map_l,
                       self._map_u, self._a, self._map_q, self._free, self._j0, self._kind_ok, self._kind_table,
                       self._offset_free, self.warm_start, self.tol, self.max_iter, self._state, self._kind_of, self._todo,
                       self.n_failures, self.last_status, self.last_iterations, self._act_sets, self._n_act, actions,
                       min_items=-(-PARALLEL_MIN // len(self.agents)))

    def act(self, observations: dict) -> dict:
        """The :class:`~mg_envs.policy.Policy` face for one PettingZoo env (``n_envs == 1``)."""
        if self.n_envs != 1:
            raise ValueError(f"{self.name}: act() on an observation dict needs reset(context, n_envs=1), "
                             f"not n_envs={self.n_envs}; use act_batch")
        obs = np.stack([np.asarray(observations[a], dtype=np.float32) for a in self.agents])[None]
        out = self.act_batch(obs)[0]
        return {a: out[i : i + 1] for i, a in enumerate(self.agents)}

    def status_names(self) -> np.ndarray:
        """``last_status`` as text (n_envs, n_inv)."""
        names = np.array(["off", *STATUS_NAMES], dtype=object)
        return names[self.last_status.astype(np.int64) + 1]


def _same_n_lift(bundle: KoopmanBundle) -> bool:
    return len({m.observables.n_lift for m in bundle.models}) == 1


def batched_koopman_dmpc_policy(bundle: KoopmanBundle | str | None = None, *, preset: str | None = "paper",
                                observables: str = "paper+const", horizon: int | None = None,
                                formulation: str = "offset_free", grid: str | None = None,
                                **controller_kwargs) -> BatchedKoopmanDmpc:
    """:class:`BatchedKoopmanDmpc` with the models of :func:`~baselines.koopman_dmpc.koopman_dmpc_policy`
    (``bundle`` a bundle, a path, or None for the shipped models of ``grid``, ``preset``, ``observables``)."""
    if not isinstance(bundle, KoopmanBundle):
        bundle = load_bundle(preset if bundle is None else bundle, observables, grid=grid)
    return BatchedKoopmanDmpc(bundle, horizon, formulation=formulation, **controller_kwargs)


@policy_factory("Koopman-DMPC, offset-free, every inverter's QP in one compiled call (the koopman-dmpc actions)",
                uses_horizon=True)
def koopman_dmpc_batched(request):
    from baselines.policies import koopman_bundle

    # --horizon only: the rest comes from the scenario's controller block at reset, as for koopman-dmpc
    return BatchedKoopmanDmpc(koopman_bundle(request), request.horizon, formulation="offset_free")

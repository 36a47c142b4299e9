"""The condensed per-inverter Koopman-MPC quadratic program, solved with OSQP.

For one inverter with lifted model ``psi_{k+1} = A psi_k + B u_k`` and read-out
``V_k = C[0] psi_k + offset``, ``Vbar_k = C[1] psi_k + offset_n`` (volts), the horizon-``H``
problem over ``z = [u_0 .. u_{H-1}, s_1 .. s_H]`` is (paper § Distributed Koopman MPC)::

    min  sum_{k=1..H}  Q (V_k - V_ref)^2 + R e_k^2 + S (d (V_k - Vbar_k))^2
                       + slack_weight s_k^2 + slack_linear_weight s_k
    s.t. u_min <= u_k <= u_max,   v_min - s_k <= V_k <= v_max + s_k,   s_k >= 0

where ``d`` is the inverter's degree in the communication graph (so ``d (V_k - Vbar_k)`` is
row ``i`` of the Laplacian times the voltages) and the input term ``e_k`` is ``u_{k-1}``
(``"u"``, the paper's; leaves a steady offset), ``u_{k-1} - u_{k-2}`` with ``u_{-1}`` the last
applied input (``"delta_u"``) or ``u_{k-1} - u_target`` (``"u_minus_target"``).

Everything that does not depend on the measurement is built once; each ``solve`` computes the
linear term and the bounds, then hands them to OSQP and solves (warm-started).

Two entry points give the same answer. :meth:`CondensedMpcQp.solve` is the general, checked
one (per-step references and offsets, the linear term written out term by term).
:meth:`CondensedMpcQp.solve_fast` is the controller's per-step call: scalar data only, no
checks, and the linear term and the voltage bounds are one precomputed affine map of
``d = [psi0, offset, offset_n, v_ref, u_prev, u_target, 1]`` written straight into OSQP's
vectors. Both call osqp's own solver object (its ``update_data_vec`` and ``solve``) rather than
the Python wrapper's ``update`` / ``solve``, which copy and clip the vectors and rebuild a
namespace of results on every call (most of the Python time of a cycle before this path was
written; ``benchmarks/bench_dmpc.py`` times both).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from mg_envs.errors import did_you_mean

__all__ = ["INPUT_TERMS", "CondensedMpcQp", "QpResult"]

INPUT_TERMS = ("u", "delta_u", "u_minus_target")
_OK_STATUSES = ("solved", "solved inaccurate")
_SCALARS = (float, int, np.float64)
_INF = 1e30  # OSQP's infinity; stored in the bound buffers so update() clips nothing
# Positions after psi0 in solve_fast's data vector d = [psi0, offset, offset_n, v_ref, u_prev, u_target, 1].
_D_OFFSET, _D_OFFSET_N, _D_V_REF, _D_U_PREV, _D_U_TARGET, _D_ONE = range(6)
_D_SIZE = 6


def _osqp_setting_names() -> list[str]:
    """Names ``OSQP.setup`` accepts (read from the installed osqp, so they never go stale)."""
    fields = osqp.OSQP().ext.OSQPSettings.__dict__
    return [k for k in fields if not k.startswith("_")] + ["solver_type", "cg_preconditioner"]


class QpResult(NamedTuple):
    """Outcome of one MPC solve.

    Attributes:
        u: optimal inputs ``(H,)`` in volts; all ``nan`` when ``ok`` is False.
        status: OSQP's status string (e.g. ``"solved"``, ``"maximum iterations reached"``), or
            ``"non-finite problem data"`` when the measurement made the QP data non-finite.
        ok: True when ``u`` may be applied (status ``solved`` or ``solved inaccurate``).
        solve_time_s: OSQP's own solve time (s); 0 when the solver was not called.
        iterations: ADMM iterations.
    """

    u: np.ndarray
    status: str
    ok: bool
    solve_time_s: float
    iterations: int


def _finite_matrix(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or not np.isfinite(arr).all():
        raise ValueError(f"expected {name} as a finite 2-D matrix but found shape {arr.shape} "
                         f"with {int((~np.isfinite(arr)).sum())} non-finite entries")
    return arr


def _finite_scalar(value: Any, name: str, low: float = -np.inf, strict: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v) or v < low or (strict and v == low):
        bound = ">" if strict else ">="
        raise ValueError(f"expected {name} finite and {bound} {low} but found {value!r}")
    return v


class CondensedMpcQp:
    """One inverter's condensed MPC QP on OSQP, set up once and re-solved each step.

    Args:
        A: lifted state matrix ``(n_lift, n_lift)``.
        B: lifted input matrix ``(n_lift, 1)`` or ``(n_lift,)`` (one input, volts).
        C: read-out ``(2, n_lift)``: row 0 gives ``V_i``, row 1 ``Vbar`` (volts).
        horizon: prediction horizon ``H_p`` (steps, ``>= 1``; paper 3).
        q_weight, r_weight, s_weight: the paper's ``Q``, ``R`` and consensus gain ``S``.
        input_term: ``"u"``, ``"delta_u"`` or ``"u_minus_target"`` (module docstring).
        u_min, u_max: input bounds (V).
        v_min, v_max: soft voltage box (V; paper 0.95 and 1.05 V_ref).
        degree: the inverter's degree in the communication graph (see :meth:`set_degree`).
        slack_weight, slack_linear_weight: quadratic (1/V^2) and linear (1/V) slack penalties.
        eps_abs, eps_rel: OSQP tolerances.
        polishing: OSQP solution polishing. Off by default: at 1e-7 tolerances the answer is
            the same to test precision, and polishing cost 8-30 us per solve at H = 10-20.
        osqp_settings: further OSQP settings (e.g. ``{"max_iter": 4000}``); names are checked.
        direct: hand the vectors to osqp's own solver object (``update_data_vec``, ``solve``);
            False goes through the public wrapper's ``OSQP.update`` / ``OSQP.solve`` (same
            answers, slower; kept for comparison and as the fallback when an osqp version has
            no solver object).
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        C: np.ndarray,
        horizon: int,
        *,
        q_weight: float = 1.0,
        r_weight: float = 5.0,
        s_weight: float = 0.2,
        input_term: str = "delta_u",
        u_min: float,
        u_max: float,
        v_min: float,
        v_max: float,
        degree: float = 1.0,
        slack_weight: float = 1e4,
        slack_linear_weight: float = 0.0,
        eps_abs: float = 1e-7,
        eps_rel: float = 1e-7,
        polishing: bool = False,
        osqp_settings: Mapping[str, Any] | None = None,
        direct: bool = True,
    ) -> None:
        A, C = _finite_matrix(A, "A"), _finite_matrix(C, "C")
        B = _finite_matrix(np.reshape(B, (-1, 1)) if np.ndim(B) == 1 else B, "B")
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"expected A square (n_lift, n_lift) but found shape {A.shape}")
        if B.shape != (n, 1):
            raise ValueError(f"expected B of shape ({n}, 1) (one input) but found {B.shape}")
        if C.shape[0] != 2:
            raise ValueError(f"expected C with 2 rows (V_i and Vbar) but found {C.shape[0]}")
        if C.shape[1] != n:
            raise ValueError(f"expected C with {n} columns (n_lift, like A) but found {C.shape[1]}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"expected horizon as an integer >= 1 but found {horizon!r}")
        if not isinstance(direct, bool):
            raise ValueError(f"expected direct as True or False but found {direct!r}")
        if input_term not in INPUT_TERMS:
            raise ValueError(
                f"unknown input_term {input_term!r}{did_you_mean(input_term, INPUT_TERMS)}; "
                f"expected one of {list(INPUT_TERMS)}"
            )
        self.q_weight = _finite_scalar(q_weight, "q_weight", 0.0)
        self.r_weight = _finite_scalar(r_weight, "r_weight", 0.0)
        self.s_weight = _finite_scalar(s_weight, "s_weight", 0.0)
        self.slack_weight = _finite_scalar(slack_weight, "slack_weight", 0.0, strict=True)
        self.slack_linear_weight = _finite_scalar(slack_linear_weight, "slack_linear_weight", 0.0)
        self.u_min, self.u_max = _finite_scalar(u_min, "u_min"), _finite_scalar(u_max, "u_max")
        self.v_min, self.v_max = _finite_scalar(v_min, "v_min"), _finite_scalar(v_max, "v_max")
        if self.u_min > self.u_max or self.v_min > self.v_max:
            raise ValueError(
                f"expected u_min <= u_max and v_min <= v_max but found u in [{u_min}, {u_max}], "
                f"v in [{v_min}, {v_max}]"
            )
        self.horizon, self.input_term = int(horizon), input_term
        self.A, self.B, self.C = A, B, C
        self._psi_shape = (n,)
        h = self.horizon

        # Prediction matrices, k = 1..H: V = phi_v psi0 + gamma_v u (+ offset); same for Vbar.
        powers = [np.eye(n)]
        for _ in range(h):
            powers.append(A @ powers[-1])
        self.phi_v = np.array([C[0] @ powers[k] for k in range(1, h + 1)])
        self.phi_n = np.array([C[1] @ powers[k] for k in range(1, h + 1)])
        markov_v = np.array([C[0] @ powers[k] @ B[:, 0] for k in range(h)])
        markov_n = np.array([C[1] @ powers[k] @ B[:, 0] for k in range(h)])
        rows, cols = np.tril_indices(h)
        self.gamma_v, self.gamma_n = np.zeros((h, h)), np.zeros((h, h))
        self.gamma_v[rows, cols] = markov_v[rows - cols]
        self.gamma_n[rows, cols] = markov_n[rows - cols]
        self._gamma_d = self.gamma_v - self.gamma_n
        self._phi_d = self.phi_v - self.phi_n
        # Input term e = E u - e0: E = I, or first differences for "delta_u".
        self._E = np.eye(h) - (np.eye(h, k=-1) if input_term == "delta_u" else 0.0)
        self._tracking_grad = 2.0 * self.q_weight * self.gamma_v.T  # (H, H), times (V - V_ref)

        # Fixed sparsity of P: dense upper triangle of the u block, diagonal slack block.
        iu_r, iu_c = np.triu_indices(h)
        order = np.lexsort((iu_r, iu_c))  # CSC order: by column, then row
        self._pu_rows, self._pu_cols = iu_r[order], iu_c[order]
        nnz_u = len(self._pu_rows)
        self._px = np.concatenate([np.zeros(nnz_u), np.full(h, 2.0 * self.slack_weight)])
        indptr = np.concatenate([np.cumsum(np.r_[0, np.arange(1, h + 1)]), nnz_u + np.arange(1, h + 1)])
        indices = np.concatenate([self._pu_rows, np.arange(h, 2 * h)])
        self._p_nnz_u = nnz_u
        self._set_degree_values(_finite_scalar(degree, "degree", 0.0))
        P = sp.csc_matrix((self._px.copy(), indices, indptr), shape=(2 * h, 2 * h))

        eye, zero = sp.identity(h, format="csc"), sp.csc_matrix((h, h))
        gv = sp.csc_matrix(self.gamma_v)
        Acon = sp.vstack(
            [sp.hstack([eye, zero]), sp.hstack([gv, eye]), sp.hstack([gv, -eye]), sp.hstack([zero, eye])],
            format="csc",
        )
        self._q = np.concatenate([np.zeros(h), np.full(h, self.slack_linear_weight)])
        self._l = np.concatenate([np.full(h, self.u_min), np.zeros(h), np.full(h, -_INF), np.zeros(h)])
        self._u = np.concatenate([np.full(h, self.u_max), np.full(h, _INF), np.zeros(h), np.full(h, _INF)])
        # The entries that change each step, as views that np.dot can write into.
        self._q_u, self._l_v, self._u_v = self._q[:h], self._l[h : 2 * h], self._u[2 * h : 3 * h]
        # solve_fast's bounds: v_min - (phi_v psi0 + offset) and v_max - (...), as maps of d.
        bound = np.zeros((h, n + _D_SIZE))
        bound[:, :n], bound[:, n + _D_OFFSET] = -self.phi_v, -1.0
        self._map_l, self._map_u = bound.copy(), bound
        self._map_l[:, n + _D_ONE], self._map_u[:, n + _D_ONE] = self.v_min, self.v_max
        self._data = np.zeros(n + _D_SIZE)
        self._data[n + _D_ONE] = 1.0

        settings: dict[str, Any] = dict(
            verbose=False, warm_starting=True, polishing=bool(polishing), eps_abs=eps_abs, eps_rel=eps_rel
        )
        if osqp_settings:
            known = _osqp_setting_names()
            for key, value in osqp_settings.items():
                if key not in known:
                    raise ValueError(f"unknown OSQP setting {key!r}{did_you_mean(key, known)}")
                settings[key] = value
        self._prob = osqp.OSQP()
        self._prob.setup(P, self._q, Acon, self._l, self._u, **settings)
        self._nan_u = np.full(h, np.nan)
        # osqp's solver object (osqp >= 1.0 keeps it as ``_solver``); without it, the public wrapper.
        low = getattr(self._prob, "_solver", None) if direct else None
        self._low = low if all(hasattr(low, a) for a in ("update_data_vec", "solve", "info", "solution")) else None
        if self._low is not None:
            # Views of the solver's own info and solution structs: they read the values of the
            # latest solve (tests compare every step with the public wrapper's results).
            self._info, self._solution = self._low.info, self._low.solution
        ext = self._prob.ext
        self._solved = int(ext.OSQP_SOLVED)
        self._ok_values = (self._solved, int(ext.OSQP_SOLVED_INACCURATE))

    # ------------------------------------------------------------------ cost
    def _set_degree_values(self, degree: float) -> None:
        self.degree = degree
        cw = self.s_weight * degree**2
        p_uu = 2.0 * (
            self.q_weight * self.gamma_v.T @ self.gamma_v
            + self.r_weight * self._E.T @ self._E
            + cw * self._gamma_d.T @ self._gamma_d
        )
        self._p_uu = p_uu
        self._px[: self._p_nnz_u] = p_uu[self._pu_rows, self._pu_cols]
        self._consensus_grad = 2.0 * cw * self._gamma_d.T  # (H, H), times (V - Vbar)
        # The gradient is affine in the data; fold the matrices so a solve does two mat-vecs.
        self._grad_psi = self._tracking_grad @ self.phi_v + self._consensus_grad @ self._phi_d
        self._grad_track_1 = self._tracking_grad.sum(axis=1)
        self._grad_cons_1 = self._consensus_grad.sum(axis=1)
        self._stacked = np.vstack([self._grad_psi, self.phi_v])
        # solve_fast's gradient as a map of d = [psi0, offset, offset_n, v_ref, u_prev, u_target, 1].
        n, h = self._psi_shape[0], self.horizon
        grad_map = np.zeros((h, n + _D_SIZE))
        grad_map[:, :n] = self._grad_psi
        grad_map[:, n + _D_OFFSET] = self._grad_track_1 + self._grad_cons_1
        grad_map[:, n + _D_OFFSET_N] = -self._grad_cons_1
        grad_map[:, n + _D_V_REF] = -self._grad_track_1
        if self.input_term == "delta_u":
            grad_map[0, n + _D_U_PREV] = -2.0 * self.r_weight
        elif self.input_term == "u_minus_target":
            grad_map[:, n + _D_U_TARGET] = -2.0 * self.r_weight
        self._map_q = grad_map

    def set_degree(self, degree: float) -> None:
        """Change the inverter's degree (the communication graph changed); keeps P's pattern."""
        self._set_degree_values(_finite_scalar(degree, "degree", 0.0))
        self._prob.update(Px=self._px)

    def _linear_term(
        self, psi0: np.ndarray, v_ref: Any, u_prev: float, offset: Any, offset_n: Any, u_target: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gradient of the cost in u at u = 0 ``(H,)`` and the free voltage response ``(H,)``."""
        psi0 = np.asarray(psi0, dtype=float)
        if psi0.shape != self._psi_shape:
            raise ValueError(f"expected psi0 of shape {self._psi_shape} but found {psi0.shape}")
        h = self.horizon
        stacked = self._stacked @ psi0  # one mat-vec: [gradient part; free voltage response]
        grad, v_free = stacked[:h], stacked[h:]
        if type(v_ref) in _SCALARS and type(offset) in _SCALARS and type(offset_n) in _SCALARS:
            grad += self._grad_track_1 * (offset - v_ref) + self._grad_cons_1 * (offset - offset_n)
        else:
            off = np.broadcast_to(np.asarray(offset, dtype=float), (h,))
            grad += self._tracking_grad @ (off - np.broadcast_to(v_ref, (h,)))
            grad += self._consensus_grad @ (off - np.broadcast_to(offset_n, (h,)))
        v_free += offset
        if self.input_term == "delta_u":
            grad[0] -= 2.0 * self.r_weight * float(u_prev)
        elif self.input_term == "u_minus_target":
            grad -= 2.0 * self.r_weight * float(u_target)
        return grad, v_free

    # ----------------------------------------------------------------- solve
    def solve(
        self,
        psi0: np.ndarray,
        v_ref: float | np.ndarray,
        u_prev: float,
        offset: float | np.ndarray = 0.0,
        u_target: float = 0.0,
        offset_n: float | np.ndarray = 0.0,
    ) -> QpResult:
        """Solve for the inputs over the horizon.

        Args:
            psi0: lifted current state ``(n_lift,)``.
            v_ref: voltage reference (V), scalar or ``(H,)`` for steps ``k = 1..H``.
            u_prev: last applied input (V), used by ``"delta_u"``.
            offset, offset_n: output-disturbance estimates added to the predicted ``V_i`` and
                ``Vbar`` (V), scalar or ``(H,)``.
            u_target: steady input target (V), used by ``"u_minus_target"``.

        Never raises on solver failure: returns ``ok=False`` with the status, and ``u`` all nan.
        """
        grad, v_free = self._linear_term(psi0, v_ref, u_prev, offset, offset_n, u_target)
        if not math.isfinite(float(grad.sum()) + float(v_free.sum())):  # nan/inf anywhere
            return QpResult(self._nan_u.copy(), "non-finite problem data", False, 0.0, 0)
        self._q_u[:] = grad
        self._l_v[:] = self.v_min - v_free
        self._u_v[:] = self.v_max - v_free
        return self._solve_loaded()

    def solve_fast(self, psi0: Sequence[float], v_ref: float, u_prev: float, offset: float = 0.0,
                   offset_n: float = 0.0, u_target: float = 0.0) -> QpResult:
        """:meth:`solve` for scalar data and a trusted caller: the controller's per-step call.

        ``psi0`` is any sequence of ``n_lift`` floats (a list will do); its length and the types
        are not checked. The answer equals :meth:`solve`'s up to floating-point rounding of the
        data (the linear term is summed in another order), so within OSQP's tolerance.
        Non-finite data (a nan or inf anywhere in ``d``) are reported as ``"non-finite problem
        data"``, like :meth:`solve` does.
        """
        # a nan or inf anywhere makes the sum non-finite (inf - inf is nan)
        if not math.isfinite(sum(psi0) + offset + offset_n + v_ref + u_prev + u_target):
            return QpResult(self._nan_u.copy(), "non-finite problem data", False, 0.0, 0)
        d = self._data
        d[:-1] = (*psi0, offset, offset_n, v_ref, u_prev, u_target)  # the order of the _D_ positions
        np.dot(self._map_q, d, out=self._q_u)
        np.dot(self._map_l, d, out=self._l_v)
        np.dot(self._map_u, d, out=self._u_v)
        return self._solve_loaded()

    def _solve_loaded(self) -> QpResult:
        """Hand the current ``q``, ``l``, ``u`` to OSQP and solve (warm-started)."""
        h, low = self.horizon, self._low
        if low is None:
            self._prob.update(q=self._q, l=self._l, u=self._u)
            res = self._prob.solve(raise_error=False)
            info, ok = res.info, res.info.status in _OK_STATUSES
            x = res.x
        else:
            code = low.update_data_vec(self._q, self._l, self._u)
            if code:
                return QpResult(self._nan_u.copy(), f"OSQP update_data_vec error {code}", False, 0.0, 0)
            low.solve()
            info = self._info
            value = info.status_val
            if value == self._solved:  # the common case, without reading the status string
                return QpResult(self._solution.x[:h], "solved", True, info.solve_time, info.iter)
            ok = value in self._ok_values
            x = self._solution.x if ok else None  # a fresh array on every read
        u = x[:h] if ok else self._nan_u.copy()
        return QpResult(u, info.status, ok, info.solve_time, info.iter)

    def closed_form(
        self,
        psi0: np.ndarray,
        v_ref: float | np.ndarray,
        u_prev: float,
        offset: float | np.ndarray = 0.0,
        u_target: float = 0.0,
        offset_n: float | np.ndarray = 0.0,
    ) -> np.ndarray:
        """Unconstrained minimiser ``(H,)`` (V) with zero slacks: ``-P_uu^+ q_u`` (numpy)."""
        grad, _ = self._linear_term(psi0, v_ref, u_prev, offset, offset_n, u_target)
        return -np.linalg.lstsq(self._p_uu, grad, rcond=None)[0]

    def trajectory_cost(self, v, vbar, u, v_ref: float, u_prev: float = 0.0, u_target: float = 0.0) -> float:
        """The objective of this QP at given trajectories, the slacks at their optimum.

        ``v``, ``vbar``: (H,) V_k and Vbar_k for k = 1..H (V), taken as given (not predicted by
        the model); ``u``: (H,) inputs u_0..u_{H-1} (V); ``v_ref``, ``u_prev``, ``u_target`` as
        in :meth:`solve`. The slack of step k is the box violation max(0, v_min - V_k,
        V_k - v_max), the least the constraints allow (the slack terms grow with s >= 0). At
        the model's own predictions it is the QP's objective (1/2 z^T P z + q^T z) plus a
        constant independent of z.
        """
        h = self.horizon
        v, vbar, u = (np.asarray(x, dtype=float).reshape(-1) for x in (v, vbar, u))
        if not v.shape == vbar.shape == u.shape == (h,):
            raise ValueError(f"expected v, vbar and u of shape ({h},) (the horizon) but found "
                             f"{v.shape}, {vbar.shape} and {u.shape}")
        e = self._E @ u
        if self.input_term == "delta_u":
            e[0] -= float(u_prev)
        elif self.input_term == "u_minus_target":
            e -= float(u_target)
        slack = np.maximum(0.0, np.maximum(self.v_min - v, v - self.v_max))
        return float(self.q_weight * ((v - v_ref) ** 2).sum() + self.r_weight * (e**2).sum()
                     + self.s_weight * ((self.degree * (v - vbar)) ** 2).sum()
                     + self.slack_weight * (slack**2).sum() + self.slack_linear_weight * slack.sum())

    def predict_voltage(self, psi0: np.ndarray, u: np.ndarray, offset: float | np.ndarray = 0.0) -> np.ndarray:
        """Predicted ``V_k`` for ``k = 1..H`` (V) under inputs ``u`` ``(H,)``."""
        return self.phi_v @ np.asarray(psi0, dtype=float) + self.gamma_v @ np.asarray(u, dtype=float) + offset

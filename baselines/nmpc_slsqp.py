"""The NMPC's SciPy back end: SLSQP with exact complex-step gradients (no CasADi needed).

The same problem as :mod:`baselines.nmpc_casadi` (a :class:`baselines.nmpc.NmpcProblem`), solved
by :func:`scipy.optimize.minimize` with ``method="SLSQP"`` over z = [u, s]: the box as nonlinear
inequality constraints with exact Jacobians, rho s^2 in the cost. The model is
:func:`mg_envs.sim.physics.voltage_only_rate` on numpy arrays. Its Jacobian dV_k/du_m comes from
one batched rollout with a complex step on each input (the rate is polynomial in V and u, hence
analytic: the derivative is exact to rounding). The inputs are scaled by the Gauss-Newton
curvature at the warm start, so that the quasi-Newton Hessian starts near the true one.

Time it with ``OPENBLAS_NUM_THREADS=1``: scipy's SLSQP slows down several-fold when OpenBLAS
threads compete for busy cores, which is not the solver's cost.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.optimize import minimize

from mg_envs.errors import did_you_mean
from mg_envs.sim.physics import voltage_only_rate
from mg_envs.policy import NominalModel

INTEGRATORS = ("rk4", "euler")
_STEP = 1e-20  # complex step: the derivative is exact to rounding for any step this small


def objective(problem, v, vbar, e, slack, degree, sumsq, total):
    """The NMPC's objective, for numpy arrays or CasADi symbols alike (both back ends use it).

    ``Q sum (V_k - V_ref)^2 + R sum e_k^2 + S sum (d (V_k - Vbar_k))^2 + rho sum s_k^2 + rho_1 sum s_k``
    with ``v``, ``vbar``, ``e``, ``slack`` over k = 1..H, ``degree`` d, the weights of
    ``problem`` (:class:`baselines.nmpc.NmpcProblem`); ``sumsq`` and ``total`` are the sum of
    squares and the sum of the array type at hand.
    """
    p = problem
    return (p.q_weight * sumsq(v - p.v_ref_v) + p.r_weight * sumsq(e) + p.s_weight * sumsq(degree * (v - vbar))
            + p.slack_weight * sumsq(slack) + p.slack_linear_weight * total(slack))


def input_term(problem, u, u_prev):
    """e_k (k = 1..H) of numpy inputs ``u``: u_{k-1} - u_{k-2} (u_{-1} = ``u_prev``) for
    ``"delta_u"``, u_{k-1} for ``"u"``."""
    u = np.asarray(u, dtype=float)
    return u - np.concatenate([[float(u_prev)], u[:-1]]) if problem.input_term == "delta_u" else u


def _sumsq(x) -> float:
    return float((x**2).sum())


def trajectory_cost(problem, v, vbar, u, u_prev: float, degree: float) -> float:
    """:func:`objective` at given numpy trajectories (V; (H,) each), the slacks at their optimum,
    the box violation max(0, v_min - V_k, V_k - v_max)."""
    v, vbar, u = (np.asarray(x, dtype=float).reshape(-1) for x in (v, vbar, u))
    h = problem.horizon
    if not v.shape == vbar.shape == u.shape == (h,):
        raise ValueError(f"expected v, vbar and u of shape ({h},) (the horizon) but found "
                         f"{v.shape}, {vbar.shape} and {u.shape}")
    slack = np.maximum(0.0, np.maximum(problem.v_min_v - v, v - problem.v_max_v))
    return float(objective(problem, v, vbar, input_term(problem, u, u_prev), slack, degree, _sumsq, np.sum))


def predict_voltages(model: NominalModel, v_v, u_v, control_period_s: float, *, integrator: str = "rk4",
                     substeps: int = 1, evolve=None) -> np.ndarray:
    """Voltages (V) predicted by the voltage-only nominal model, ``substeps`` integrator steps per period.

    Args:
        model: the nominal network (g, b, params).
        v_v: (batch, n_inv) voltages at step 0 (V); real, or complex for complex-step derivatives.
        u_v: (batch, H, n_inv) inputs (V), each held over one control period.
        control_period_s: T_s (s).
        integrator: ``"rk4"`` or ``"euler"``.
        substeps: integrator steps per control period.
        evolve: (n_inv,) bool, the voltages that follow the model; the others are held at
            their step-0 values. Default: all evolve.

    Returns:
        (batch, H, n_inv) voltages at steps 1..H.
    """
    v = np.asarray(v_v)
    u_v = np.asarray(u_v)
    if v.ndim != 2 or u_v.ndim != 3 or u_v.shape[0] != v.shape[0] or u_v.shape[2] != v.shape[1]:
        raise ValueError(f"expected v_v (batch, n_inv) and u_v (batch, H, n_inv) but found {v.shape} and {u_v.shape}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator={integrator!r}{did_you_mean(integrator, INTEGRATORS)}; "
                         f"expected one of {INTEGRATORS}")
    g, b = model.g[None], model.b[None]
    mask = 1.0 if evolve is None else np.asarray(evolve, dtype=float)
    h = float(control_period_s) / int(substeps)

    def rate(x, u):
        return mask * voltage_only_rate(x, u, g, b, model.params)

    out = []
    for k in range(u_v.shape[1]):
        u = u_v[:, k]
        for _ in range(int(substeps)):
            k1 = rate(v, u)
            if integrator == "euler":
                v = v + h * k1
                continue
            k2 = rate(v + 0.5 * h * k1, u)
            k3 = rate(v + 0.5 * h * k2, u)
            k4 = rate(v + h * k3, u)
            v = v + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out.append(v)
    return np.stack(out, axis=1)


class SlsqpNlp:
    """One inverter's NMPC problem solved by SciPy's SLSQP; same interface as ``CasadiNlp``.

    Args:
        problem: the inverter's :class:`baselines.nmpc.NmpcProblem`.
        max_iter: SLSQP's iteration limit (reaching it is a failure).

    Attributes:
        last_solver_time_s: wall time of the last optimisation (scaling and ``minimize`` with
            their model rollouts), s.
        last_nfev: model rollouts of the last solve.
    """

    method = "slsqp"

    def __init__(self, problem, max_iter: int = 100):
        self.problem = problem
        self.max_iter = int(max_iter)
        n = problem.n_inv
        self._evolve = np.arange(n) == problem.index
        H = problem.horizon
        # input term e = E u - e0: first differences for "delta_u", the inputs themselves for "u"
        self._E = np.eye(H) - (np.eye(H, k=-1) if problem.input_term == "delta_u" else 0.0)
        self._ete_diag = (self._E**2).sum(axis=0)
        self._cache = None
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (zero inputs)."""
        self._z = np.zeros(2 * self.problem.horizon)
        self.predicted_next = np.nan
        self.last_solver_time_s = np.nan
        self.last_nfev = 0

    def hold(self, u_v: float) -> None:
        """After a failure: warm-start the next solve from holding ``u_v`` (V)."""
        H = self.problem.horizon
        self._z = np.concatenate([np.full(H, u_v), np.zeros(H)])

    def _initial(self, v_own, v_others, dtype=float) -> np.ndarray:
        x = np.full(self.problem.n_inv, v_others, dtype=dtype)
        x[self.problem.index] = v_own
        return x

    def predict(self, v_own: float, v_others: float, u_seq) -> np.ndarray:
        """(H,) own voltages V_1..V_H (V) under the inputs ``u_seq`` (V), no disturbance estimate."""
        p, i = self.problem, self.problem.index
        u_seq = np.asarray(u_seq, dtype=float).reshape(-1)
        u = np.zeros((1, len(u_seq), p.n_inv))
        u[0, :, i] = u_seq
        return predict_voltages(p.model, self._initial(v_own, v_others)[None], u, p.control_period_s,
                                integrator=p.integrator, substeps=p.substeps, evolve=self._evolve)[0, :, i]

    def predict_next(self, v_own: float, v_others: float, u_own: float) -> float:
        """V_i one control period ahead (V) under the model, without the disturbance estimate."""
        return float(self.predict(v_own, v_others, [u_own])[0])

    def _rollout(self, u_seq, x0):
        """Own voltages (H,) (V) at steps 1..H and their Jacobian jac[k, m] = dV_{k+1}/du_m.

        Row m of one batched rollout carries a complex step on u_m. The last result is cached:
        the solver asks for the cost and the constraints at the same point.
        """
        key = u_seq.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        p, i = self.problem, self.problem.index
        H = p.horizon
        u = np.zeros((H, H, p.n_inv), dtype=complex)
        u[:, :, i] = u_seq
        u[np.arange(H), np.arange(H), i] += 1j * _STEP
        traj = predict_voltages(p.model, np.tile(x0.astype(complex), (H, 1)), u, p.control_period_s,
                                integrator=p.integrator, substeps=p.substeps, evolve=self._evolve)[:, :, i]
        v = traj[0].real  # the imaginary step changes the real part by O(step^2) only
        jac = traj.imag.T / _STEP
        self._cache = (key, v, jac)
        self.last_nfev += 1
        return v, jac

    def trajectory_cost(self, v, vbar, u, u_prev: float, degree: float) -> float:
        """The objective at given trajectories (:func:`trajectory_cost`)."""
        return trajectory_cost(self.problem, v, vbar, u, u_prev, degree)

    def stage_cost(self, u_seq, params):
        """The cost without the slack terms (u in V), its gradient and Gauss-Newton Hessian diagonal in u."""
        p = self.problem
        v_own, vbar, degree, u_prev, d_v, d_n = params
        v, jac = self._rollout(u_seq, self._initial(v_own, vbar))
        v = v + d_v
        e = input_term(p, u_seq, u_prev)
        vbar_k = np.full(p.horizon, vbar + d_n)  # the neighbour mean over the horizon
        lv = degree * (v - vbar_k)
        q, r, s = p.q_weight, p.r_weight, p.s_weight
        cost = objective(p, v, vbar_k, e, np.zeros(0), degree, _sumsq, np.sum)
        grad = jac.T @ (2.0 * (q * (v - p.v_ref_v) + s * degree * lv)) + 2.0 * r * (self._E.T @ e)
        hess_diag = 2.0 * (r * self._ete_diag + (q + s * degree**2) * (jac**2).sum(axis=0))
        return float(cost), grad, hess_diag

    def solve(self, params) -> np.ndarray | None:
        """The optimal z = [u, s] (2H,) (V) warm-started from the last inputs shifted by one step, or None.

        ``params`` is [V_i, Vbar_i, degree, u_prev, d_v, d_n]; the warm start's slacks are the
        box violation at its inputs. A failed solve (SLSQP did not converge, a non-finite result)
        returns None and leaves the warm start unchanged.
        """
        t0 = time.perf_counter()
        self._cache = None
        self.last_nfev = 0
        params = np.asarray(params, dtype=float)
        H = self.problem.horizon
        try:
            z = self._solve(params, np.append(self._z[1:H], self._z[H - 1]))
        finally:
            self.last_solver_time_s = time.perf_counter() - t0
        if z is not None:
            self._z = z
            self.predicted_next = self.predict_next(params[0], params[1], float(z[0]))
        return z

    def _solve(self, params, u0):
        p = self.problem
        H = p.horizon
        lo, hi = p.v_min_v, p.v_max_v
        rho, rho_lin = p.slack_weight, p.slack_linear_weight
        v_own, vbar, d_v = params[0], params[1], params[4]
        x0 = self._initial(v_own, vbar)
        u0 = np.clip(u0, -p.u_max_v, p.u_max_v)
        v0 = self._rollout(u0, x0)[0] + d_v
        # A quasi-Newton method starts from the identity: scale u so that the curvature is about 1.
        scale = np.sqrt(np.maximum(self.stage_cost(u0, params)[2], 1e-6))  # Q = R = S = 0 leaves only the box
        s_scale = math.sqrt(2.0 * rho)
        start = np.concatenate([u0 * scale, np.maximum(np.maximum(lo - v0, v0 - hi), 0.0) * s_scale])

        def fun(x):
            u, sl = x[:H] / scale, x[H:] / s_scale
            cost, grad, _ = self.stage_cost(u, params)
            cost += rho * (sl**2).sum() + rho_lin * sl.sum()
            return cost, np.concatenate([grad / scale, (2.0 * rho * sl + rho_lin) / s_scale])

        def box(x):
            u, sl = x[:H] / scale, x[H:] / s_scale
            v = self._rollout(u, x0)[0] + d_v
            return np.concatenate([v + sl - lo, hi + sl - v])

        def box_jac(x):
            jac = self._rollout(x[:H] / scale, x0)[1]
            ju, eye = jac / scale, np.eye(H) / s_scale
            return np.block([[ju, eye], [-ju, eye]])

        bounds = list(zip(-p.u_max_v * scale, p.u_max_v * scale)) + [(0.0, None)] * H
        res = minimize(fun, start, jac=True, method="SLSQP", bounds=bounds,
                       constraints=[{"type": "ineq", "fun": box, "jac": box_jac}], options={"maxiter": self.max_iter})
        z = np.concatenate([res.x[:H] / scale, res.x[H:] / s_scale])
        if not (res.success and np.all(np.isfinite(z))):
            return None
        z[:H] = np.clip(z[:H], -p.u_max_v, p.u_max_v)
        return z

"""Nonlinear MPC, the paper's comparison baseline: one nonlinear program per inverter.

Each inverter optimises its own input sequence u_0..u_{H-1} (V) over the horizon H_p::

    min  sum_{k=1..H} Q (V_k - V_ref)^2 + R u_{k-1}^2 + S ((L V)_i,k)^2 + rho s_k^2
    s.t. V_{k+1} = F(V_k, u_k),   -u_max <= u_k <= u_max,
         v_min - s_k <= V_k <= v_max + s_k,   s_k >= 0          (the soft voltage box)

**Prediction model F.** The paper's voltage-only equation (eq. ``discreteformmain``) on the
nominal Kron-reduced network: dV/dt is :func:`mg_envs.physics.droop_rhs` with ``phasor=False``
(angles held at zero, Q_i = -V_i sum_j V_j B_ij), called, not copied. It is integrated over one
control period by ``integrator="rk4"`` (default: one classical RK4 step) or ``"euler"`` (one
explicit Euler step, the paper's discrete form; four times cheaper). Both keep the equilibria of
the ODE, so the predicted steady state does not depend on T_s; RK4 also gets the transient right
up to T_s ~ tau (the paper's T_s = tau = 0.1 s), where Euler predicts a one-step jump past the
equilibrium (its factor 1 - T_s/tau (1 + n dQ/dV) is about -0.1 there). Measured one-step error
against the plant (physics="paper", flat start, random inputs up to +-3.4 V, all voltages
known): RK4 4e-7 V at T_s = 0.01 s and 0.06 V at 0.1 s; Euler 0.02 V and 2.1 V (of a 3.3 V step).

**What a local controller knows.** Its own observation only: V_i, the neighbours' mean voltage
Vbar_i and its degree. The nominal model needs all voltages, so every other voltage is
estimated as Vbar_i. With ``others="hold"`` (default) they are held constant over the horizon:
the other inverters run the same controller and, near the operating point all of them are
steering to, stay where they are; the estimate is exact at a consensus (all voltages equal).
``others="droop"`` predicts them with the same model under zero input instead: every
controller then expects its neighbours to drift towards the droop equilibrium, which their own
controllers prevent. (On the shipped scenarios the two differ by less than 0.01 % of V_ref.)

**Solver.** :func:`scipy.optimize.minimize`. ``method="SLSQP"`` (default) takes (u, s) as
variables, the box as nonlinear inequality constraints with exact Jacobians and rho s^2 in the
cost, so the objective stays smooth and the SQP converges in 2-4 model rollouts. ``"L-BFGS-B"``
minimises the same function of u with rho (box violation)^2 as a penalty (non-smooth curvature
at the box edge: more iterations). The inputs are scaled by the Gauss-Newton curvature at the
warm start, the previous solution shifted by one step. Gradients are exact: the H sensitivity
rollouts are one batched call of the physics with a complex step on each input (``droop_rhs``
is polynomial in V and u, hence analytic). ``last_solver_time_s`` times the optimisation only
(scaling and ``minimize``, with their model rollouts); ``last_nfev`` counts the rollouts.
A failed solve (no convergence within ``maxiter``, non-finite result, numerical error) holds the
last input and is counted in ``n_failures``; it never raises. On ``nmpc_compare`` (H = 10) the
median solve takes about 6.5 ms per inverter with RK4 and 1.7 ms with Euler (2 cores). Time it
with ``OPENBLAS_NUM_THREADS=1``: scipy's C SLSQP and L-BFGS-B slow down several-fold when
OpenBLAS threads compete for busy cores (scipy issues 22438, 23161), which is not the solver's cost.

**Settings.** ``horizon``, ``q_weight``, ``r_weight``, ``s_weight``, ``v_min_v``, ``v_max_v``:
an explicit argument wins; one left at None takes the scenario's ``controller`` block (e.g.
``nmpc_compare``: H = 10, Q = R = 1, box 170-171 V); a setting in neither takes the default
(H = 10, Q = R = 1, S = 0, box 0.95-1.05 V_ref). Keys of the block that are not NMPC settings
belong to other controllers and are ignored.

With R u^2 in the cost (the paper's formulation) the controller trades voltage error against
input, so it leaves a steady offset, smaller than droop's.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.optimize import minimize

from mg_envs.errors import did_you_mean
from mg_envs.physics import droop_rhs
from mg_envs.policy import DistributedPolicy, NominalModel, PolicyContext

#: The NMPC settings a scenario's ``controller`` block may carry, and their defaults.
SETTINGS = ("horizon", "q_weight", "r_weight", "s_weight", "v_min_v", "v_max_v")
DEFAULTS = {"horizon": 10, "q_weight": 1.0, "r_weight": 1.0, "s_weight": 0.0}
OTHERS = ("hold", "droop")
METHODS = ("SLSQP", "L-BFGS-B")
INTEGRATORS = ("rk4", "euler")
_STEP = 1e-20  # complex step: the derivative is exact to rounding for any step this small


def predict_voltages(model: NominalModel, v_v, u_v, control_period_s: float, *, integrator: str = "rk4",
                     evolve=None) -> np.ndarray:
    """Voltages (V) predicted by the voltage-only nominal model, one integrator step per period.

    Args:
        model: the nominal network (g, b, params).
        v_v: (batch, n_inv) voltages at step 0 (V); real, or complex for complex-step derivatives.
        u_v: (batch, H, n_inv) inputs (V), each held over one control period.
        control_period_s: T_s (s).
        integrator: ``"rk4"`` or ``"euler"``.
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
    ones, zeros = np.ones(v.shape), np.zeros(v.shape)
    mask = 1.0 if evolve is None else np.asarray(evolve, dtype=float)
    h = float(control_period_s)

    def rate(x, u):
        return mask * droop_rhs(ones, zeros, zeros, x, u, g, b, model.params, phasor=False)[3]

    out = []
    for k in range(u_v.shape[1]):
        u = u_v[:, k]
        k1 = rate(v, u)
        if integrator == "euler":
            v = v + h * k1
        else:
            k2 = rate(v + 0.5 * h * k1, u)
            k3 = rate(v + 0.5 * h * k2, u)
            k4 = rate(v + h * k3, u)
            v = v + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out.append(v)
    return np.stack(out, axis=1)


def _check_settings(where: str, horizon=None, q_weight=None, r_weight=None, s_weight=None, v_min_v=None,
                    v_max_v=None) -> None:
    """Raise ValueError for a setting that is given (not None) and invalid."""
    if horizon is not None and not (isinstance(horizon, (int, np.integer)) and not isinstance(horizon, bool)
                                    and horizon >= 1):
        raise ValueError(f"{where}: horizon={horizon!r}; expected an integer >= 1 (prediction steps H_p)")
    for name, w in (("q_weight", q_weight), ("r_weight", r_weight), ("s_weight", s_weight)):
        if w is not None and not (isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w)
                                  and w >= 0):
            raise ValueError(f"{where}: {name}={w!r}; expected a finite weight >= 0")
    for name, x in (("v_min_v", v_min_v), ("v_max_v", v_max_v)):
        if x is not None and not (isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                  and x > 0):
            raise ValueError(f"{where}: {name}={x!r}; expected a positive voltage (V) or None")
    if v_min_v is not None and v_max_v is not None and not v_min_v < v_max_v:
        raise ValueError(f"{where}: v_min_v={v_min_v!r} >= v_max_v={v_max_v!r}; expected v_min_v < v_max_v")


class NmpcController:
    """One inverter's nonlinear MPC (see the module docstring).

    Args:
        horizon: H_p (steps); None: the scenario's, else 10.
        q_weight, r_weight, s_weight: Q, R, S of the cost; None: the scenario's, else 1, 1, 0.
        v_min_v, v_max_v: the soft voltage box (V); None: the scenario's, else 0.95 / 1.05 V_ref.
        box_weight: rho (1/V^2), the penalty on the box slack (the Koopman QP's slack weight).
        others: ``"hold"`` or ``"droop"``: how the other inverters' voltages are predicted.
        integrator: ``"rk4"`` or ``"euler"``, one step per control period.
        method: ``"SLSQP"`` or ``"L-BFGS-B"``.
        maxiter: iteration limit of the solver (reaching it counts as a failure).
    """

    def __init__(self, horizon: int | None = None, *, q_weight: float | None = None,
                 r_weight: float | None = None, s_weight: float | None = None, v_min_v: float | None = None,
                 v_max_v: float | None = None, box_weight: float = 1e4, others: str = "hold",
                 integrator: str = "rk4", method: str = "SLSQP", maxiter: int = 100):
        self.given = dict(horizon=horizon, q_weight=q_weight, r_weight=r_weight, s_weight=s_weight,
                          v_min_v=v_min_v, v_max_v=v_max_v)
        _check_settings("nmpc", **self.given)
        for name, value, choices in (("others", others, OTHERS), ("integrator", integrator, INTEGRATORS),
                                     ("method", method, METHODS)):
            if value not in choices:
                raise ValueError(f"nmpc: {name}={value!r}{did_you_mean(str(value), choices)}; "
                                 f"expected one of {choices}")
        if not (isinstance(box_weight, (int, float)) and math.isfinite(box_weight) and box_weight > 0):
            raise ValueError(f"nmpc: box_weight={box_weight!r}; expected a positive penalty weight (1/V^2)")
        if not (isinstance(maxiter, (int, np.integer)) and not isinstance(maxiter, bool) and maxiter >= 1):
            raise ValueError(f"nmpc: maxiter={maxiter!r}; expected an integer >= 1")
        self.box_weight = float(box_weight)
        self.others = others
        self.integrator = integrator
        self.method = method
        self.maxiter = int(maxiter)
        self.n_failures = 0
        self.last_solver_time_s = np.nan
        self.last_nfev = 0

    def settings(self, context: PolicyContext, index: int = 0) -> dict:
        """The resolved settings: explicit argument, else the scenario's block, else the default."""
        block = dict(getattr(context.scenario, "controller", None) or {})
        out = {}
        for key in SETTINGS:
            value = self.given[key]
            if value is None:
                value = block.get(key)
            if value is None:
                value = DEFAULTS.get(key)
            out[key] = value
        _check_settings(f"nmpc (settings from scenario {context.scenario.name!r})", **out)
        v_ref = float(context.v_ref_v[index])
        out["v_min_v"] = 0.95 * v_ref if out["v_min_v"] is None else float(out["v_min_v"])
        out["v_max_v"] = 1.05 * v_ref if out["v_max_v"] is None else float(out["v_max_v"])
        return out

    def reset(self, context: PolicyContext, index: int) -> None:
        if context.model is None:
            raise ValueError("nmpc needs the nominal network model but the context has none; run it with "
                             "rollout(...) (it honours needs_model) or make_context(env, with_model=True)")
        n = context.n_agents
        if context.model.g.shape != (n, n):
            raise ValueError(f"nmpc: expected a nominal model of shape ({n}, {n}) for {n} inverters "
                             f"but found {context.model.g.shape}")
        s = self.settings(context, index)
        self.horizon = int(s["horizon"])
        self.weights = (float(s["q_weight"]), float(s["r_weight"]), float(s["s_weight"]))
        self.box = (s["v_min_v"], s["v_max_v"])
        self.model = context.model
        self.index = index
        self.spec = context.obs_spec
        self.dt = context.control_period_s
        self.v_ref = float(context.v_ref_v[index])
        self.u_max = float(context.u_max_v[index])
        self.evolve = np.arange(n) == index if self.others == "hold" else None
        self.plan = np.zeros(self.horizon)
        self.u_v = 0.0
        self.n_failures = 0
        self.last_solver_time_s = np.nan
        self.last_nfev = 0
        self._cache = None

    def voltages_now(self, observation) -> tuple[np.ndarray, float, float]:
        """(the (n_inv,) voltages as this controller estimates them (V), Vbar_i (V), degree)."""
        phys = self.spec.decode(observation, self.index)
        vbar = float(phys["v_nbr"])
        v_all = np.full(self.model.g.shape[0], vbar)
        v_all[self.index] = float(phys["v"])
        return v_all, vbar, float(phys["degree"])

    def predict(self, v_all, u_seq) -> np.ndarray:
        """(H,) own voltages (V) predicted from the (n_inv,) voltages ``v_all`` (V) and own inputs (H,) (V)."""
        u_seq = np.asarray(u_seq, dtype=float).reshape(-1)
        u = np.zeros((1, len(u_seq), len(v_all)))
        u[0, :, self.index] = u_seq
        return predict_voltages(self.model, np.asarray(v_all, dtype=float)[None], u, self.dt,
                                integrator=self.integrator, evolve=self.evolve)[0, :, self.index]

    def _rollout(self, u_seq, v_all):
        """Own voltages (H,) (V) at steps 1..H and their Jacobian jac[k, m] = dV_{k+1}/du_m.

        Row m of one batched rollout carries a complex step on u_m. The last result is cached:
        the solver asks for the cost and the constraints at the same point.
        """
        key = u_seq.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        H, i = self.horizon, self.index
        u = np.zeros((H, H, len(v_all)), dtype=complex)
        u[:, :, i] = u_seq
        u[np.arange(H), np.arange(H), i] += 1j * _STEP
        traj = predict_voltages(self.model, np.tile(v_all.astype(complex), (H, 1)), u, self.dt,
                                integrator=self.integrator, evolve=self.evolve)[:, :, i]
        v = traj[0].real  # the imaginary step changes the real part by O(step^2) only
        jac = traj.imag.T / _STEP
        self._cache = (key, v, jac)
        self.last_nfev += 1
        return v, jac

    def _stage_cost(self, u_seq, v_all, vbar, degree):
        """Cost without the box term, its gradient and Gauss-Newton Hessian diagonal, all in u."""
        v, jac = self._rollout(u_seq, v_all)
        q, r, s = self.weights
        lv = degree * (v - vbar)
        cost = (q * (v - self.v_ref) ** 2 + r * u_seq**2 + s * lv**2).sum()
        grad = jac.T @ (2.0 * (q * (v - self.v_ref) + s * degree * lv)) + 2.0 * r * u_seq
        hess_diag = 2.0 * (r + (q + s * degree**2) * (jac**2).sum(axis=0))
        return float(cost), grad, hess_diag

    def solve(self, v_all, vbar: float, degree: float, u0) -> np.ndarray | None:
        """The optimal (H,) input sequence (V) from the warm start ``u0``, or None if the solver failed."""
        H = self.horizon
        lo, hi = self.box
        rho = self.box_weight
        v0, jac0 = self._rollout(u0, v_all)
        # A quasi-Newton method starts from the identity: scale u so that the curvature is about 1.
        curvature = self._stage_cost(u0, v_all, vbar, degree)[2]
        if self.method != "SLSQP":  # the penalty's curvature where the box is violated at u0
            violated = (v0 < lo) | (v0 > hi)
            curvature = curvature + 2.0 * rho * (violated[:, None] * jac0**2).sum(axis=0)
        scale = np.sqrt(np.maximum(curvature, 1e-6))  # Q = R = S = 0 leaves only the box
        u_bounds = list(zip(-self.u_max * scale, self.u_max * scale))
        options = {"maxiter": self.maxiter}
        if self.method == "SLSQP":
            s_scale = math.sqrt(2.0 * rho)
            x0 = np.concatenate([u0 * scale, np.maximum(np.maximum(lo - v0, v0 - hi), 0.0) * s_scale])
            self._cache = (np.ascontiguousarray(x0[:H] / scale).tobytes(), v0, jac0)

            def fun(x):
                u, sl = x[:H] / scale, x[H:] / s_scale
                cost, grad, _ = self._stage_cost(u, v_all, vbar, degree)
                return cost + rho * (sl**2).sum(), np.concatenate([grad / scale, 2.0 * rho * sl / s_scale])

            def box(x):
                u, sl = x[:H] / scale, x[H:] / s_scale
                v, _ = self._rollout(u, v_all)
                return np.concatenate([v + sl - lo, hi + sl - v])

            def box_jac(x):
                _, jac = self._rollout(x[:H] / scale, v_all)
                ju, eye = jac / scale, np.eye(H) / s_scale
                return np.block([[ju, eye], [-ju, eye]])

            res = minimize(fun, x0, jac=True, method="SLSQP", bounds=u_bounds + [(0.0, None)] * H,
                           constraints=[{"type": "ineq", "fun": box, "jac": box_jac}], options=options)
            u = res.x[:H] / scale
        else:
            def fun(x):
                u = x / scale
                cost, grad, _ = self._stage_cost(u, v_all, vbar, degree)
                v, jac = self._rollout(u, v_all)
                below, above = np.maximum(lo - v, 0.0), np.maximum(v - hi, 0.0)
                cost += rho * ((below**2).sum() + (above**2).sum())
                return cost, (grad + jac.T @ (2.0 * rho * (above - below))) / scale

            res = minimize(fun, u0 * scale, jac=True, method="L-BFGS-B", bounds=u_bounds, options=options)
            u = res.x / scale
        if not (res.success and np.all(np.isfinite(u))):
            return None
        return np.clip(u, -self.u_max, self.u_max)

    def act(self, observation) -> float:
        v_all, vbar, degree = self.voltages_now(observation)
        u0 = np.clip(np.append(self.plan[1:], self.plan[-1]), -self.u_max, self.u_max)
        self.last_nfev = 0
        self._cache = None
        t0 = time.perf_counter()
        try:
            plan = self.solve(v_all, vbar, degree, u0)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            plan = None
        self.last_solver_time_s = time.perf_counter() - t0
        if plan is None:
            self.n_failures += 1
            self.plan = np.full(self.horizon, self.u_v)
        else:
            self.plan = plan
            self.u_v = float(plan[0])
        return self.u_v / self.u_max


class NmpcPolicy(DistributedPolicy):
    """The NMPC baseline: one :class:`NmpcController` per inverter, given the nominal model."""

    needs_model = True

    @property
    def n_failures(self) -> int:
        """Solver failures of all inverters since the last reset."""
        return int(sum(c.n_failures for c in self.locals))


def nmpc_policy(horizon: int | None = None, q_weight: float | None = None, r_weight: float | None = None,
                s_weight: float | None = None, v_min_v: float | None = None, v_max_v: float | None = None, *,
                box_weight: float = 1e4, others: str = "hold", integrator: str = "rk4", method: str = "SLSQP",
                maxiter: int = 100) -> NmpcPolicy:
    """The nonlinear MPC baseline (name ``"nmpc"``); the arguments are :class:`NmpcController`'s.

    A setting left at None takes the scenario's ``controller`` block, else the default
    (H = 10, Q = R = 1, S = 0, box 0.95-1.05 V_ref). Invalid arguments raise ValueError here.
    """
    kwargs = dict(q_weight=q_weight, r_weight=r_weight, s_weight=s_weight, v_min_v=v_min_v, v_max_v=v_max_v,
                  box_weight=box_weight, others=others, integrator=integrator, method=method, maxiter=maxiter)
    NmpcController(horizon, **kwargs)  # validate once, up front
    return NmpcPolicy("nmpc", lambda: NmpcController(horizon, **kwargs))

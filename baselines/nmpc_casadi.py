"""The NMPC's nonlinear program in CasADi: built once per inverter, solved by SQP or IPOPT.

One inverter's problem (:class:`baselines.nmpc.NmpcProblem`) becomes a CasADi ``nlpsol`` over
z = [u_0..u_{H-1}, s_1..s_H] (V) with the measurements as parameters,
p = [V_i, Vbar_i, degree, u_prev, d_v, d_n] (V, V, -, V, V, V), so nothing is rebuilt while the
episode runs. The prediction model is :func:`mg_envs.sim.physics.voltage_only_rate` applied to CasADi
symbols: the same function the simulator's ``droop_rhs`` uses for ``physics="paper"``, not a
copy, differentiated by CasADi's automatic differentiation (exact gradient, constraint Jacobian
and Lagrangian Hessian).

Solvers: ``"sqp"`` is CasADi's ``sqpmethod`` (exact Hessian, clipped to positive definite) with
the active-set QP solver ``qrqp`` (``qp_solver="osqp"`` uses CasADi's OSQP plugin instead);
``"ipopt"`` is the interior-point IPOPT. Both are warm-started from the previous solution and
its multipliers, shifted by one step. casadi is an optional dependency (``mg-envs[nmpc]``),
imported only here.
"""

from __future__ import annotations

import importlib.util
import time

import numpy as np

from baselines.nmpc_slsqp import objective
from mg_envs.sim.physics import voltage_only_rate

CASADI_SOLVERS = ("sqp", "ipopt")
QP_SOLVERS = ("qrqp", "osqp")
INSTALL_HINT = "pip install 'mg-envs[nmpc]'"


def casadi_available() -> bool:
    """True when casadi can be imported."""
    return importlib.util.find_spec("casadi") is not None


def import_casadi():
    """The casadi module, or an ImportError that names the extra to install."""
    try:
        import casadi
    except ImportError as exc:
        raise ImportError(f"the NMPC's CasADi solvers ('sqp', 'ipopt') need casadi: {INSTALL_HINT}, "
                          "or use solver='slsqp'") from exc
    return casadi


def own_voltage_step(ca, problem, v_own, v_others, u_own):
    """CasADi expression of V_i one control period ahead (V), the other voltages held at ``v_others``.

    ``problem.substeps`` steps of ``problem.integrator`` (RK4 or explicit Euler) of
    :func:`mg_envs.sim.physics.voltage_only_rate` on the nominal network; the input of the other
    inverters is zero in the model.
    """
    n, i = problem.n_inv, problem.index
    g, b, params = problem.model.g, problem.model.b, problem.model.params
    u_vec = ca.vertcat(*[u_own if j == i else 0.0 for j in range(n)])

    def rate(x_own):
        x = ca.vertcat(*[x_own if j == i else v_others for j in range(n)])
        return voltage_only_rate(x, u_vec, g, b, params)[i]

    h = problem.control_period_s / problem.substeps
    x = v_own
    for _ in range(problem.substeps):
        k1 = rate(x)
        if problem.integrator == "euler":
            x = x + h * k1
            continue
        k2 = rate(x + 0.5 * h * k1)
        k3 = rate(x + 0.5 * h * k2)
        k4 = rate(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


class CasadiNlp:
    """One inverter's NLP, built once; :meth:`solve` re-solves it for new measurements.

    Args:
        problem: the inverter's :class:`baselines.nmpc.NmpcProblem`.
        method: ``"sqp"`` or ``"ipopt"``.
        qp_solver: the QP solver of ``"sqp"``: ``"qrqp"`` or ``"osqp"``.
        max_iter: iteration limit (SQP or interior-point iterations).
        time_limit_s: IPOPT's wall-time limit (s); None: none.

    The solver is wrapped in one CasADi function of (measurements, previous solution,
    previous multipliers) that shifts the warm start, solves, and predicts V_i one step ahead
    under the applied input: one call per step, and the previous solution never leaves CasADi's
    own matrices (converting numpy arrays to them costs more than the solve).

    Attributes:
        last_solver_time_s: the solver's own wall time of the last solve (CasADi's ``t_wall_total``).
        predicted_next: after a successful solve, V_i one step ahead (V) under the applied input,
            without the disturbance estimate.
    """

    def __init__(self, problem, method: str = "sqp", qp_solver: str = "qrqp", max_iter: int = 50,
                 time_limit_s: float | None = None):
        ca = import_casadi()
        self._ca = ca
        self.problem = problem
        self.method = method
        H = problem.horizon
        u, s, p = ca.SX.sym("u", H), ca.SX.sym("s", H), ca.SX.sym("p", 6)
        v_i, vbar, degree, u_prev, d_v, d_n = (p[k] for k in range(6))
        x_own, x_other, u_own = ca.SX.sym("v"), ca.SX.sym("vbar"), ca.SX.sym("u")
        step = ca.Function("step", [x_own, x_other, u_own], [own_voltage_step(ca, problem, x_own, x_other, u_own)])
        self._step = step
        volts, x = [], v_i
        for k in range(H):
            x = step(x, vbar, u[k])
            volts.append(x + d_v)
        v = ca.vertcat(*volts)
        # the objective as a function of given trajectories; the NLP's is the same function at
        # the model's predictions, with the neighbour mean Vbar_i + d_n held over the horizon
        tv, tvbar, tu, ts = (ca.SX.sym(name, H) for name in ("v", "vbar", "u", "s"))
        tprev, tdeg = ca.SX.sym("u_prev"), ca.SX.sym("degree")
        te = tu - ca.vertcat(tprev, tu[:-1]) if problem.input_term == "delta_u" else tu
        self._cost = ca.Function("cost", [tv, tvbar, tu, tprev, ts, tdeg],
                                 [objective(problem, tv, tvbar, te, ts, tdeg, ca.sumsqr, ca.sum1)])
        cost = self._cost(v, ca.repmat(vbar + d_n, H, 1), u, u_prev, s, degree)
        box = ca.vertcat(v + s - problem.v_min_v, problem.v_max_v + s - v)
        nlp = {"x": ca.vertcat(u, s), "p": p, "f": cost, "g": box}
        self.nlp_objective = ca.Function("f", [nlp["x"], p], [cost])  # the f the solver is given
        common = {"print_time": False, "record_time": True, "error_on_fail": False}
        name = f"nmpc_{method}_{problem.index}"
        if method == "sqp":
            qp_opts = ({"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
                       if qp_solver == "qrqp" else {"verbose": False, "error_on_fail": False,
                                                    "osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9}})
            opts = {**common, "qpsol": qp_solver, "qpsol_options": qp_opts, "hessian_approximation": "exact",
                    "convexify_strategy": "eigen-clip", "max_iter": int(max_iter), "print_header": False,
                    "print_iteration": False, "print_status": False, "tol_pr": 1e-8, "tol_du": 1e-8}
            self.solver = ca.nlpsol(name, "sqpmethod", nlp, opts)
        else:
            ip = {"print_level": 0, "sb": "yes", "max_iter": int(max_iter), "tol": 1e-8,
                  "warm_start_init_point": "yes", "mu_init": 1e-4}
            if time_limit_s is not None:
                ip["max_wall_time"] = float(time_limit_s)
            self.solver = ca.nlpsol(name, "ipopt", nlp, {**common, "ipopt": ip})
        lbx = np.concatenate([np.full(H, -problem.u_max_v), np.zeros(H)])
        ubx = np.concatenate([np.full(H, problem.u_max_v), np.full(H, np.inf)])

        def shift(a):  # [u_1..u_{H-1}, u_{H-1}, s_2..s_H, s_H]
            return ca.vertcat(a[1:H], a[H - 1], a[H + 1:], a[2 * H - 1])

        pm = ca.MX.sym("p", 6)
        zm, lxm, lgm = ca.MX.sym("z", 2 * H), ca.MX.sym("lam_x", 2 * H), ca.MX.sym("lam_g", 2 * H)
        sol = self.solver(x0=shift(zm), p=pm, lbx=lbx, ubx=ubx, lbg=np.zeros(2 * H), ubg=np.full(2 * H, np.inf),
                          lam_x0=shift(lxm), lam_g0=shift(lgm))
        u0 = ca.fmin(ca.fmax(sol["x"][0], -problem.u_max_v), problem.u_max_v)
        self._run = ca.Function(f"{name}_step", [pm, zm, lxm, lgm],
                                [sol["x"], sol["lam_x"], sol["lam_g"], step(pm[0], pm[1], u0)])
        # Evaluated through a buffer on numpy arrays: no conversion to CasADi matrices per call.
        self._buf, self._trigger = self._run.buffer()
        self._params = np.zeros(6)
        self._warm = [np.zeros(2 * H) for _ in range(3)]  # z, lam_x, lam_g of the last success
        self._out = [np.zeros(2 * H) for _ in range(3)] + [np.zeros(1)]
        for k, arr in enumerate([self._params, *self._warm]):
            self._buf.set_arg(k, memoryview(arr))
        for k, arr in enumerate(self._out):
            self._buf.set_res(k, memoryview(arr))
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (zero inputs, slacks and multipliers)."""
        for arr in self._warm:
            arr[:] = 0.0
        self.predicted_next = np.nan
        self.last_solver_time_s = np.nan

    def hold(self, u_v: float) -> None:
        """After a failure: warm-start the next solve from holding ``u_v`` (V), multipliers zero."""
        self.reset()
        self._warm[0][: self.problem.horizon] = u_v

    def trajectory_cost(self, v, vbar, u, u_prev: float, degree: float) -> float:
        """The NLP's objective at given trajectories ((H,) each, V), the slacks at their optimum
        (the box violation): the CasADi function the NLP's cost is built from."""
        p = self.problem
        v, vbar, u = (np.asarray(x, dtype=float).reshape(-1) for x in (v, vbar, u))
        if not v.shape == vbar.shape == u.shape == (p.horizon,):
            raise ValueError(f"expected v, vbar and u of shape ({p.horizon},) (the horizon) but found "
                             f"{v.shape}, {vbar.shape} and {u.shape}")
        slack = np.maximum(0.0, np.maximum(p.v_min_v - v, v - p.v_max_v))
        return float(self._cost(v, vbar, u, float(u_prev), slack, float(degree)))

    def stats(self) -> dict:
        """CasADi's statistics of the last solve (iterations, return status, times)."""
        return self._buf.stats()

    def predict_next(self, v_own: float, v_others: float, u_own: float) -> float:
        """V_i one control period ahead (V) under the model, without the disturbance estimate."""
        return float(self._step(v_own, v_others, u_own))

    def predict(self, v_own: float, v_others: float, u_seq) -> np.ndarray:
        """(H,) own voltages V_1..V_H (V) under the input sequence ``u_seq`` (V), no disturbance estimate."""
        out, x = [], v_own
        for u in np.asarray(u_seq, dtype=float).reshape(-1):
            x = self.predict_next(x, v_others, float(u))
            out.append(x)
        return np.array(out)

    def solve(self, params) -> np.ndarray | None:
        """The optimal z = [u, s] (2H,) (V) warm-started from the shifted last solution, or None.

        ``params`` is [V_i, Vbar_i, degree, u_prev, d_v, d_n]. A failed solve (no convergence, a
        non-finite result, an evaluation error) returns None and leaves the warm start unchanged.
        """
        self._params[:] = params
        t0 = time.perf_counter()
        self._trigger()
        wall = time.perf_counter() - t0
        stats = self._buf.stats()
        self.last_solver_time_s = float(stats.get("t_wall_total", wall))
        z = self._out[0]
        if self._buf.ret() != 0 or not stats.get("success", False) or not np.isfinite(z).all():
            return None
        for dst, src in zip(self._warm, self._out):
            dst[:] = src
        self.predicted_next = float(self._out[3][0])
        return z.copy()

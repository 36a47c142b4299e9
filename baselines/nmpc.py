"""Nonlinear MPC: Koopman-DMPC's problem with the nonlinear voltage model as its prediction model.

Each inverter solves, every control step, over its own inputs u_0..u_{H-1} (V) and slacks s (V)::

    min  sum_{k=1..H} Q (V_k - V_ref)^2 + R e_k^2 + S (d (V_k - Vbar_k))^2 + rho s_k^2 + rho_1 s_k
    s.t. -u_max <= u_k <= u_max,   v_min - s_k <= V_k <= v_max + s_k,   s_k >= 0

the problem of :class:`baselines.qp.CondensedMpcQp` term for term. ``formulation="offset-free"``
(default, policy ``nmpc``) is ``koopman-dmpc``'s: e_k = u_{k-1} - u_{k-2} (u_{-1} the last applied
input) and the output-disturbance estimate d = x_measured - x_predicted of [V_i, Vbar_i] one step
earlier, added to every prediction. ``formulation="paper"`` (``nmpc-paper``, the pair of
``koopman-dmpc-paper``) is e_k = u_{k-1} and plain predictions. Horizon, Q, R, S and the box are
resolved by :func:`baselines.mpc_settings.resolve_settings`, the function Koopman-DMPC and the
central MPC use too; rho, rho_1 and the disturbance filter gain are read from Koopman-DMPC's
own definitions (:class:`baselines.koopman_dmpc.KoopmanMpcController`,
:class:`baselines.qp.CondensedMpcQp`), never restated: the two controllers differ in the
prediction model only. ``NmpcController.cost`` evaluates the objective the solver minimises
(the same expression, :func:`baselines.nmpc_slsqp.objective`), so that it can be compared
with Koopman-DMPC's at the same trajectories.

**Prediction model.** The paper's voltage-only equation (angles held at zero,
Q_i = -V_i sum_j B_ij V_j), :func:`mg_envs.sim.physics.voltage_only_rate`, the function the
simulator's ``droop_rhs`` evaluates for ``physics="paper"``, on the nominal network of the
context (every line closed, base load at every load bus); integrated by ``substeps`` classical
RK4 steps per control period (``integrator="euler"``: explicit Euler, the paper's discrete form).

**What a local controller knows.** Only what its observation carries, read afresh every step:
its voltage V_i, its neighbours' mean Vbar_i and its degree d in the communication graph. The
nominal model needs every voltage, so the other inverters' are set to Vbar_i and held there over
the horizon (they run the same controller towards the same reference; exact at a consensus), and
Vbar_k = Vbar_i + d_n. What the nominal network does not contain (the load actually connected,
an open line, the phasor angles of the plant, the other voltages not being Vbar_i) shows up as
the one-step prediction error and is absorbed by the disturbance estimate of the next step: the
controller is never given the realised network, and nothing about it is frozen at reset except
the nominal diagram every controller may know.

**Solvers** (``solver=``): ``"sqp"`` CasADi's sqpmethod with qrqp, ``"ipopt"`` IPOPT
(:mod:`baselines.nmpc_casadi`, the NLP built once per inverter at reset, exact derivatives by
automatic differentiation), ``"slsqp"`` SciPy's SLSQP with complex-step derivatives
(:mod:`baselines.nmpc_slsqp`, no CasADi needed); ``"auto"`` is ``"sqp"`` when casadi imports,
else ``"slsqp"``. All are warm-started from the previous solution shifted by one step. A failed
solve (no convergence within ``max_iter``, a solve slower than ``time_limit_s``, a non-finite
result or a numerical error) holds the last input and is counted in ``n_failures``; it never
raises. ``last_solver_time_s`` is the solver's own time (CasADi's ``t_wall_total``; SLSQP's
``minimize`` with its model rollouts).

**Settings.** ``horizon``, ``q_weight``, ``r_weight``, ``s_weight``, ``v_min_v``, ``v_max_v``:
an explicit argument wins; one left at None takes the context's ``controller`` block (e.g.
``nmpc_compare``: H = 10, Q = R = 1, box 170-171 V), else the MPC defaults
(:mod:`baselines.mpc_settings`, the paper's). Keys of the block that are not these settings
belong to other controllers and are ignored.
"""

from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass

import numpy as np

from baselines.koopman_dmpc import KoopmanMpcController
from baselines.mpc_settings import DEFAULTS as MPC_DEFAULTS, MpcSettings, given_settings, resolve_settings
from baselines.nmpc_casadi import CASADI_SOLVERS, QP_SOLVERS, CasadiNlp, casadi_available
from baselines.nmpc_slsqp import INTEGRATORS, SlsqpNlp
from mg_envs.errors import did_you_mean
from mg_envs.sim.observation import OBS_DIM, OBS_FIELDS
from mg_envs.policy import DistributedPolicy, NominalModel, PolicyContext

FORMULATIONS = ("offset-free", "paper")
SOLVERS = ("auto", "sqp", "ipopt", "slsqp")


def _defaults_of(cls, names) -> dict:
    params = inspect.signature(cls).parameters
    return {name: params[name].default for name in names}


def _dmpc_defaults() -> dict:
    """The MPC defaults (:mod:`baselines.mpc_settings`) and Koopman-DMPC's disturbance filter
    gain and slack weights, read from its constructors' signatures (one definition)."""
    from baselines.qp import CondensedMpcQp

    out = dict(MPC_DEFAULTS)
    out.update(_defaults_of(KoopmanMpcController, ("disturbance_gain",)))
    out.update(_defaults_of(CondensedMpcQp, ("slack_weight", "slack_linear_weight")))
    return out


#: H_p, Q, R, S (:data:`baselines.mpc_settings.DEFAULTS`), disturbance filter gain, slack weights (rho, rho_1).
DEFAULTS = _dmpc_defaults()
#: Iteration limits per solver when ``max_iter`` is None.
MAX_ITER = {"sqp": 50, "ipopt": 200, "slsqp": 100}

_I_V, _I_VNBR, _I_DEG = (OBS_FIELDS.index(f) for f in ("v_dev", "v_nbr_dev", "degree"))


@dataclass(frozen=True, eq=False)
class NmpcProblem:
    """One inverter's NMPC problem, resolved at reset: everything but the measurements.

    Voltages and inputs in V, weights as in :class:`baselines.qp.CondensedMpcQp`.
    """

    model: NominalModel
    index: int
    control_period_s: float
    horizon: int
    q_weight: float
    r_weight: float
    s_weight: float
    v_ref_v: float
    v_min_v: float
    v_max_v: float
    u_max_v: float
    slack_weight: float
    slack_linear_weight: float
    input_term: str
    integrator: str
    substeps: int

    @property
    def n_inv(self) -> int:
        return self.model.g.shape[0]

    def key(self) -> tuple:
        """Equal for problems that build the same NLP (used to reuse a built solver)."""
        m = self.model
        arrays = (m.g, m.b, *m.params)
        return (tuple(np.asarray(a, dtype=float).tobytes() for a in arrays),
                *(getattr(self, f) for f in self.__dataclass_fields__ if f != "model"))


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


def _choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"nmpc: {name}={value!r}{did_you_mean(str(value), choices)}; expected one of {choices}")


def resolve_solver(solver: str) -> str:
    """``solver`` with ``"auto"`` replaced: ``"sqp"`` when casadi imports, else ``"slsqp"``."""
    _choice("solver", solver, SOLVERS)
    if solver == "auto":
        return "sqp" if casadi_available() else "slsqp"
    return solver


class NmpcController:
    """One inverter's nonlinear MPC (see the module docstring).

    Args:
        solver: ``"auto"``, ``"sqp"``, ``"ipopt"`` or ``"slsqp"``.
        formulation: ``"offset-free"`` (Koopman-DMPC's) or ``"paper"``.
        horizon, q_weight, r_weight, s_weight, v_min_v, v_max_v: None: the context's
            ``controller`` block, else Koopman-DMPC's default.
        disturbance_gain: filter gain of the disturbance estimate, in (0, 1] (None: Koopman-DMPC's).
        integrator: ``"rk4"`` or ``"euler"``; ``substeps`` of it per control period.
        qp_solver: the QP solver of ``"sqp"``: ``"qrqp"`` or ``"osqp"``.
        max_iter: the solver's iteration limit (None: 50 for sqp, 200 for ipopt, 100 for slsqp).
        time_limit_s: a solve that takes longer (s) counts as failed and its answer is dropped
            (IPOPT also stops there); None: no limit.
        nlp_cache: a dict shared between controllers in which built NLPs are kept by problem, so
            that a reset with the same problem does not rebuild (``NmpcPolicy`` passes one).

    Attributes:
        settings: the :class:`~baselines.mpc_settings.MpcSettings` in force (after ``reset``).
        n_failures: failed solves since ``reset`` (each one held the last input).
        last_solver_time_s: the solver's own time of the last step (s).
    """

    def __init__(self, solver: str = "auto", formulation: str = "offset-free", *, horizon: int | None = None,
                 q_weight: float | None = None, r_weight: float | None = None, s_weight: float | None = None,
                 v_min_v: float | None = None, v_max_v: float | None = None,
                 disturbance_gain: float | None = None, integrator: str = "rk4", substeps: int = 1,
                 qp_solver: str = "qrqp", max_iter: int | None = None, time_limit_s: float | None = None,
                 nlp_cache: dict | None = None):
        self.solver = resolve_solver(solver)
        _choice("formulation", formulation, FORMULATIONS)
        _choice("integrator", integrator, INTEGRATORS)
        _choice("qp_solver", qp_solver, QP_SOLVERS)
        self.given = given_settings("nmpc", horizon=horizon, q_weight=q_weight, r_weight=r_weight,
                                    s_weight=s_weight, v_min_v=v_min_v, v_max_v=v_max_v)
        gain = DEFAULTS["disturbance_gain"] if disturbance_gain is None else disturbance_gain
        if not (_is_real(gain) and 0 < gain <= 1):
            raise ValueError(f"nmpc: disturbance_gain={disturbance_gain!r}; expected a value in (0, 1]")
        if not (_is_int(substeps) and substeps >= 1):
            raise ValueError(f"nmpc: substeps={substeps!r}; expected an integer >= 1")
        if max_iter is not None and not (_is_int(max_iter) and max_iter >= 1):
            raise ValueError(f"nmpc: max_iter={max_iter!r}; expected an integer >= 1 or None")
        if time_limit_s is not None and not (_is_real(time_limit_s) and time_limit_s > 0):
            raise ValueError(f"nmpc: time_limit_s={time_limit_s!r}; expected a positive time (s) or None")
        if self.solver in CASADI_SOLVERS:
            from baselines.nmpc_casadi import import_casadi

            import_casadi()  # a missing casadi is reported here, naming the extra
        self.formulation = formulation
        self.gain = float(gain)
        self.integrator = integrator
        self.substeps = int(substeps)
        self.qp_solver = qp_solver
        self.max_iter = MAX_ITER[self.solver] if max_iter is None else int(max_iter)
        self.time_limit_s = time_limit_s
        self._nlp_cache = {} if nlp_cache is None else nlp_cache
        self.n_failures = 0
        self.last_solver_time_s = np.nan

    def resolve_settings(self, context: PolicyContext, index: int = 0) -> MpcSettings:
        """The resolved settings (:func:`baselines.mpc_settings.resolve_settings`): explicit
        argument, else the ``controller`` block, else the MPC defaults."""
        return resolve_settings(context, index, self.given, "nmpc")

    def problem(self, context: PolicyContext, index: int) -> NmpcProblem:
        """This inverter's :class:`NmpcProblem` in ``context``."""
        if context.model is None:
            raise ValueError("nmpc needs the nominal network model but the context has none; run it with "
                             "rollout(...) (it honours needs_model) or make_context(env, with_model=True)")
        n = context.n_agents
        if context.model.g.shape != (n, n):
            raise ValueError(f"nmpc: expected a nominal model of shape ({n}, {n}) for {n} inverters "
                             f"but found {context.model.g.shape}")
        s = self.resolve_settings(context, index)
        return NmpcProblem(
            model=context.model, index=index, control_period_s=float(context.control_period_s),
            horizon=s.horizon, q_weight=s.q_weight, r_weight=s.r_weight, s_weight=s.s_weight,
            v_ref_v=float(context.v_ref_v[index]), v_min_v=s.v_min_v, v_max_v=s.v_max_v,
            u_max_v=float(context.u_max_v[index]),
            slack_weight=float(DEFAULTS["slack_weight"]), slack_linear_weight=float(DEFAULTS["slack_linear_weight"]),
            input_term="delta_u" if self.formulation == "offset-free" else "u", integrator=self.integrator,
            substeps=self.substeps,
        )

    def _build(self, problem: NmpcProblem):
        key = (self.solver, self.qp_solver, self.max_iter, self.time_limit_s, problem.key())
        nlp = self._nlp_cache.get(key)
        if nlp is None:
            if self.solver == "slsqp":
                nlp = SlsqpNlp(problem, self.max_iter)
            else:
                nlp = CasadiNlp(problem, self.solver, self.qp_solver, self.max_iter, self.time_limit_s)
            self._nlp_cache[key] = nlp
        return nlp

    def reset(self, context: PolicyContext, index: int) -> None:
        self.index = index
        self.prob = self.problem(context, index)
        self.settings = self.resolve_settings(context, index)
        self.nlp = self._build(self.prob)
        self.horizon = self.prob.horizon
        self.u_max = self.prob.u_max_v
        self.degree = float(context.adjacency[index].sum())
        # physical = normalised * scale (+ V_ref for the voltages), as ObservationSpec.decode
        scales = context.obs_spec.scales()[index]
        self._obs_v_ref = float(context.obs_spec.v_ref_v[index])
        self._scale_v, self._scale_vnbr, self._scale_deg = (float(scales[k]) for k in (_I_V, _I_VNBR, _I_DEG))
        self._offset_free = self.formulation == "offset-free"
        self.nlp.reset()
        self.plan_u = [0.0] * self.horizon  # the last optimal input sequence (V)
        self.u_v = 0.0
        self._off_v = self._off_n = 0.0
        self._predicted: tuple[float, float] | None = None
        self.n_failures = 0
        self.last_solver_time_s = np.nan

    @property
    def offset(self) -> np.ndarray:
        """The [V_i, Vbar] output-disturbance estimate (V) added to the predictions."""
        return np.array([self._off_v, self._off_n])

    def cost(self, v, vbar, u, u_prev: float) -> float:
        """The objective this controller's solver minimises, at given trajectories over its horizon.

        ``v``, ``vbar``: (H,) V_i and the neighbour mean at steps 1..H (V); ``u``: (H,) inputs
        (V); ``u_prev``: the last applied input (V); the degree is the controller's current one;
        the slacks take their optimal values, the box violation. Comparable term for term with
        :meth:`baselines.koopman_dmpc.KoopmanMpcController.cost`.
        """
        return self.nlp.trajectory_cost(v, vbar, u, u_prev, self.degree)

    def measure(self, observation) -> tuple[float, float, float]:
        """(V_i (V), Vbar_i (V), degree) from this inverter's observation vector."""
        obs = observation.tolist() if isinstance(observation, np.ndarray) else list(observation)
        if len(obs) != OBS_DIM:
            raise ValueError(f"inverter_{self.index + 1}: expected an observation of {OBS_DIM} values "
                             f"but found shape {np.shape(observation)}")
        v = obs[_I_V] * self._scale_v + self._obs_v_ref
        vbar = obs[_I_VNBR] * self._scale_vnbr + self._obs_v_ref
        return v, vbar, obs[_I_DEG] * self._scale_deg

    def act(self, observation) -> float:
        v, vbar, degree = self.measure(observation)
        if not (math.isfinite(v) and math.isfinite(vbar)):
            # nothing to solve on: hold the input and keep the disturbance estimate clean
            self.n_failures += 1
            self.last_solver_time_s = 0.0
            self._predicted = None
            return self.u_v / self.u_max
        if math.isfinite(degree):
            self.degree = float(round(degree))
        if self._offset_free and self._predicted is not None:
            ev, en = v - self._predicted[0], vbar - self._predicted[1]
            self._off_v += self.gain * (ev - self._off_v)
            self._off_n += self.gain * (en - self._off_n)
        params = [v, vbar, self.degree, self.u_v, self._off_v, self._off_n]
        t0 = time.perf_counter()
        try:
            z = self.nlp.solve(params)
            self.last_solver_time_s = self.nlp.last_solver_time_s
        except (ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError):
            z = None
            self.last_solver_time_s = time.perf_counter() - t0
        if z is not None and self.time_limit_s is not None and self.last_solver_time_s > self.time_limit_s:
            z = None  # the answer came too late to be applied in this control period
        if z is None:
            self.n_failures += 1
            self.nlp.hold(self.u_v)
            self._predicted = (self.nlp.predict_next(v, vbar, self.u_v), vbar)
        else:
            self.plan_u = z[:self.horizon]
            self.u_v = min(max(float(z[0]), -self.u_max), self.u_max)
            self._predicted = (self.nlp.predicted_next, vbar)
        return self.u_v / self.u_max

    def predict(self, v_own: float, v_others: float, u_seq) -> np.ndarray:
        """(H,) own voltages (V) the model predicts from V_i = ``v_own``, the others at ``v_others``, under ``u_seq``."""
        return self.nlp.predict(v_own, v_others, u_seq)


class NmpcPolicy(DistributedPolicy):
    """The NMPC baseline: one :class:`NmpcController` per inverter, given the nominal model.

    Attributes:
        solver: the solver actually used (``"auto"`` resolved).
        formulation: ``"offset-free"`` or ``"paper"``.
    """

    needs_model = True

    def __init__(self, name: str, solver: str, formulation: str, settings: dict):
        self.solver = solver
        self.formulation = formulation
        self._nlp_cache: dict = {}
        super().__init__(name, lambda: NmpcController(solver, formulation, nlp_cache=self._nlp_cache, **settings))

    @property
    def n_failures(self) -> int:
        """Solver failures of all inverters since the last reset."""
        return int(sum(c.n_failures for c in self.locals))


def nmpc_policy(*, solver: str = "auto", formulation: str = "offset-free", **settings) -> NmpcPolicy:
    """The nonlinear MPC baseline; ``settings`` are :class:`NmpcController`'s keyword arguments.

    Names: ``nmpc`` (offset-free, ``solver="auto"``), ``nmpc-paper``, and with an explicit
    solver ``nmpc-sqp``, ``nmpc-ipopt``, ``nmpc-slsqp`` (``nmpc-paper-<solver>``). A setting
    left at None takes the scenario's ``controller`` block, else Koopman-DMPC's default.
    Invalid arguments raise ValueError here (an unknown keyword: TypeError).
    """
    _choice("solver", solver, SOLVERS)
    _choice("formulation", formulation, FORMULATIONS)
    known = set(inspect.signature(NmpcController).parameters) - {"solver", "formulation", "nlp_cache"}
    for key in settings:
        if key not in known:
            raise TypeError(f"nmpc_policy: unknown setting {key!r}{did_you_mean(key, sorted(known))}; "
                            f"expected one of {sorted(known)}")
    resolved = resolve_solver(solver)
    NmpcController(resolved, formulation, **settings)  # validate once, up front
    name = "nmpc" + ("-paper" if formulation == "paper" else "") + ("" if solver == "auto" else f"-{solver}")
    return NmpcPolicy(name, resolved, formulation, settings)

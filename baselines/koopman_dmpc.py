"""Koopman-DMPC, the reference policy: one condensed QP per inverter on its Koopman model.

Each inverter's controller reads only its own observation (V_i, the neighbours' mean voltage,
its degree in the communication graph), lifts x = [V_i, Vbar_i] with its model's observables
and solves :class:`baselines.qp.CondensedMpcQp` (OSQP, set up once, then ``update`` + ``solve``
with warm start each step). The first input of the optimal sequence is applied. A solver
failure holds the last input and is counted (``n_failures``).

Two formulations ship:

* ``formulation="paper"``: the paper's cost with R u^2 and its plain predictions (leaves a
  steady voltage offset, as the paper's figures show);
* ``formulation="offset_free"`` (default): R (u_k - u_{k-1})^2 plus an output-disturbance
  estimate d = V_measured - V_predicted one step earlier, added to every prediction, so that
  the model's steady error does not become a voltage offset.

The per-step path is kept lean (it is what the timing benchmark measures): the observation
scales of this inverter are read from the :class:`~mg_envs.sim.observation.ObservationSpec` once at
``reset``, the lift is a list of scalar functions built once from the model's observables, the
one-step prediction used by the disturbance estimate is folded into ``C A`` and ``C B``, and the
QP is solved through :meth:`~baselines.qp.CondensedMpcQp.solve_fast` (precomputed affine maps
written in place into OSQP's vectors, no re-validation). The exchange rounds' ``refine`` uses
the general, checked :meth:`~baselines.qp.CondensedMpcQp.solve`. ``benchmarks/bench_dmpc.py``
reports the resulting times; ``tests/test_koopman_dmpc.py`` holds a plain reference
formulation that every action is checked against.
"""

from __future__ import annotations

import math
import operator
import time
from collections.abc import Callable

import numpy as np

from baselines.edmd import EDMDc
from baselines.koopman import KoopmanBundle, load_bundle
from baselines.mpc_settings import MpcSettings, given_settings, resolve_settings
from baselines.observables import (
    Constant,
    Difference,
    DifferencePower,
    NeighbourMean,
    Observables,
    OwnVoltage,
    OwnVoltagePower,
)
from baselines.qp import CondensedMpcQp, QpResult
from mg_envs.errors import did_you_mean
from mg_envs.sim.observation import OBS_DIM, OBS_FIELDS
from mg_envs.policy import DistributedPolicy, PolicyContext, check_exchange_rounds

FORMULATIONS = ("offset_free", "paper")
#: Exchange rounds of the named policy ``koopman-dmpc-exchange``: one Jacobi round per step, the
#: usual choice of distributed MPC run in real time (each round is one more message latency and
#: one more QP per inverter within the control period). A second round re-solves on plans that
#: moved by the first round's small correction only, and under faults it meets the same links:
#: a link that dropped the step's first plan drops its second too.
EXCHANGE_ROUNDS = 1

_I_V, _I_VNBR, _I_DEG = OBS_FIELDS.index("v_dev"), OBS_FIELDS.index("v_nbr_dev"), OBS_FIELDS.index("degree")


def _power(p: int) -> Callable[[float], float]:
    # numpy evaluates x**2 as x*x; the other powers go through the C library's pow, like Python's.
    return (lambda d: d * d) if p == 2 else (lambda d: d**p)


def scalar_lift(observables: Observables) -> Callable[[float, float], list[float]]:
    """A fast ``(V_i, Vbar) -> [psi_0, ..., psi_{n-1}]`` on Python floats, equal to ``observables``.

    The lifting classes validate and broadcast batches, which costs more than the whole QP at
    one state per step; this evaluates each known term as one scalar expression. A set with a
    term it does not know falls back to ``observables`` itself (same values, slower).
    """
    funcs: list[Callable[[float, float], float]] = []
    for term in observables.terms:
        if type(term) is OwnVoltage:
            funcs.append(lambda v, vb: v)
        elif type(term) is NeighbourMean:
            funcs.append(lambda v, vb: vb)
        elif type(term) is Difference:
            funcs.append(lambda v, vb: v - vb)
        elif type(term) is Constant:
            funcs.append(lambda v, vb: 1.0)
        elif type(term) is DifferencePower:
            pw = _power(int(term.power))
            funcs.append(lambda v, vb, pw=pw: pw(v - vb))
        elif type(term) is OwnVoltagePower:
            pw = _power(int(term.power))
            funcs.append(lambda v, vb, pw=pw: pw(v))
        else:
            return lambda v, vb: observables(np.array([v, vb])).tolist()
    return lambda v, vb: [f(v, vb) for f in funcs]


class KoopmanMpcController:
    """One inverter's Koopman MPC (see the module docstring).

    Args:
        model: this inverter's fitted :class:`EDMDc`.
        horizon: H_p (steps).
        q_weight, r_weight, s_weight: Q, R, S of the cost.
        formulation: ``"offset_free"`` or ``"paper"``.
        v_min_v, v_max_v: the soft voltage box (V).

    ``horizon``, the weights and the box left at None are resolved at every ``reset`` by
    :func:`baselines.mpc_settings.resolve_settings`: the scenario's controller block (the
    context's ``controller``), else the paper's H_p = 3, Q = 1, R = 5, S = 0.2, box 0.95-1.05
    V_ref. A value given here wins over the block.
        disturbance_gain: filter gain of the disturbance estimate (1: take the last error).
        fast_path: solve with :meth:`~baselines.qp.CondensedMpcQp.solve_fast` on osqp's solver
            object (default). False: the deliberately plain path, the checked ``solve`` through
            osqp's public wrapper, as the cycle was before it was made lean; same actions (to
            OSQP's tolerance), slower; ``benchmarks/bench_dmpc.py`` times both.

    Attributes:
        settings: the :class:`~baselines.mpc_settings.MpcSettings` in force (after ``reset``).
        n_failures: solver failures since ``reset`` (each one held the last input).
        last_solver_time_s: OSQP's own solve time of the last step (s).
    """

    def __init__(self, model: EDMDc, horizon: int | None = None, *, q_weight: float | None = None,
                 r_weight: float | None = None, s_weight: float | None = None, formulation: str = "offset_free",
                 v_min_v: float | None = None, v_max_v: float | None = None, disturbance_gain: float = 1.0,
                 fast_path: bool = True):
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation={formulation!r}{did_you_mean(formulation, FORMULATIONS)}; "
                             f"expected one of {FORMULATIONS}")
        if not 0 < disturbance_gain <= 1:
            raise ValueError(f"disturbance_gain={disturbance_gain!r}: expected a value in (0, 1]")
        self.model = model
        self.given = given_settings("koopman-dmpc", horizon=horizon, q_weight=q_weight, r_weight=r_weight,
                                    s_weight=s_weight, v_min_v=v_min_v, v_max_v=v_max_v)
        self.horizon = horizon
        self.settings: MpcSettings | None = None
        self.formulation = formulation
        self.gain = float(disturbance_gain)
        if not isinstance(fast_path, bool):
            raise ValueError(f"fast_path={fast_path!r}: expected True or False")
        self.fast_path = fast_path
        self._lift = scalar_lift(model.observables)
        self._lifted: list[float] | None = None
        self.n_failures = 0
        self.last_solver_time_s = np.nan

    def reset(self, context: PolicyContext, index: int) -> None:
        self.index = index
        self.v_ref = float(context.v_ref_v[index])
        self.u_max = float(context.u_max_v[index])
        self.degree = float(context.adjacency[index].sum())
        # physical = normalised * scale (+ V_ref for the voltages), as ObservationSpec.decode.
        scales = context.obs_spec.scales()[index]
        self._obs_v_ref = float(context.obs_spec.v_ref_v[index])
        self._scale_v, self._scale_vnbr = float(scales[_I_V]), float(scales[_I_VNBR])
        self._scale_degree = float(scales[_I_DEG])
        st = self.settings = resolve_settings(context, index, self.given, "koopman-dmpc")
        self.horizon = st.horizon
        self.qp = CondensedMpcQp(
            self.model.A_, self.model.B_, self.model.C_[:2], st.horizon, q_weight=st.q_weight,
            r_weight=st.r_weight, s_weight=st.s_weight, input_term="u" if self.formulation == "paper" else "delta_u",
            u_min=-self.u_max, u_max=self.u_max, v_min=st.v_min_v, v_max=st.v_max_v, degree=self.degree,
            direct=self.fast_path,
        )
        # One-step prediction of [V_i, Vbar] from (psi, u): C (A psi + B u) = (C A) psi + (C B) u.
        # Kept as Python floats: at n_lift ~ 5 a numpy mat-vec costs more than the sums.
        c2 = self.model.C_[:2]
        ca, cb = c2 @ self.model.A_, c2 @ self.model.B_[:, 0]
        self._ca_v, self._ca_n = tuple(ca[0].tolist()), tuple(ca[1].tolist())
        self._cb_v, self._cb_n = float(cb[0]), float(cb[1])
        self._offset_free = self.formulation == "offset_free"
        self.u_v = 0.0
        self._off_v = self._off_n = 0.0
        self._predicted: tuple[float, float] | None = None
        self._lifted = None
        self._u_before = 0.0
        self.n_failures = 0
        self.last_solver_time_s = np.nan

    @property
    def offset(self) -> np.ndarray:
        """The [V_i, Vbar] output-disturbance estimate (V) added to the predictions."""
        return np.array([self._off_v, self._off_n])

    def cost(self, v, vbar, u, u_prev: float) -> float:
        """The objective this controller minimises, at given trajectories over its horizon.

        ``v``, ``vbar``: (H,) predicted V_i and neighbour mean V̄_i at steps 1..H (V); ``u``:
        (H,) inputs u_0..u_{H-1} (V); ``u_prev``: the last applied input (V). The slacks take
        their optimal values, the box violation (:meth:`baselines.qp.CondensedMpcQp.trajectory_cost`).
        """
        return self.qp.trajectory_cost(v, vbar, u, self.v_ref, u_prev)

    def act(self, observation) -> float:
        obs = observation.tolist() if isinstance(observation, np.ndarray) else list(observation)
        if len(obs) != OBS_DIM:
            raise ValueError(f"inverter_{self.index + 1}: expected an observation of {OBS_DIM} values "
                             f"but found shape {np.shape(observation)}")
        v = obs[_I_V] * self._scale_v + self._obs_v_ref
        vbar = obs[_I_VNBR] * self._scale_vnbr + self._obs_v_ref
        if not (math.isfinite(v) and math.isfinite(vbar)):
            # Nothing to solve on: hold the input, and keep the disturbance estimate clean.
            self.n_failures += 1
            self.last_solver_time_s = 0.0
            self._predicted = None
            return self.u_v / self.u_max
        degree = obs[_I_DEG] * self._scale_degree
        if degree != self.degree and math.isfinite(degree):
            degree = float(round(degree))
            if degree != self.degree:
                self.degree = degree
                self.qp.set_degree(degree)
        lifted = self._lift(v, vbar)
        self._u_before = self.u_v
        if self._offset_free and self._predicted is not None:
            ev, en = v - self._predicted[0], vbar - self._predicted[1]
            if self.gain < 1:
                self._off_v += self.gain * (ev - self._off_v)
                self._off_n += self.gain * (en - self._off_n)
            else:
                self._off_v, self._off_n = ev, en
        try:
            if self.fast_path:
                res = self.qp.solve_fast(lifted, self.v_ref, self.u_v, self._off_v, self._off_n)
            else:
                res = self.qp.solve(np.array(lifted), self.v_ref, self.u_v, offset=self._off_v, offset_n=self._off_n)
        except (ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError) as exc:  # counted, input held
            res = QpResult(np.full(self.horizon, np.nan), f"solver error: {exc}", False, 0.0, 0)
        self.last_solver_time_s = res.solve_time_s
        self._apply(res, lifted)
        return self.u_v / self.u_max

    @property
    def _psi(self) -> np.ndarray | None:
        """This step's lifted state ``(n_lift,)``, or None before the first solve."""
        return None if self._lifted is None else np.array(self._lifted)

    def _apply(self, res, lifted: list[float]) -> None:
        if res.ok:
            self.u_v = min(max(float(res.u[0]), -self.u_max), self.u_max)
            self._plan_u = res.u
        else:
            self.n_failures += 1
            self._plan_u = np.full(self.horizon, self.u_v)
        self._lifted = lifted
        u = self.u_v
        self._predicted = (sum(map(operator.mul, self._ca_v, lifted)) + self._cb_v * u,
                           sum(map(operator.mul, self._ca_n, lifted)) + self._cb_n * u)

    # ------------------------------------------------------------ exchange with neighbours
    def plan(self) -> np.ndarray | None:
        """This step's predicted own voltages V_1..V_H (V) under the current plan, for neighbours."""
        psi = self._psi
        if psi is None:
            return None
        return self.qp.predict_voltage(psi, self._plan_u, offset=self._off_v)

    def refine(self, neighbour_plans: list[np.ndarray]) -> float:
        """Re-solve with the neighbours' planned voltages as the neighbour-mean prediction.

        The neighbour mean over the horizon is set to the mean of the received plans through the
        ``offset_n`` shift at the current plan (a Jacobi step: the QP's structure is unchanged).
        """
        plans = [p for p in neighbour_plans if p is not None]
        psi = self._psi
        if not plans or psi is None:
            return self.u_v / self.u_max
        target = np.mean(plans, axis=0)
        model_nbr = self.qp.phi_n @ psi + self.qp.gamma_n @ self._plan_u
        res = self.qp.solve(psi, self.v_ref, self._u_before, offset=self._off_v, offset_n=target - model_nbr)
        self.last_solver_time_s += res.solve_time_s
        self._apply(res, self._lifted)
        return self.u_v / self.u_max


def policy_name(formulation: str, exchange_rounds: int) -> str:
    """``koopman-dmpc``, ``koopman-dmpc-paper``, with ``-exchange`` (one round) or ``-exchange<k>``."""
    name = "koopman-dmpc" if formulation == "offset_free" else "koopman-dmpc-paper"
    if exchange_rounds:
        name += "-exchange" if exchange_rounds == EXCHANGE_ROUNDS else f"-exchange{exchange_rounds}"
    return name


def koopman_dmpc_policy(bundle: KoopmanBundle | str | None = None, *, preset: str | None = "paper",
                        observables: str = "paper+const", horizon: int | None = None, formulation: str = "offset_free",
                        exchange_rounds: int = 0, grid: str | None = None, **controller_kwargs) -> DistributedPolicy:
    """The Koopman-DMPC policy: one :class:`KoopmanMpcController` per inverter.

    ``bundle`` is a :class:`KoopmanBundle`, a path to a bundle file, or None for the shipped
    models of ``grid`` (default: the paper grid), ``preset`` (None: the grid's default) and
    ``observables``. ``controller_kwargs`` go to every controller
    (``q_weight``, ``r_weight``, ``s_weight``, ``v_min_v``, ``v_max_v``, ``disturbance_gain``).
    ``horizon`` and the settings left out come from the scenario's controller block at each
    reset, else the paper's (:mod:`baselines.mpc_settings`). ``exchange_rounds``: rounds of plan
    exchange per step (:data:`EXCHANGE_ROUNDS` for the policy ``koopman-dmpc-exchange``).
    """
    if not isinstance(bundle, KoopmanBundle):
        bundle = load_bundle(preset if bundle is None else bundle, observables, grid=grid)
    KoopmanMpcController(bundle.models[0], horizon, formulation=formulation, **controller_kwargs)  # check up front

    def make_controller(model: EDMDc) -> KoopmanMpcController:
        return KoopmanMpcController(model, horizon, formulation=formulation, **controller_kwargs)

    rounds = check_exchange_rounds(exchange_rounds, "koopman_dmpc_policy")
    return _BundlePolicy(policy_name(formulation, rounds), make_controller, bundle, rounds)


class _BundlePolicy(DistributedPolicy):
    """A DistributedPolicy that gives controller i the bundle's model i, checks the bundle fits
    the env, and counts solver failures."""

    def __init__(self, name, make_controller: Callable[[EDMDc], KoopmanMpcController], bundle: KoopmanBundle,
                 exchange_rounds: int = 0):
        super().__init__(name, self._next_controller, exchange_rounds=exchange_rounds)
        self._make_controller = make_controller
        self._n_made = 0
        self.bundle = bundle

    def _next_controller(self) -> KoopmanMpcController:
        model = self.bundle.models[self._n_made]
        self._n_made += 1
        return self._make_controller(model)

    def reset(self, context: PolicyContext) -> None:
        n = len(self.bundle.models)
        if context.n_agents != n:
            raise ValueError(f"{self.name}: the Koopman bundle has {n} models but the env has "
                             f"{context.n_agents} inverters; fit models for this grid")
        if abs(context.control_period_s - self.bundle.control_period_s) > 1e-12:
            raise ValueError(
                f"{self.name}: the models were identified at T_s = {self.bundle.control_period_s} s but the "
                f"scenario runs at {context.control_period_s} s; identify at this period "
                f"(baselines.koopman.identify(control_period_s={context.control_period_s}))"
            )
        t0 = time.perf_counter()
        self._n_made = 0
        super().reset(context)
        self.setup_time_s = time.perf_counter() - t0

    @property
    def n_failures(self) -> int:
        return int(sum(c.n_failures for c in self.locals))

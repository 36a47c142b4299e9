"""Koopman-DMPC, the reference policy: one condensed QP per inverter on its Koopman model.

Each inverter's controller reads only its own observation (V_i, the neighbours' mean voltage,
its degree in the communication graph, its last input), lifts x = [V_i, Vbar_i] with its
model's observables and solves :class:`baselines.qp.CondensedMpcQp` (OSQP, set up once, then
``update`` + ``solve`` with warm start each step). The first input of the optimal sequence is
applied. A solver failure holds the last input and is counted (``n_failures``).

Two formulations ship:

* ``formulation="paper"``: the paper's cost with R u^2 and its plain predictions (leaves a
  steady voltage offset, as the paper's figures show);
* ``formulation="offset_free"`` (default): R (u_k - u_{k-1})^2 plus an output-disturbance
  estimate d = V_measured - V_predicted one step earlier, added to every prediction, so that
  the model's steady error does not become a voltage offset.
"""

from __future__ import annotations

import time

import numpy as np

from baselines.edmd import EDMDc
from baselines.koopman import KoopmanBundle, load_bundle
from baselines.qp import CondensedMpcQp
from mg_envs.errors import did_you_mean
from mg_envs.policy import DistributedPolicy, PolicyContext

FORMULATIONS = ("offset_free", "paper")


class KoopmanMpcController:
    """One inverter's Koopman MPC (see the module docstring).

    Args:
        model: this inverter's fitted :class:`EDMDc`.
        horizon: H_p (steps).
        q_weight, r_weight, s_weight: Q, R, S of the cost (paper: 1, 5, 0.2).
        formulation: ``"offset_free"`` or ``"paper"``.
        v_min_v, v_max_v: the soft voltage box (V); default 0.95 and 1.05 V_ref.
        disturbance_gain: filter gain of the disturbance estimate (1: take the last error).
    """

    def __init__(self, model: EDMDc, horizon: int = 3, *, q_weight: float = 1.0, r_weight: float = 5.0,
                 s_weight: float = 0.2, formulation: str = "offset_free", v_min_v: float | None = None,
                 v_max_v: float | None = None, disturbance_gain: float = 1.0):
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation={formulation!r}{did_you_mean(formulation, FORMULATIONS)}; "
                             f"expected one of {FORMULATIONS}")
        if not 0 < disturbance_gain <= 1:
            raise ValueError(f"disturbance_gain={disturbance_gain!r}: expected a value in (0, 1]")
        self.model = model
        self.horizon = horizon
        self.weights = (q_weight, r_weight, s_weight)
        self.formulation = formulation
        self.box = (v_min_v, v_max_v)
        self.gain = disturbance_gain
        self.n_failures = 0
        self.last_solver_time_s = np.nan

    def reset(self, context: PolicyContext, index: int) -> None:
        self.index = index
        self.spec = context.obs_spec
        self.v_ref = float(context.v_ref_v[index])
        self.u_max = float(context.u_max_v[index])
        self.degree = float(context.adjacency[index].sum())
        v_min = 0.95 * self.v_ref if self.box[0] is None else float(self.box[0])
        v_max = 1.05 * self.v_ref if self.box[1] is None else float(self.box[1])
        q, r, s = self.weights
        self.qp = CondensedMpcQp(
            self.model.A_, self.model.B_, self.model.C_[:2], self.horizon, q_weight=q, r_weight=r,
            s_weight=s, input_term="u" if self.formulation == "paper" else "delta_u",
            u_min=-self.u_max, u_max=self.u_max, v_min=v_min, v_max=v_max, degree=self.degree,
        )
        self._ab = (self.model.A_, self.model.B_[:, 0], self.model.C_[:2])
        self.u_v = 0.0
        self.offset = np.zeros(2)
        self._predicted = None
        self.n_failures = 0
        self.last_solver_time_s = np.nan

    def act(self, observation) -> float:
        phys = self.spec.decode(observation, self.index)
        v, vbar, degree = float(phys["v"]), float(phys["v_nbr"]), float(phys["degree"])
        if degree != self.degree:
            self.degree = degree
            self.qp.set_degree(degree)
        x = np.array([[v, vbar]])
        psi = self.model.lift(x)[0]
        if self.formulation == "offset_free" and self._predicted is not None:
            err = x[0] - self._predicted
            self.offset = self.offset + self.gain * (err - self.offset) if self.gain < 1 else err
        res = self.qp.solve(psi, self.v_ref, self.u_v, offset=self.offset[0], offset_n=self.offset[1])
        self.last_solver_time_s = res.solve_time_s
        if res.ok:
            self.u_v = float(np.clip(res.u[0], -self.u_max, self.u_max))
        else:
            self.n_failures += 1
        A, b, C = self._ab
        self._predicted = C @ (A @ psi + b * self.u_v)
        return self.u_v / self.u_max


def koopman_dmpc_policy(bundle: KoopmanBundle | str | None = None, *, preset: str = "paper",
                        observables: str = "paper+const", horizon: int = 3, formulation: str = "offset_free",
                        **controller_kwargs) -> DistributedPolicy:
    """The Koopman-DMPC policy: one :class:`KoopmanMpcController` per inverter.

    ``bundle`` is a :class:`KoopmanBundle`, a path to a bundle file, or None for the shipped
    models of ``preset`` and ``observables``.
    """
    if not isinstance(bundle, KoopmanBundle):
        bundle = load_bundle(preset if bundle is None else bundle, observables)
    models = bundle.models
    counter = iter(range(10**9))

    def make_local():
        i = next(counter) % len(models)
        return KoopmanMpcController(models[i], horizon, formulation=formulation, **controller_kwargs)

    name = "koopman-dmpc" if formulation == "offset_free" else "koopman-dmpc-paper"
    policy = _BundlePolicy(name, make_local, bundle)
    policy._counter_reset = lambda: None
    return policy


class _BundlePolicy(DistributedPolicy):
    """A DistributedPolicy that checks the bundle fits the env and counts solver failures."""

    def __init__(self, name, make_local, bundle: KoopmanBundle):
        super().__init__(name, make_local)
        self.bundle = bundle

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
        super().reset(context)
        self.setup_time_s = time.perf_counter() - t0

    @property
    def n_failures(self) -> int:
        return int(sum(c.n_failures for c in self.locals))

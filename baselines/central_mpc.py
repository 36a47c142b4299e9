"""Centralised Koopman MPC: one QP over every inverter, for contrast with the distributed one.

The plant model is the per-inverter Koopman models of a bundle, stacked: inverter i predicts its
own voltage ``V_i,k = phi_i psi_i + gamma_i u_i + d_i`` (k = 1..H, volts) exactly as its
Koopman-DMPC controller does (same lifted model, same output-disturbance estimate ``d_i``, same
Delta-u input term). What changes is who solves: one controller sees every observation and
solves for every input at once, and the consensus term couples the inverters through the
*predicted* voltages of the neighbours instead of each inverter's own model of its neighbour
mean. The cost is the DMPC's summed over inverters::

    sum_i sum_k  Q (V_i,k - V_ref,i)^2 + R (u_i,k-1 - u_i,k-2)^2 + S ((L V_k)_i)^2 + slack terms

with ``(L V)_i = d_i V_i - sum_j a_ij V_j = d_i (V_i - Vbar_i)``, the DMPC's consensus term. The
voltage box (by default 0.95..1.05 V_ref,i) is soft (one slack per inverter and step), the inputs are
bounded by +-u_max,i.

Condensed over ``z = [u (N H), s (N H)]`` the Hessian is ``2 (Gamma^T (Q I + S Lh^T Lh) Gamma +
R I_N (x) E^T E)`` with ``Gamma`` block diagonal and ``Lh = L (x) I_H``: sparse, with the
pattern of the communication graph's two-hop neighbourhoods. OSQP sets it up once; each step
only the linear term and the bounds change (``update`` + warm-started ``solve``). A change of
the communication graph changes the Hessian's pattern, so the problem is set up again then.

Its cost per step grows with the number of inverters (one problem of N H inputs), where each
Koopman-DMPC inverter solves an H-input problem whatever N: ``benchmarks/bench_scale_controllers.py``
measures both.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from baselines.koopman import KoopmanBundle, load_bundle
from baselines.koopman_dmpc import scalar_lift
from baselines.mpc_settings import MpcSettings, given_settings, resolve_settings
from mg_envs.sim.observation import OBS_FIELDS
from mg_envs.policy import PolicyContext

_I_V, _I_VNBR = OBS_FIELDS.index("v_dev"), OBS_FIELDS.index("v_nbr_dev")
_OK_STATUSES = ("solved", "solved inaccurate")
_INF = 1e30


def _prediction_blocks(model, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(phi (H, n_lift), gamma (H, H)): V_k = phi[k-1] psi0 + (gamma u)[k-1] for k = 1..H."""
    a, b, c0 = model.A_, model.B_[:, 0], model.C_[0]
    phi, markov = [], []
    row = c0.copy()
    for _ in range(horizon):
        markov.append(float(row @ b))  # C A^k B, k = 0..H-1
        row = row @ a
        phi.append(row.copy())  # C A^(k+1)
    gamma = np.zeros((horizon, horizon))
    rows, cols = np.tril_indices(horizon)
    gamma[rows, cols] = np.array(markov)[rows - cols]
    return np.array(phi), gamma


class CentralKoopmanMpc:
    """The centralised MPC policy (see the module docstring).

    Args:
        bundle: a :class:`KoopmanBundle` with one model per inverter of the grid.
        horizon: H_p (steps).
        q_weight, r_weight, s_weight: Q, R, S, as the DMPC's.
        v_min_v, v_max_v: the soft voltage box (V).
        slack_weight: quadratic slack penalty (1/V^2), as the DMPC's QP.
        eps_abs, eps_rel: OSQP tolerances (the DMPC's 1e-7).
        osqp_settings: further OSQP settings, e.g. ``{"max_iter": 20000}``.

    ``horizon``, the weights and the box left at None are resolved at every ``reset`` as the
    DMPC's are (:func:`baselines.mpc_settings.resolve_settings`: the argument, else the
    scenario's controller block, else H_p = 3, Q = 1, R = 5, S = 0.2, box 0.95-1.05 V_ref,i).

    Attributes:
        settings: (n_inv,) the :class:`~baselines.mpc_settings.MpcSettings` in force per inverter.
        n_failures: solver failures since ``reset`` (each one held the last inputs).
        last_step_time_s, last_solver_time_s: the last step's whole time and OSQP's solve time
            (s); every inverter waits for this one solve (``rollout`` also times ``act`` itself).
        setup_time_s: time to build and factor the QP at ``reset`` (s).
    """

    needs_model = False

    def __init__(self, bundle: KoopmanBundle, horizon: int | None = None, *, q_weight: float | None = None,
                 r_weight: float | None = None, s_weight: float | None = None, v_min_v: float | None = None,
                 v_max_v: float | None = None, slack_weight: float = 1e4, eps_abs: float = 1e-7,
                 eps_rel: float = 1e-7, osqp_settings: dict[str, Any] | None = None):
        self.given = given_settings("central-mpc", horizon=horizon, q_weight=q_weight, r_weight=r_weight,
                                    s_weight=s_weight, v_min_v=v_min_v, v_max_v=v_max_v)
        if not (np.isfinite(slack_weight) and slack_weight > 0):
            raise ValueError(f"slack_weight={slack_weight!r}: expected a positive weight")
        self.name = "central-mpc"
        self.bundle = bundle
        self.horizon = horizon
        self.settings: tuple[MpcSettings, ...] = ()
        self.slack_weight = float(slack_weight)
        self.osqp_settings = dict(verbose=False, warm_starting=True, polishing=False, eps_abs=eps_abs, eps_rel=eps_rel)
        self.osqp_settings.update(osqp_settings or {})
        first = bundle.models[0].observables
        self._shared_lift = all(m.observables == first for m in bundle.models)
        self._lifts = None if self._shared_lift else [scalar_lift(m.observables) for m in bundle.models]
        self.n_failures = 0
        self.setup_time_s = 0.0

    # ------------------------------------------------------------------ set-up
    def reset(self, context: PolicyContext) -> None:
        t0 = time.perf_counter()
        n = len(self.bundle.models)
        if context.n_agents != n:
            raise ValueError(f"{self.name}: the Koopman bundle has {n} models but the env has {context.n_agents} "
                             "inverters; fit models for this grid (python -m baselines.koopman --grid NAME)")
        if abs(context.control_period_s - self.bundle.control_period_s) > 1e-12:
            raise ValueError(f"{self.name}: the models were identified at T_s = {self.bundle.control_period_s} s "
                             f"but the scenario runs at {context.control_period_s} s; identify at this period")
        self.settings = tuple(resolve_settings(context, i, self.given, self.name) for i in range(n))
        first = self.settings[0]
        h = self.horizon = first.horizon
        self.q, self.r, self.s = first.q_weight, first.r_weight, first.s_weight
        self.agents = context.agents
        self.n = n
        self.v_ref = np.asarray(context.v_ref_v, dtype=float).copy()
        self.u_max = np.asarray(context.u_max_v, dtype=float).copy()
        scales = context.obs_spec.scales()
        self._scale_v, self._scale_vnbr = scales[:, _I_V].copy(), scales[:, _I_VNBR].copy()
        self._obs_v_ref = np.asarray(context.obs_spec.v_ref_v, dtype=float).copy()
        blocks = [_prediction_blocks(m, h) for m in self.bundle.models]
        self._phi = sp.block_diag([b[0] for b in blocks], format="csr")  # (N H, N n_lift)
        self._gamma = sp.block_diag([b[1] for b in blocks], format="csc")  # (N H, N H)
        # one-step prediction of V_i for the disturbance estimate: (C A)_i psi_i + (C B)_i u_i
        self._ca = np.array([m.C_[0] @ m.A_ for m in self.bundle.models])  # (N, n_lift)
        self._cb = np.array([float(m.C_[0] @ m.B_[:, 0]) for m in self.bundle.models])
        v_min = np.array([st.v_min_v for st in self.settings])
        v_max = np.array([st.v_max_v for st in self.settings])
        self._v_min_i, self._v_max_i = v_min, v_max
        self._v_min, self._v_max = np.repeat(v_min, h), np.repeat(v_max, h)
        self._v_ref_stack = np.repeat(self.v_ref, h)
        self._first = np.arange(n) * h  # index of u_i,0 in z
        self.u_v = np.zeros(n)
        self._off = np.zeros(n)
        self._predicted: np.ndarray | None = None
        self.n_failures = 0
        self._setup(np.asarray(context.adjacency, dtype=float))
        self.last_step_time_s = self.last_solver_time_s = np.nan
        self.setup_time_s = time.perf_counter() - t0

    def set_communication_graph(self, adjacency: np.ndarray) -> None:
        """The graph changed: rebuild the consensus term and set OSQP up again (its pattern changes)."""
        self._setup(np.asarray(adjacency, dtype=float))

    def _setup(self, adjacency: np.ndarray) -> None:
        n, h = self.n, self.horizon
        adj = sp.csr_matrix(adjacency)
        lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        self._laplacian = lap.tocsr()
        lh = sp.kron(lap, sp.identity(h), format="csc")
        weight = self.q * sp.identity(n * h, format="csc") + self.s * (lh.T @ lh)
        diff = sp.identity(h, format="csc") - sp.eye(h, k=-1, format="csc")
        e2 = sp.kron(sp.identity(n), diff.T @ diff, format="csc")
        gt_w = (self._gamma.T @ weight).tocsc()
        p_uu = 2.0 * (gt_w @ self._gamma + self.r * e2)
        p = sp.block_diag([p_uu, 2.0 * self.slack_weight * sp.identity(n * h)], format="csc")
        self._p_full = p
        self._grad_free = (2.0 * gt_w).tocsr()  # times the free response (V)
        self._grad_ref = 2.0 * self.q * (self._gamma.T @ self._v_ref_stack)
        eye, zero = sp.identity(n * h, format="csc"), sp.csc_matrix((n * h, n * h))
        a_con = sp.vstack([sp.hstack([eye, zero]), sp.hstack([self._gamma, eye]),
                           sp.hstack([self._gamma, -eye]), sp.hstack([zero, eye])], format="csc")
        u_lo, u_hi = np.repeat(-self.u_max, h), np.repeat(self.u_max, h)
        self._q = np.zeros(2 * n * h)
        self._l = np.concatenate([u_lo, np.zeros(n * h), np.full(n * h, -_INF), np.zeros(n * h)])
        self._u = np.concatenate([u_hi, np.full(n * h, _INF), np.zeros(n * h), np.full(n * h, _INF)])
        self._prob = osqp.OSQP()
        self._prob.setup(sp.triu(p, format="csc"), self._q, a_con, self._l, self._u, **self.osqp_settings)

    def cost(self, v, u, u_prev) -> float:
        """The objective this MPC minimises, at given trajectories of every inverter.

        ``v``: (n_inv, H) voltages at steps 1..H (V); ``u``: (n_inv, H) inputs u_0..u_{H-1}
        (V); ``u_prev``: (n_inv,) the inputs applied last (V). The consensus term is over the
        graph in force; the slacks take their optimal values, each inverter's box violation.
        It is the DMPC's cost summed over the inverters, each with the neighbours' mean of
        these voltages as its V̄ (:meth:`baselines.koopman_dmpc.KoopmanMpcController.cost`).
        """
        n, h = self.n, self.horizon
        v, u = np.asarray(v, dtype=float), np.asarray(u, dtype=float)
        u_prev = np.asarray(u_prev, dtype=float).reshape(-1)
        if v.shape != (n, h) or u.shape != (n, h) or u_prev.shape != (n,):
            raise ValueError(f"expected v and u of shape ({n}, {h}) and u_prev of ({n},) but found "
                             f"{v.shape}, {u.shape} and {u_prev.shape}")
        e = u - np.concatenate([u_prev[:, None], u[:, :-1]], axis=1)
        lv = self._laplacian @ v  # (L V_k)_i
        slack = np.maximum(0.0, np.maximum(self._v_min_i[:, None] - v, v - self._v_max_i[:, None]))
        return float(self.q * ((v - self.v_ref[:, None]) ** 2).sum() + self.r * (e**2).sum()
                     + self.s * (lv**2).sum() + self.slack_weight * (slack**2).sum())

    # ------------------------------------------------------------------ step
    def _lift(self, v: np.ndarray, vbar: np.ndarray) -> np.ndarray:
        if self._shared_lift:
            return self.bundle.models[0].observables(np.stack([v, vbar], axis=1))
        return np.array([f(a, b) for f, a, b in zip(self._lifts, v.tolist(), vbar.tolist())])

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        obs = np.stack([np.asarray(observations[a], dtype=float) for a in self.agents])
        v = obs[:, _I_V] * self._scale_v + self._obs_v_ref
        vbar = obs[:, _I_VNBR] * self._scale_vnbr + self._obs_v_ref
        n, h = self.n, self.horizon
        solver_time = 0.0
        if np.isfinite(v).all() and np.isfinite(vbar).all():
            psi = self._lift(v, vbar)  # (N, n_lift)
            if self._predicted is not None:
                self._off = v - self._predicted
            v_free = self._phi @ psi.ravel() + np.repeat(self._off, h)
            grad = self._grad_free @ v_free - self._grad_ref
            grad[self._first] -= 2.0 * self.r * self.u_v
            self._q[: n * h] = grad
            self._l[n * h: 2 * n * h] = self._v_min - v_free
            self._u[2 * n * h: 3 * n * h] = self._v_max - v_free
            self._prob.update(q=self._q, l=self._l, u=self._u)
            try:
                res = self._prob.solve(raise_error=False)
                solver_time, status = float(res.info.solve_time), res.info.status
            except (ValueError, ArithmeticError, RuntimeError) as exc:  # a solver error: counted, inputs held
                res, solver_time, status = None, 0.0, f"solver error: {exc}"
            if status in _OK_STATUSES and np.isfinite(res.x[self._first]).all():
                self.u_v = np.clip(res.x[self._first], -self.u_max, self.u_max)
            else:
                self.n_failures += 1
            self._predicted = (self._ca * psi).sum(axis=1) + self._cb * self.u_v
        else:  # nothing to solve on: hold the inputs, keep the disturbance estimate clean
            self.n_failures += 1
            self._predicted = None
        actions = self.u_v / self.u_max
        self.last_step_time_s = time.perf_counter() - t0
        self.last_solver_time_s = solver_time
        return {a: np.array([actions[i]], dtype=np.float32) for i, a in enumerate(self.agents)}


def central_mpc_policy(bundle: KoopmanBundle | str | None = None, *, preset: str | None = "paper",
                       observables: str = "paper+const", grid: str | None = None, horizon: int | None = None,
                       **kwargs) -> CentralKoopmanMpc:
    """The centralised MPC on ``bundle`` (a bundle, a bundle file, or None: the shipped models of
    ``grid`` and ``preset``, None: the grid's default); ``kwargs`` go to :class:`CentralKoopmanMpc`."""
    if not isinstance(bundle, KoopmanBundle):
        bundle = load_bundle(preset if bundle is None else bundle, observables, grid=grid)
    return CentralKoopmanMpc(bundle, horizon, **kwargs)

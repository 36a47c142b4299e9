"""Koopman-DMPC for a whole vector env: every row x inverter in one compiled call.

The same controller as :mod:`baselines.koopman_dmpc` (one condensed QP per inverter on its
Koopman model, the same settings, the same per-inverter state), but held as arrays of shape
``(n_envs, n_inv)`` and stepped by one numba kernel: decode the observation, lift, update the
offset-free disturbance estimate, build the QP's linear term and bounds, solve it with the dual
active-set solver of :mod:`baselines.batched_qp`, clip, predict. Each inverter still reads only
its own observation.

The per-inverter controllers are built the usual way (:func:`~baselines.koopman_dmpc.koopman_dmpc_policy`
and its ``reset``), so every setting is resolved exactly as for the OSQP path; their QP data are
then read once (:func:`~baselines.batched_dmpc_kernel.condensed_qp_terms`,
:func:`~baselines.batched_dmpc_kernel.controller_terms`) and stepped by the kernel of
:mod:`baselines.batched_dmpc_kernel`. The Hessian depends on the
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

import numpy as np

# the kernel's array layout is shared with the policy that fills the arrays; OFF is the policy's
# last_status of a tripped inverter, and agents.imitation reads the prediction fields of the state
# (_S_PRED_V, _S_PRED_N, _S_HAS_PRED) from here
from baselines.batched_dmpc_kernel import (  # noqa: F401
    _C_GAIN, _C_OBS_V_REF, _C_Q_SLACK, _C_SCALE_DEG, _C_SCALE_V, _C_SCALE_VNBR, _C_U_HI, _C_U_LO, _C_U_MAX, _C_V_REF,
    _S_DEGREE, _S_HAS_PRED, _S_NEED, _S_PRED_N, _S_PRED_V, _S_U, OFF, _dmpc_rows, condensed_qp_terms,
    controller_terms, lift_codes,
)
from baselines.batched_qp import STATUS_NAMES, factor_hessian
from baselines.numba_runtime import PARALLEL_MIN, compile_notice, run_chunks
from baselines.koopman import KoopmanBundle, load_bundle
from baselines.koopman_dmpc import koopman_dmpc_policy
from mg_envs.evaluation import policy_factory
from mg_envs.policy import PolicyContext
from mg_envs.sim.observation import OBS_DIM

__all__ = ["OFF", "BatchedKoopmanDmpc", "batched_koopman_dmpc_policy"]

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

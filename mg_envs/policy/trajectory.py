"""The record of one episode of a policy: signals, events, timing, and its metrics.

:func:`mg_envs.policy.harness.rollout` returns a :class:`Trajectory`; :meth:`Trajectory.metrics`
computes the metrics of :mod:`mg_envs.policy.metrics` over it (the evaluation layer re-exports
them as :mod:`mg_envs.evaluation.metrics`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mg_envs.policy.metrics import compute_metrics
from mg_envs.policy.vf_metrics import compute_vf_metrics
from mg_envs.sim.reward import RewardWeights


@dataclass
class Trajectory:
    """Signals of one episode. Row 0 is t = 0 (after reset); row k the end of step k.

    Arrays of shape (T + 1, n_inv) unless stated: ``v`` (V), ``p`` (W), ``q`` (var),
    ``omega`` (rad/s), ``u`` (V), ``lv`` ((L V)_i, V), ``actions`` (normalised), ``rewards``.
    ``t_s`` (T + 1,). ``events`` lists (t_s, label).

    Timing, one row per step k = 1..T (s):

    * ``act_time_fleet_s`` (T,): wall time of ``policy.act`` for the whole fleet, measured by
      :func:`rollout` around the call, the same way for every policy.
    * ``cycle_time_s`` (T, n_inv): per inverter, one local controller's computation (exchange
      rounds included), measured by :class:`DistributedPolicy`; all NaN for any other policy,
      whose inverters are not computed separately.
    * ``solver_time_s`` (T, n_inv): per inverter, the solver's own time as the local controller
      reports it (DistributedPolicy only); NaN where not reported.
    """

    policy: str
    scenario: str
    preset: str
    physics: str
    seed: int | None
    agents: tuple[str, ...]
    v_ref_v: np.ndarray
    n_v_per_var: np.ndarray
    t_s: np.ndarray
    v: np.ndarray
    p: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    u: np.ndarray
    lv: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    events: list[tuple[float, str]] = field(default_factory=list)
    failure: str | None = None
    solver_time_s: np.ndarray | None = None
    cycle_time_s: np.ndarray | None = None
    act_time_fleet_s: np.ndarray | None = None
    weights: RewardWeights = field(default_factory=RewardWeights)
    #: (T + 1, n_inv) loading |S| / S_n, when the preset rates its inverters (None otherwise)
    loading: np.ndarray | None = None
    #: the voltage-and-frequency task: ``"voltage_frequency"``, the frequency input u_omega (T + 1,
    #: n_inv) (rad/s) and the frequency droop gains m (n_inv,) (rad/s per W); None in the voltage task
    task: str = "voltage"
    u_omega: np.ndarray | None = None
    m_rad_s_per_w: np.ndarray | None = None

    def vf_metrics(self) -> dict:
        """:func:`mg_envs.policy.vf_metrics.compute_vf_metrics` over steps 1..T (the V+f task's metrics)."""
        if self.u_omega is None:
            raise ValueError(f"vf_metrics: this trajectory is of task {self.task!r}; the V+f metrics need a "
                             "rollout of task='voltage_frequency'")
        return compute_vf_metrics(
            self.t_s[1:], self.v[1:], self.p[1:], self.q[1:], self.omega[1:], self.u[1:], self.u_omega[1:],
            self.v_ref_v, self.m_rad_s_per_w, self.n_v_per_var, self.event_times_s,
            dt_s=float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else None,
        )

    @property
    def event_times_s(self) -> list[float]:
        """Times of the events after t = 0 (those at t = 0 are part of the initial state)."""
        return sorted({t for t, _ in self.events if t > 0})

    def metrics(self, weights=None) -> dict:
        """:func:`mg_envs.policy.metrics.compute_metrics` over steps 1..T.

        ``weights`` default to the env's reward weights, so ``episode_cost`` is the cost the
        rewards of this episode were made of.
        """
        weights = self.weights if weights is None else weights
        return compute_metrics(
            self.t_s[1:], self.v[1:], self.q[1:], self.u[1:], self.lv[1:], self.v_ref_v,
            self.n_v_per_var, self.event_times_s, weights=weights,
            act_time_fleet_s=self.act_time_fleet_s, cycle_time_per_inverter_s=self.cycle_time_s,
            solver_time_per_inverter_s=self.solver_time_s,
            dt_s=float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else None,
            loading=None if self.loading is None else self.loading[1:],
        )

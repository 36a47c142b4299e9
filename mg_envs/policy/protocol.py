"""The policy protocol: what every controller is, and one made of a local controller per inverter.

A policy is told up front what a controller may know (:class:`mg_envs.policy.context.PolicyContext`)
and then maps the PettingZoo observation dict to an action dict (:class:`Policy`). Distributed
controllers are built from one :class:`LocalController` per inverter that sees only its own
observation vector (:class:`DistributedPolicy`); those that exchange plans get one message endpoint
per inverter (:mod:`mg_envs.policy.messages`). Nothing a policy is handed leads to the env.
"""

from __future__ import annotations

from time import perf_counter
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from mg_envs.policy.context import PolicyContext
from mg_envs.sim.observation import OBS_FIELDS

_DEGREE = OBS_FIELDS.index("degree")


@runtime_checkable
class Policy(Protocol):
    """The interface of every controller: baselines and trained agents alike.

    ``reset(context)`` is called once before each episode, then ``act(observations)`` once per
    control step with the PettingZoo observation dict ({agent: (OBS_DIM,) float32, read-only});
    it returns {agent: (1,) action in [-1, 1]}. That is all a policy is given, besides the
    optional hooks below; nothing it is given leads to the env, its scenario or its generators.

    Optional hooks (:func:`rollout` calls them when the policy defines them):

    * ``needs_model = True``: the context carries the nominal network (:class:`NominalModel`);
    * ``set_communication_graph(adjacency)``: the message layer's notification, after the fact,
      that the communication links changed (a read-only (n_inv, n_inv) 0/1 copy);
    * ``set_endpoints(endpoints)`` with ``exchange_rounds`` (int >= 0) and, when that is > 0,
      ``refine(round_index) -> actions``: one :class:`mg_envs.policy.messages.Endpoint` per inverter,
      given after every ``reset``; after ``act`` the harness runs ``exchange_rounds`` rounds, each
      moving the outboxes to the neighbours' inboxes through the env's channel and then calling
      ``refine`` (:mod:`mg_envs.policy.messages`).
    """

    name: str

    def reset(self, context: PolicyContext) -> None: ...

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


class LocalController(Protocol):
    """One inverter's controller: sees only its own observation vector.

    A controller that exchanges plans also has ``plan() -> array | None`` (what it sends its
    neighbours) and ``refine(neighbour_plans: list[array]) -> float`` (re-solve on what arrived).
    """

    def reset(self, context: PolicyContext, index: int) -> None: ...

    def act(self, observation: np.ndarray) -> float: ...


def check_exchange_rounds(value, where: str) -> int:
    """``value`` as a number of exchange rounds (an int >= 0), else ValueError naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{where}: exchange_rounds={value!r}: expected an integer >= 0")
    return int(value)


class DistributedPolicy:
    """A policy made of one :class:`LocalController` per inverter.

    Each local controller gets only its own observation. With ``exchange_rounds > 0`` and local
    controllers that offer ``plan()`` and ``refine(neighbour_plans)``, the policy exchanges
    plans through the endpoints the harness gives it (:meth:`set_endpoints`,
    :mod:`mg_envs.policy.messages`): ``act`` writes each controller's ``plan()`` into its endpoint's
    outbox; the harness delivers them through the env's channel (communication graph, link
    state, drop and delay, as the measurements); :meth:`refine` hands each controller the plans
    in its inbox (neighbour order), takes the refined action and writes the next plan. The
    controllers never call each other: a Jacobi step on what the channel delivered. Without
    endpoints (``act`` called outside a harness) no plan is exchanged; a loop of your own drives
    the rounds with :class:`PolicyStepper` and a :class:`mg_envs.policy.messages.GraphChannel`.

    Measures, per step and inverter, the wall time of each local controller's own computation:
    ``act``, every ``plan`` and every ``refine`` of the step (``last_cycle_time_s``, (n_inv,) s),
    and collects, when the controller reports one, its solver-only time (``last_solver_time_s``,
    (n_inv,) s, from the local controller's attribute of that name; NaN where absent). Only a
    DistributedPolicy has these per-inverter times: :func:`rollout` reads them from no other
    policy.

    ``neighbours`` lists each inverter's neighbours in the context's graph, then in whatever
    :meth:`set_communication_graph` last reported (informational: the exchange goes by what
    arrives).
    """

    def __init__(self, name: str, make_local: Callable[[], Any], exchange_rounds: int = 0):
        self.name = name
        self._make_local = make_local
        self.exchange_rounds = check_exchange_rounds(exchange_rounds, name)
        self.locals: list[Any] = []
        self.agents: tuple[str, ...] = ()
        self.neighbours: list[np.ndarray] = []
        self.endpoints: tuple = ()
        self.last_cycle_time_s = np.zeros(0)
        self.last_solver_time_s = np.zeros(0)
        self._out = np.zeros(0)
        self._off: list[bool] = []

    def reset(self, context: PolicyContext) -> None:
        self.endpoints = ()
        self.agents = context.agents
        self.locals = [self._make_local() for _ in context.agents]
        for i, ctrl in enumerate(self.locals):
            ctrl.reset(context, i)
        if self.exchange_rounds and not all(hasattr(c, "plan") and hasattr(c, "refine") for c in self.locals):
            raise TypeError(f"{self.name}: exchange_rounds={self.exchange_rounds} needs local controllers "
                            "with plan() and refine(neighbour_plans)")
        self.set_communication_graph(context.adjacency)
        n = len(self.agents)
        self.last_cycle_time_s = np.zeros(n)
        self.last_solver_time_s = np.full(n, np.nan)
        # one action per inverter; two, (a_V, a_omega), in the voltage-and-frequency task
        self._out = np.zeros((n, 2)) if getattr(context, "task", "voltage") == "voltage_frequency" else np.zeros(n)
        self._off = [False] * n

    def set_endpoints(self, endpoints) -> None:
        """The inverters' message endpoints for this episode (one per inverter, agent order)."""
        endpoints = tuple(endpoints)
        if len(endpoints) != len(self.agents):
            raise ValueError(f"{self.name}: got {len(endpoints)} endpoints for {len(self.agents)} inverters; "
                             "expected one per inverter (call reset first)")
        self.endpoints = endpoints

    def set_communication_graph(self, adjacency: np.ndarray) -> None:
        """The links in force ((n_inv, n_inv) 0/1), as the message layer reports them."""
        self.neighbours = [np.flatnonzero(row) for row in np.asarray(adjacency)]

    def _send(self, i: int, ctrl) -> None:
        if self.endpoints:
            self.endpoints[i].outbox = ctrl.plan()

    def _put(self, i: int, value) -> None:
        """Store inverter i's action. In the voltage-and-frequency task a controller of the voltage
        task (one number) sets a_V and leaves a_omega at 0: the frequency is left to the droop."""
        out = self._out
        if out.ndim == 2 and np.ndim(value) == 0:
            out[i, 0] = value
            out[i, 1] = 0.0
        else:
            out[i] = value

    def _actions(self) -> dict[str, np.ndarray]:
        for i, ctrl in enumerate(self.locals):
            self.last_solver_time_s[i] = getattr(ctrl, "last_solver_time_s", np.nan)
        out = self._out
        if out.ndim == 2:
            return {agent: out[i].astype(np.float32) for i, agent in enumerate(self.agents)}
        return {agent: np.array([out[i]], dtype=np.float32) for i, agent in enumerate(self.agents)}

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self._out
        exchange = bool(self.exchange_rounds and self.endpoints)
        # a tripped inverter (degree field < 0, mg_envs.sim.fault_channel) is off: its controller
        # is not called and sends no plan
        self._off = off = [float(observations[agent][_DEGREE]) < 0 for agent in self.agents]
        for i, agent in enumerate(self.agents):
            if off[i]:
                out[i] = 0.0
                self.last_cycle_time_s[i] = 0.0
                if exchange:
                    self.endpoints[i].outbox = None
                continue
            ctrl = self.locals[i]
            t0 = perf_counter()
            self._put(i, ctrl.act(observations[agent]))
            if exchange:
                self._send(i, ctrl)
            self.last_cycle_time_s[i] = perf_counter() - t0
        return self._actions()

    def refine(self, round_index: int) -> dict[str, np.ndarray]:
        """Exchange round ``round_index``: each controller re-solves on the plans in its inbox."""
        if not self.endpoints:
            raise RuntimeError(f"{self.name}: refine() before set_endpoints(); the harness gives the "
                               "endpoints after reset")
        out, last = self._out, round_index >= self.exchange_rounds - 1
        for i, ctrl in enumerate(self.locals):
            if self._off[i]:
                continue
            inbox = self.endpoints[i].inbox
            t0 = perf_counter()
            self._put(i, ctrl.refine([inbox[j] for j in sorted(inbox)]))
            if not last:
                self._send(i, ctrl)
            self.last_cycle_time_s[i] += perf_counter() - t0
        return self._actions()

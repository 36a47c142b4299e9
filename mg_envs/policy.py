"""One protocol for every controller, and a rollout that runs any policy on any scenario.

A policy is told up front what a controller may know (:class:`PolicyContext`) and then maps the
PettingZoo observation dict to an action dict. Distributed controllers are built from one
:class:`LocalController` per inverter that sees only its own observation vector; those that
exchange plans get one message endpoint per inverter, filled by :func:`rollout` through the
env's channel (:mod:`mg_envs.messages`). Nothing a policy is handed leads to the env.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from time import perf_counter
from types import MappingProxyType
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from mg_envs.grids.network import base_loads, reduce_network
from mg_envs.sim.observation import OBS_FIELDS, ObservationSpec
from mg_envs.sim.physics import DroopParams
from mg_envs.sim.reward import RewardWeights


_DEGREE = OBS_FIELDS.index("degree")


@dataclass(frozen=True)
class NominalModel:
    """The nominal network, given only to model-based controllers (``needs_model = True``).

    A static fact of the grid and preset, the same for every scenario: every line of the grid
    closed and the preset's base load (:func:`mg_envs.grids.network.base_loads`, drawn at the
    nominal voltage) at every load bus of the grid (``Grid.load_buses``), nothing elsewhere. It is
    what a designer knows from the single-line diagram; it says nothing of the episode's realised
    loads, open lines or events, so a model-based controller has to learn the actual network from
    its measurements like any other.

    Attributes:
        g, b: (n_inv, n_inv) real and imaginary parts of that network Kron-reduced onto the
            inverter buses (S), read-only.
        params: the inverters' droop parameters (set points, gains, V_ref, filter constant),
            read-only copies.
        physics: ``"phasor"`` or ``"paper"``, the plant model of the env.
    """

    g: np.ndarray
    b: np.ndarray
    params: DroopParams
    physics: str


@dataclass(frozen=True)
class PolicyContext:
    """What a controller may know before the episode starts: static facts only.

    Nothing here depends on the scenario's events, their times, buses or load levels, nor on the
    realised initial loads and line status. Arrays are read-only copies.

    Attributes:
        agents: agent names in inverter order.
        control_period_s: T_s (s).
        u_max_v: (n_inv,) input scale: action 1 means u = u_max (V).
        v_ref_v: (n_inv,) voltage references (V).
        adjacency: (n_inv, n_inv) 0/1 communication graph at t = 0 (what the message layer knows
            of its own links when the episode starts). Later changes arrive through the
            observation (its ``degree``, ``v_nbr_dev``, ``consensus_err`` and ``q_share_err``
            fields) and through :meth:`Policy.set_communication_graph`.
        obs_spec: decodes observation vectors into physical quantities (its own read-only copy).
        controller: read-only mapping of the scenario's ``controller`` block (per-scenario
            settings such as ``horizon``, ``q_weight``, ``v_min_v``); empty when it has none.
        preset_name: ``"paper"``, ``"stressed"`` or a custom preset's name.
        model: the :class:`NominalModel`, or None (given only to policies that ask for it).
    """

    agents: tuple[str, ...]
    control_period_s: float
    u_max_v: np.ndarray
    v_ref_v: np.ndarray
    adjacency: np.ndarray
    obs_spec: ObservationSpec
    preset_name: str
    controller: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    model: NominalModel | None = None

    @property
    def n_agents(self) -> int:
        return len(self.agents)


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
      ``refine(round_index) -> actions``: one :class:`mg_envs.messages.Endpoint` per inverter,
      given after every ``reset``; after ``act`` the harness runs ``exchange_rounds`` rounds, each
      moving the outboxes to the neighbours' inboxes through the env's channel and then calling
      ``refine`` (:mod:`mg_envs.messages`).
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
    :mod:`mg_envs.messages`): ``act`` writes each controller's ``plan()`` into its endpoint's
    outbox; the harness delivers them through the env's channel (communication graph, link
    state, drop and delay, as the measurements); :meth:`refine` hands each controller the plans
    in its inbox (neighbour order), takes the refined action and writes the next plan. The
    controllers never call each other: a Jacobi step on what the channel delivered. Without
    endpoints (``act`` called outside a harness) no plan is exchanged; a loop of your own drives
    the rounds with :class:`PolicyStepper` and a :class:`mg_envs.messages.GraphChannel`.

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
        self._out = np.zeros(n)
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

    def _actions(self) -> dict[str, np.ndarray]:
        for i, ctrl in enumerate(self.locals):
            self.last_solver_time_s[i] = getattr(ctrl, "last_solver_time_s", np.nan)
        out = self._out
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
            out[i] = ctrl.act(observations[agent])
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
            out[i] = ctrl.refine([inbox[j] for j in sorted(inbox)])
            if not last:
                self._send(i, ctrl)
            self.last_cycle_time_s[i] += perf_counter() - t0
        return self._actions()


def _frozen(value):
    """A read-only deep copy of a JSON-like value: mappings -> MappingProxyType, lists -> tuples."""
    if isinstance(value, Mapping):
        return MappingProxyType({str(k): _frozen(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, np.ndarray):
        return _read_only(value)
    return value


def _read_only(a) -> np.ndarray:
    out = np.array(a, dtype=float, copy=True)
    out.flags.writeable = False
    return out


def nominal_model(env) -> NominalModel:
    """The :class:`NominalModel` of an env of this package: all lines closed, base load at every load bus."""
    core = env.core
    grid, preset = core.grid, core.preset
    p, q = base_loads(grid, preset)
    red = reduce_network(grid, np.ones(grid.n_lines, dtype=bool), p, q, core.v_nominal)
    params = DroopParams(*(_read_only(x) for x in core.params))
    return NominalModel(_read_only(red.y_red.real), _read_only(red.y_red.imag), params, core.physics)


def make_context(env, with_model: bool = False) -> PolicyContext:
    """The :class:`PolicyContext` of a reset PettingZoo env of this package.

    Reads only static facts: the grid, the preset, the scenario's control period and
    ``controller`` block, and the communication graph in force at t = 0 (after any t = 0
    events). ``with_model`` adds the :func:`nominal_model`.
    """
    core = env.core
    if core.needs_reset[0] or core.compiled[0] is None:
        raise RuntimeError("make_context: reset the env first (the communication graph at t = 0 is set by reset)")
    return PolicyContext(
        agents=tuple(core.agents), control_period_s=float(core.dt), u_max_v=_read_only(core.u_max),
        v_ref_v=_read_only(core.v_ref), adjacency=_read_only(core.adjacency[0]),
        obs_spec=ObservationSpec(_read_only(core.obs_spec.v_ref_v), _read_only(core.obs_spec.u_max_v), core.n_inv),
        preset_name=core.preset.name, controller=_frozen(core.scenario.controller or {}),
        model=nominal_model(env) if with_model else None,
    )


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

    @property
    def event_times_s(self) -> list[float]:
        """Times of the events after t = 0 (those at t = 0 are part of the initial state)."""
        return sorted({t for t, _ in self.events if t > 0})

    def metrics(self, weights=None) -> dict:
        """:func:`mg_envs.metrics.compute_metrics` over steps 1..T.

        ``weights`` default to the env's reward weights, so ``episode_cost`` is the cost the
        rewards of this episode were made of.
        """
        weights = self.weights if weights is None else weights
        from mg_envs.metrics import compute_metrics

        return compute_metrics(
            self.t_s[1:], self.v[1:], self.q[1:], self.u[1:], self.lv[1:], self.v_ref_v,
            self.n_v_per_var, self.event_times_s, weights=weights,
            act_time_fleet_s=self.act_time_fleet_s, cycle_time_per_inverter_s=self.cycle_time_s,
            solver_time_per_inverter_s=self.solver_time_s,
            dt_s=float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else None,
        )


class PolicyStepper:
    """The harness's side of one episode of a policy: ``step(observations)`` runs one control step.

    For a policy without ``set_endpoints`` a step is ``act``. For one with it, the stepper makes
    one :class:`mg_envs.messages.Endpoint` per inverter, hands them over with
    ``set_endpoints`` (create the stepper right after ``reset``), and a step is ``act`` followed
    by ``exchange_rounds`` rounds of ``channel.deliver(endpoints, round)`` and ``refine(round)``.
    ``channel`` is the delivery: :class:`mg_envs.messages.PlanChannel` of an env (what
    :func:`rollout` uses), or :class:`mg_envs.messages.GraphChannel` for a loop of your own.

    Attributes:
        rounds: the policy's ``exchange_rounds`` (0 without endpoints).
        endpoints: the endpoints, or None.
    """

    def __init__(self, policy, n_agents: int, channel=None):
        self.policy, self.channel = policy, channel
        self.rounds, self.endpoints = 0, None
        if not callable(getattr(policy, "set_endpoints", None)):
            return
        name = getattr(policy, "name", type(policy).__name__)
        rounds = check_exchange_rounds(getattr(policy, "exchange_rounds", 0), f"policy {name}")
        if rounds and not callable(getattr(policy, "refine", None)):
            raise TypeError(f"policy {name} has exchange_rounds={rounds} but no refine(round_index)")
        if rounds and channel is None:
            raise ValueError(f"policy {name} exchanges messages (exchange_rounds={rounds}): give a channel")
        from mg_envs.messages import Endpoint

        self.endpoints = tuple(Endpoint(i) for i in range(n_agents))
        policy.set_endpoints(self.endpoints)
        self.rounds = rounds

    def step(self, observations) -> tuple[dict, float]:
        """(actions, wall time in the policy's own calls (s)) of one control step."""
        policy = self.policy
        t0 = perf_counter()
        actions = policy.act(observations)
        elapsed = perf_counter() - t0
        for rnd in range(self.rounds):
            self.channel.deliver(self.endpoints, rnd)
            t0 = perf_counter()
            actions = policy.refine(rnd)
            elapsed += perf_counter() - t0
        return actions, elapsed


def _observation_copies(agents, values) -> dict[str, np.ndarray]:
    out = {}
    for agent, value in zip(agents, values):
        copy = np.array(value, dtype=np.float32)
        copy.flags.writeable = False
        out[agent] = copy
    return out


def rollout(policy: Policy, env=None, *, seed: int | None = 0, progress: bool = False,
            with_model: bool | None = None, **env_kwargs) -> Trajectory:
    """Run ``policy`` for one episode and return the :class:`Trajectory`.

    Args:
        policy: any object with ``reset(context)`` and ``act(observations)``.
        env: a PettingZoo env of this package; if None one is made from ``env_kwargs``
            (``scenario``, ``preset``, ``physics``, ``grid``, ``max_cycles``, ...).
        seed: passed to ``env.reset``.
        progress: show a tqdm progress bar.
        with_model: give the policy the nominal network model (default: the policy's
            ``needs_model`` attribute, False if absent).

    What the policy is given, and nothing else: :func:`make_context` before the episode, a
    read-only copy of the observation dict at every step, the notifications below and, for a
    policy that exchanges messages, its endpoints. Nothing reachable from any of them leads to
    the env, the simulator, the scenario or its schedule, the fault runtime or a random
    generator; the policy holds no callable into the harness.

    * ``set_communication_graph(adjacency)``, if defined: a notification when the communication
      links change. An event at t_e takes effect at the start of the interval [t_e, t_e + T_s),
      just after the sample at t_e, so the action for that interval is computed on the old
      links. The notification (a read-only (n_inv, n_inv) 0/1 copy of the links now in force,
      read from the env's state after the step, never from the scenario's schedule) comes right
      after that step, before the next ``act``: the first one whose observation was measured on
      the new links. A real message layer learns of a lost or new link the same way, one
      exchange later.
    * ``set_endpoints(endpoints)``, if defined: right after ``reset``, one
      :class:`mg_envs.messages.Endpoint` per inverter; after each ``act``, ``exchange_rounds``
      rounds of: deliver the outboxes through the env's channel (graph in force, link state,
      the step's drop draws, delay: :mod:`mg_envs.messages`), then ``refine(round)``, whose
      actions replace those of ``act``.

    Faults: the policy gets every inverter's observation under its own name (a tripped one's
    is flagged, :mod:`mg_envs.sim.fault_channel`), and only the live agents' actions go to the
    env, under their current PettingZoo names (``env.live_names()``). The signals are recorded
    from the env's state.

    Timing (see :class:`Trajectory`): the wall time of ``act`` plus every ``refine`` of the step
    for the whole fleet, for every policy (the delivery between them is the simulated network,
    not timed); per-inverter cycle and solver times only from a :class:`DistributedPolicy`.
    """
    if env is None:
        from mg_envs.envs.pettingzoo_env import parallel_env

        env = parallel_env(**env_kwargs)
    elif env_kwargs:
        raise TypeError(f"rollout: pass either env or env keywords, not both (got {sorted(env_kwargs)})")
    if not (hasattr(policy, "reset") and hasattr(policy, "act")):
        raise TypeError(f"rollout: {policy!r} is not a policy; it needs reset(context) and act(observations)")
    obs, infos = env.reset(seed=seed)
    core = env.core
    if with_model is None:
        with_model = bool(getattr(policy, "needs_model", False))
    policy.reset(make_context(env, with_model=with_model))
    agents = tuple(core.agents)
    from mg_envs.messages import PlanChannel

    stepper = PolicyStepper(policy, len(agents), PlanChannel(core, 0))
    names = getattr(env, "live_names", lambda: list(agents))
    n_steps = core.max_cycles
    rows = {k: [] for k in ("v", "p", "q", "omega", "u", "lv")}
    t_s, actions_log, rewards_log, events, solver_t, cycle_t, fleet_t = [], [], [], [], [], [], []
    per_inverter = isinstance(policy, DistributedPolicy)
    no_times = np.full(len(agents), np.nan)

    def record(obs, infos):
        t_s.append(core.time_s(0))
        for key in ("v", "p", "q", "omega", "u"):
            rows[key].append(getattr(core, key)[0].tolist())
        rows["lv"].append(core.consensus_error()[0].tolist())  # (L V)_i in float64, not the clipped float32 obs
        # events fire at the start of the step that just ended: at (steps - 1) T_s, or 0 at reset
        t_event = max(int(core.steps[0]) - 1, 0) * core.dt
        events.extend((t_event, e) for e in env.last_events())

    record(obs, infos)
    failure = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_steps, desc=f"{policy.name} on {core.scenario.name}", leave=False)
    notify = getattr(policy, "set_communication_graph", None)
    graph = core.adjacency[0].copy()

    def view(obs):
        if core.faults is None:
            return _observation_copies(list(obs), obs.values())
        return _observation_copies(agents, core.observations()[0])

    while env.agents:
        act, elapsed = stepper.step(view(obs))
        fleet_t.append(elapsed)
        current, live = names(), set(env.agents)
        obs, rew, term, trunc, infos = env.step(
            {name: act[a] for name, a in zip(current, agents) if name in live})
        # the message layer's notification: read from the links in force now, never the schedule
        if callable(notify) and not np.array_equal(core.adjacency[0], graph):
            graph = core.adjacency[0].copy()
            notify(_read_only(graph))
        actions_log.append([float(np.asarray(act[a]).reshape(-1)[0]) for a in agents])
        rewards_log.append([rew.get(name, 0.0) for name in current])
        solver_t.append(np.array(policy.last_solver_time_s, dtype=float) if per_inverter else no_times)
        cycle_t.append(np.array(policy.last_cycle_time_s, dtype=float) if per_inverter else no_times)
        record(obs, infos)
        failure = failure or env.failure_reason()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    sc = core.compiled[0].scenario
    return Trajectory(
        policy=getattr(policy, "name", type(policy).__name__), scenario=sc.name, preset=core.preset.name,
        physics=core.physics, seed=seed, agents=agents, v_ref_v=core.v_ref.copy(),
        n_v_per_var=core.params.n_v_per_var.copy(), t_s=np.array(t_s),
        **{k: np.array(v, dtype=float) for k, v in rows.items()},
        actions=np.array(actions_log, dtype=float).reshape(-1, len(agents)),
        rewards=np.array(rewards_log, dtype=float).reshape(-1, len(agents)),
        events=events, failure=failure, weights=core.weights,
        solver_time_s=np.array(solver_t).reshape(-1, len(agents)),
        cycle_time_s=np.array(cycle_t).reshape(-1, len(agents)),
        act_time_fleet_s=np.array(fleet_t, dtype=float),
    )

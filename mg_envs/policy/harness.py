"""The harness: a rollout that runs any policy on any scenario, and its side of one control step.

:func:`rollout` makes the env (or takes one), gives the policy its context
(:func:`mg_envs.policy.context.make_context`), steps the episode through a :class:`PolicyStepper`
(``act``, then the policy's rounds of plan exchange through the env's channel,
:mod:`mg_envs.policy.messages`) and records a :class:`mg_envs.policy.trajectory.Trajectory`.
"""

from __future__ import annotations

from time import perf_counter

import numpy as np

from mg_envs.envs.pettingzoo_env import parallel_env
from mg_envs.policy.context import make_context, read_only
from mg_envs.policy.messages import Endpoint, PlanChannel
from mg_envs.policy.protocol import DistributedPolicy, Policy, check_exchange_rounds
from mg_envs.policy.trajectory import Trajectory

#: the action a rollout gives a tripped inverter (the env ignores it)
_IGNORED = np.zeros(1, dtype=np.float32)
_IGNORED_VF = np.zeros(2, dtype=np.float32)  # the voltage-and-frequency task's (a_V, a_omega)


class PolicyStepper:
    """The harness's side of one episode of a policy: ``step(observations)`` runs one control step.

    For a policy without ``set_endpoints`` a step is ``act``. For one with it, the stepper makes
    one :class:`mg_envs.policy.messages.Endpoint` per inverter, hands them over with
    ``set_endpoints`` (create the stepper right after ``reset``), and a step is ``act`` followed
    by ``exchange_rounds`` rounds of ``channel.deliver(endpoints, round)`` and ``refine(round)``.
    ``channel`` is the delivery: :class:`mg_envs.policy.messages.PlanChannel` of an env (what
    :func:`rollout` uses), or :class:`mg_envs.policy.messages.GraphChannel` for a loop of your own.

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
      :class:`mg_envs.policy.messages.Endpoint` per inverter; after each ``act``, ``exchange_rounds``
      rounds of: deliver the outboxes through the env's channel (graph in force, link state,
      the step's drop draws, delay: :mod:`mg_envs.policy.messages`), then ``refine(round)``, whose
      actions replace those of ``act``.

    Faults: the policy gets every inverter's observation under its own name (a tripped one's
    is flagged, ``alive = 0``, :mod:`mg_envs.sim.fault_channel`), and the actions go to the env
    under the agents' current PettingZoo names (``env.live_names()``), a zero for a tripped
    inverter (the env ignores it). The signals are recorded
    from the env's state.

    Timing (see :class:`Trajectory`): the wall time of ``act`` plus every ``refine`` of the step
    for the whole fleet, for every policy (the delivery between them is the simulated network,
    not timed); per-inverter cycle and solver times only from a :class:`DistributedPolicy`.
    """
    if env is None:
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
    stepper = PolicyStepper(policy, len(agents), PlanChannel(core, 0))
    names = getattr(env, "live_names", lambda: list(agents))
    n_steps = core.max_cycles
    signals = ("v", "p", "q", "omega", "u") + (("u_omega",) if core.vf else ())
    rows = {k: [] for k in signals + ("lv",)}
    loading = [] if core.s_rated is not None else None
    t_s, actions_log, rewards_log, events, solver_t, cycle_t, fleet_t = [], [], [], [], [], [], []
    per_inverter = isinstance(policy, DistributedPolicy)
    no_times = np.full(len(agents), np.nan)

    def record(obs, infos):
        t_s.append(core.time_s(0))
        for key in signals:
            rows[key].append(getattr(core, key)[0].tolist())
        rows["lv"].append(core.consensus_error()[0].tolist())  # (L V)_i in float64, not the clipped float32 obs
        if loading is not None:
            loading.append(core.loading()[0].tolist())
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
        # a tripped inverter's action is ignored by the env: it gets a zero, never a policy's NaN
        off = core.faults.tripped[0] if core.faults is not None else np.zeros(len(agents), dtype=bool)
        ignored = _IGNORED_VF if core.vf else _IGNORED
        obs, rew, term, trunc, infos = env.step(
            {name: (ignored if off[i] else act[a]) for i, (name, a) in enumerate(zip(current, agents))
             if name in live})
        # the message layer's notification: read from the links in force now, never the schedule
        if callable(notify) and not np.array_equal(core.adjacency[0], graph):
            graph = core.adjacency[0].copy()
            notify(read_only(graph))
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
        act_time_fleet_s=np.array(fleet_t, dtype=float), task=core.task,
        m_rad_s_per_w=core.params.m_rad_s_per_w.copy() if core.vf else None,
        loading=None if loading is None else np.array(loading, dtype=float),
    )

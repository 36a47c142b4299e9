"""PettingZoo environment ``mg_envs/Microgrid-v0``: every droop-controlled inverter is an agent.

Description:
    Five grid-forming inverters with P-f / Q-V droop on the IEEE 14-bus topology (Toro et al.,
    "Data-Driven Distributed Voltage Control for Microgrids: A Koopman-based Approach").
    Each agent sets its own secondary voltage input u_i; the goal is to bring every voltage
    back to V_ref after load steps, line switching and communication-graph changes, while the
    voltages agree with the neighbours' (consensus) and reactive power stays shared.

Agents:
    ``inverter_1`` ... ``inverter_N`` (N = 5 on the paper's grid), in the paper's numbering.
    ``possible_agents`` and ``agents`` are these N names for the whole episode, trips included
    (``agent_names="fixed"``, the default; see Faults below).

Action space (per agent):
    ``Box(-1, 1, (1,), float32)``; u_i = u_max * a_i with u_max = 0.1 V_ref (about 17 V).
    In the voltage-and-frequency task (``task="voltage_frequency"``, registered as
    ``mg_envs/MicrogridVF-v0``) ``Box(-1, 1, (2,), float32)``: (a_V, a_omega), u_omega = 2 rad/s *
    a_omega by default (:mod:`mg_envs.sim.vf_task`).
    Out-of-range values are clipped and counted in ``infos[agent]["clip_count"]``; NaN/inf,
    a value that is not a real number (a string, bool, complex number, datetime, object), a
    wrong shape or a missing agent raise :class:`mg_envs.errors.ActionError` and change nothing.
    The AEC form (:func:`env`) checks each action at ``env.step(action)``.

Observation space (per agent):
    ``Box(-100, 100, (11,), float32)``: v_dev, p, q, omega, u_last, v_nbr_dev, consensus_err,
    q_share_err, degree, alive, loading (table with units and scales in :mod:`mg_envs.sim.observation` and
    docs/env_api.md; ``env.observation_fields`` names them in order, new fields are appended).
    ``env.obs_spec.decode(obs)`` returns physical quantities. ``observation_spaces`` and
    ``action_spaces`` are the dicts {agent: space} of PettingZoo's convention, the same objects
    as ``observation_space(agent)`` and ``action_space(agent)``.
    The V+f task appends u_omega_last, omega_dev, omega_nbr_dev, p_share_err
    (:data:`mg_envs.sim.vf_task.VF_FIELDS`): ``Box(-100, 100, (14,), float32)``.

Reward (per agent):
    -(Q (V_i - V_ref)^2 + R (u_i - u_i,prev)^2 + S ((L V)_i)^2) / 2.88 V^2, minus 10 while V_i is
    outside 0.95-1.05 V_ref (:mod:`mg_envs.sim.reward`; weights via ``reward_weights``). The V+f
    task's reward adds frequency and sharing terms (:mod:`mg_envs.sim.vf_task`; weights from the
    scenario's ``task_weights`` or ``reward_weights``).

Termination and truncation:
    Terminated when the state is non-finite or a voltage leaves 0.5-1.5 V_ref
    (``infos[agent]["failed"]`` is True, the reason in ``env.failure_reason()``); truncated after
    ``max_cycles`` steps (default: the scenario's duration / T_s, 100 steps of 0.1 s).

Infos (per agent, the same keys and types on every reset and step):
    ``v`` (V), ``p`` (W), ``q`` (var), ``omega`` (rad/s), ``u`` (V), ``t`` (s) floats;
    ``clipped`` bool, ``clip_count`` int; ``event_fired`` bool, ``failed`` bool,
    ``n_dropped_buses`` int; ``alive`` bool (False while the inverter is tripped); ``loading`` float
    (|S| / S_n). The text behind ``event_fired``, ``failed`` and ``n_dropped_buses`` comes from the env:
    ``last_events()`` (labels), ``failure_reason()`` (str or None), ``dropped_buses()``.

State:
    ``state()`` is every agent's observation concatenated, in ``state_space`` =
    ``Box(-100, 100, (11 N,), float32)``; its entries ``ALIVE::OBS_DIM`` (9, 20, ...) are the
    fixed-size alive mask of the N inverters.

Arguments:
    scenario, preset, physics, grid, max_cycles (or its synonym max_episode_steps),
    reward_weights, u_max_frac, max_substep_s ("auto": from the grid's stiffness), backend,
    network ("auto": the sparse factored network from 10 inverters on), task ("voltage" or
    "voltage_frequency"; default: the scenario's, else "voltage"), u_omega_max_rad_s,
    render_mode (see :class:`mg_envs.sim.core.MicrogridCore`); agent_names (``"fixed"``, the
    default, or ``"renamed"``; see Faults). Unknown keywords are an error.

Faults (scenarios with a ``faults`` block or fault events, :mod:`mg_envs.scenarios.faults`):
    ``agent_names="fixed"`` (default): a tripped inverter stays in ``env.agents`` under its
    name, neither terminated nor truncated (it comes back); while it is out its observation is
    all zeros but ``degree = -1`` and ``alive = 0``, ``infos[agent]["alive"]`` is False, its
    reward is 0 and its action is ignored (still checked as every action: a NaN is an error;
    a value outside [-1, 1] is not counted as clipped). At the reconnection ``alive`` is 1 again,
    under the same name. So ``len(env.agents)`` is N at every step, as RL libraries that batch
    agents (TorchRL, SuperSuit, Tianshou, skrl, RLlib) expect.
    ``agent_names="renamed"``: a tripped inverter's agent is terminated
    (``terminations[agent] = True``) and leaves ``env.agents``. A reconnection starts a new life
    under a new name: ``inverter_2`` trips, ``inverter_2.r1`` enters ``env.agents`` at the step
    of the reconnection (it is in that step's dicts, not terminated), ``inverter_2.r2`` after a
    second reconnection. The lives a scenario can need are in ``possible_agents``.
    In both modes ``live_names()`` gives the current name of every inverter and
    ``fault_status()`` reports trips, lost links, drop probability, delays, noise and whether the
    communication graph has a spanning tree.

Version history:
    v0: first release.
"""

from __future__ import annotations

import numpy as np
from gymnasium.error import ResetNeeded
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from mg_envs.envs.faces import (
    RENDER_MODES, agent_action_space, agent_infos, agent_observation_space, check_keywords,
    check_render_mode, state_space,
)
from mg_envs.sim.actions import F32, F64, agent_action, agent_action_pair, check_seed, show_value
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ActionError, did_you_mean
from mg_envs.sim.fault_channel import fault_status
from mg_envs.sim.observation import OBS_FIELDS
from mg_envs.scenarios.faults import max_reconnections
from mg_envs.envs.render import render_face

ENV_ID = "mg_envs/Microgrid-v0"
#: The voltage-and-frequency task's id: the same env with ``task="voltage_frequency"``.
ENV_ID_VF = "mg_envs/MicrogridVF-v0"
#: The values of ``agent_names``: the same N agents through trips, or a new agent per reconnection.
AGENT_NAMES = ("fixed", "renamed")


class raw_env(ParallelEnv):
    """The PettingZoo ParallelEnv (see the module docstring for spaces, reward and arguments)."""

    metadata = {"name": "microgrid_v0", "render_modes": list(RENDER_MODES),
                "is_parallelizable": True, "render_fps": 10}

    def __init__(self, render_mode: str | None = None, agent_names: str = "fixed", **kwargs):
        check_keywords(kwargs, "mg_envs.microgrid_v0", extra=("agent_names",))
        check_render_mode(render_mode)
        if not (isinstance(agent_names, str) and agent_names in AGENT_NAMES):
            raise ValueError(f"agent_names={agent_names!r}{did_you_mean(str(agent_names), AGENT_NAMES)}; expected "
                             f"one of {AGENT_NAMES} (the same agents through trips, or a new agent per reconnection)")
        self.render_mode = render_mode
        #: ``"fixed"`` or ``"renamed"`` (see Faults in the module docstring)
        self.agent_names = agent_names
        self.core = MicrogridCore(1, **kwargs)
        base = list(self.core.agents)
        caps = max_reconnections(self.core.scenario, self.core.n_inv) if agent_names == "renamed" else [0] * len(base)
        self._lives = [[a] + [f"{a}.r{k}" for k in range(1, int(caps[i]) + 1)] for i, a in enumerate(base)]
        self._life = [0] * self.core.n_inv
        self.possible_agents = base + [name for lives in self._lives for name in lives[1:]]
        self.agents: list[str] = []
        self._index = {a: i for i, lives in enumerate(self._lives) for a in lives}
        # lives that come and go only when names change (with "fixed", a fault scenario steps as any other)
        self._renames = agent_names == "renamed" and self.core.faults is not None
        self._obs_space = agent_observation_space(self.core)
        self._act_space = agent_action_space(self.core)
        #: {agent: space} for every possible agent (PettingZoo's convention since 1.22)
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, self._act_space)
        #: the names of the observation's fields, in order (:data:`mg_envs.sim.observation.OBS_FIELDS`)
        self.observation_fields = self.core.obs_spec.fields
        self.state_space = state_space(self.core.n_inv, self.core)
        self._last_events: list[str] = []
        self._actions = np.zeros((1, self.core.n_inv, 2) if self.core.vf else (1, self.core.n_inv))
        self._take = agent_action_pair if self.core.vf else agent_action
        self._one = None if self.core.vf else (1,)  # the shape of the voltage task's fast path
        self._history: list[tuple[float, np.ndarray]] = []
        self.obs_spec = self.core.obs_spec

    # spaces: the same object every call (PettingZoo caches them)
    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    @property
    def max_cycles(self) -> int:
        return self.core.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.core.max_cycles = value

    def _observe(self) -> dict:
        obs = self.core.observations()[0]
        if not self._renames:
            return {a: obs[i] for i, a in enumerate(self.possible_agents)}
        return {a: obs[self._index[a]] for a in self.agents}

    def live_names(self) -> list[str]:
        """The current PettingZoo name of every inverter, in inverter order (see Faults above)."""
        return [lives[k] for lives, k in zip(self._lives, self._life)]

    def _live(self) -> list[str]:
        f = self.core.faults
        names = self.live_names()
        return names if not self._renames else [a for i, a in enumerate(names) if not f.tripped[0, i]]

    def fault_status(self) -> dict:
        """Trips, lost links, packet drop probability, delays, noise stds and ``spanning_tree``
        (whether the communication graph without tripped inverters is connected)."""
        return fault_status(self.core, 0)

    def reset(self, seed=None, options=None):
        labels = self.core.reset_row(0, check_seed(seed))
        self._life = [0] * self.core.n_inv
        self.agents = self._live()
        self._history = [(0.0, self.core.v[0].copy())]
        self._last_events = list(labels)
        infos = dict(zip(self.possible_agents, agent_infos(self.core, 0, labels, None)))
        if self.render_mode == "human":
            self.render()
        return self._observe(), infos

    def step(self, actions):
        if self.core.needs_reset[0] or not self.agents:
            raise ResetNeeded(f"{ENV_ID_VF if self.core.vf else ENV_ID}: call reset() before step() (the episode has ended or not started)")
        if not isinstance(actions, dict):
            raise ActionError(f"expected a dict {{agent: action}} for {self.agents}, got {type(actions).__name__}")
        if self._renames:
            return self._step_with_faults(actions)
        if len(actions) != len(self.possible_agents):
            for agent in actions:
                if agent not in self._index:
                    raise ActionError(f"unknown agent {agent!r}{did_you_mean(str(agent), self.possible_agents)}; "
                                      f"agents are {self.agents}")
        buf = self._actions
        for i, agent in enumerate(self.possible_agents):
            try:
                a = actions[agent]
            except KeyError:
                raise ActionError(f"missing action for agent {agent!r}; expected one action for each of "
                                  f"{self.agents}") from None
            if type(a) is np.ndarray and a.shape == self._one and (a.dtype is F32 or a.dtype is F64):
                buf[0, i] = a[0]  # the common case; the core refuses a non-finite value
            else:
                buf[0, i] = self._take(a, agent)  # refuses "0.5", True, complex, objects by name
        rew, term, trunc, events, clipped = self.core.step(buf)
        obs = self._observe()
        t, tr = bool(term[0]), bool(trunc[0])
        agents = self.possible_agents
        self._last_events = list(events.get(0, ()))
        infos = dict(zip(agents, agent_infos(self.core, 0, self._last_events, clipped[0])))
        rewards = dict(zip(agents, rew[0].tolist()))
        terminations = dict.fromkeys(agents, t)
        truncations = dict.fromkeys(agents, tr)
        if self.render_mode is not None:
            self._history.append((self.core.time_s(0), self.core.v[0].copy()))
        if t or tr:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _step_with_faults(self, actions):
        """The step of a fault scenario with ``agent_names="renamed"``: actions of the live agents
        only; trips end a life, reconnections start one (see Faults in the module docstring)."""
        buf = self._actions
        buf[:] = 0.0
        live = set(self.agents)
        for agent, a in actions.items():
            if agent not in live:
                raise ActionError(f"action for agent {agent!r}, which is not live{did_you_mean(str(agent), self.agents)}; "
                                  f"live agents are {self.agents}")
            buf[0, self._index[agent]] = self._take(a, agent)
        for agent in self.agents:
            if agent not in actions:
                raise ActionError(f"missing action for agent {agent!r}; expected one action for each of {self.agents}")
        before = list(self.agents)
        was = self.core.faults.tripped[0].copy()
        rew, term, trunc, events, clipped = self.core.step(buf)
        now = self.core.faults.tripped[0]
        entered = []
        for i in np.flatnonzero(was & ~now).tolist():
            self._life[i] += 1
            entered.append(self.live_names()[i])
        keys = before + entered
        idx = [self._index[a] for a in keys]
        t, tr = bool(term[0]), bool(trunc[0])
        obs_all = self.core.observations()[0]
        self._last_events = list(events.get(0, ()))
        info_all = agent_infos(self.core, 0, self._last_events, clipped[0])
        obs = {a: obs_all[i] for a, i in zip(keys, idx)}
        rewards = {a: float(rew[0, i]) for a, i in zip(keys, idx)}
        infos = {a: info_all[i] for a, i in zip(keys, idx)}
        terminations = {a: t or bool(now[i]) for a, i in zip(keys, idx)}
        truncations = {a: tr and not terminations[a] for a in keys}
        if self.render_mode is not None:
            self._history.append((self.core.time_s(0), self.core.v[0].copy()))
        self.agents = [] if (t or tr) else self._live()
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def render(self):
        return render_face(self.core, self.render_mode, self._history)

    def state(self) -> np.ndarray:
        """Global state: every agent's observation, concatenated, (OBS_DIM N,) ((VF_OBS_DIM N,) V+f) float32 in
        ``state_space``; ``state()[ALIVE::OBS_DIM]`` is the alive mask of the N inverters."""
        return self.core.observations()[0].reshape(-1)

    # the text behind the infos' flags (kept out of the infos so that every library can batch them)
    def last_events(self) -> list[str]:
        """Labels of the events that fired at the start of the last step (after reset: at t = 0)."""
        return list(self._last_events)

    def failure_reason(self) -> str | None:
        """Why the episode terminated at the last step, e.g. ``"voltage collapse: inverter_2 at
        83.14 V is outside 0.5-1.5 x V_ref"``; None while it runs."""
        return self.core.failure[0]

    def dropped_buses(self) -> list[int]:
        """1-based buses currently cut off from every inverter (dropped with their loads)."""
        return list(self.core.dropped[0])

    def close(self):
        pass


def parallel_env(**kwargs) -> raw_env:
    """The PettingZoo ParallelEnv (keywords: see the module docstring; ``agent_names="renamed"``
    for a new agent per reconnection after a trip; ``task="voltage_frequency"`` for the V+f task)."""
    return raw_env(**kwargs)


def parallel_env_vf(**kwargs) -> raw_env:
    """The PettingZoo ParallelEnv of the voltage-and-frequency task (``mg_envs/MicrogridVF-v0``)."""
    return raw_env(**{"task": "voltage_frequency", **kwargs})


def env_vf(**kwargs):
    """The AEC form of :func:`parallel_env_vf`."""
    return env(**{"task": "voltage_frequency", **kwargs})


class CheckedAecWrapper(parallel_to_aec_wrapper):
    """PettingZoo's AEC form of :class:`raw_env`, with each action checked when it is given.

    PettingZoo's conversion stores the actions of a cycle and steps the parallel env at the last
    agent, so a NaN given by the first agent would raise only then, and at every later step of
    that cycle. Here ``env.step(action)`` refuses it at once, naming the agent, and stores
    nothing: the same agent may then give a valid action and the cycle goes on.

    A terminated or truncated agent (every agent at the end; a tripped inverter with
    ``agent_names="renamed"``) steps with ``None``, PettingZoo's convention. Any other action for it is an :class:`ActionError` that
    changes nothing (PettingZoo's conversion would delete the agent's slot and then fail at every
    later step); the agent then steps with ``None`` and the cycle goes on.
    """

    def step(self, action):
        agent = self.agent_selection
        if self.terminations.get(agent) or self.truncations.get(agent):
            if action is not None:
                ended = "terminated" if self.terminations.get(agent) else "truncated"
                raise ActionError(f"action for agent {agent!r} is {show_value(action)}, but the agent is {ended}; "
                                  "expected None (a terminated or truncated agent steps with None)")
        else:
            (agent_action_pair if self.env.core.vf else agent_action)(action, agent)
        super().step(action)


def env(**kwargs):
    """The AEC form (``parallel_to_aec``) of :func:`parallel_env`, each action checked at ``step``."""
    return OrderEnforcingWrapper(CheckedAecWrapper(raw_env(**kwargs)))

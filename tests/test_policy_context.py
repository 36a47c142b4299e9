"""A policy sees only what a real controller could know.

A snooping policy searches everything it is handed (the context at reset, the observations at
every act, the communication-graph notifications, its message endpoints after every exchange
round), recursively through attributes, mappings,
sequences and arrays, for what the scenario holds about events that have not happened yet:
scenario and event objects, event labels, event times, the buses and lines an event names, the
load levels it switches to, and the network admittances of the realised configurations. The
search is first shown to find each kind of leak when it is there. (tests/test_policy_boundary.py
walks the same things, on every shipped scenario, for objects of the simulator's types.)
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping

import numpy as np
import pytest

from mg_envs.sim.core import MicrogridCore
from mg_envs.microgrid_v0 import parallel_env, raw_env
from mg_envs.grids.network import reduce_network
from mg_envs.policy import DistributedPolicy, NominalModel, PolicyContext, make_context, nominal_model, rollout
from mg_envs.scenarios import Event, Excitation, LoadLevel, RandomSpec, Scenario, load_scenario
from mg_envs.scenarios.schedule import CompiledScenario, NetworkConfig, apply_event

FORBIDDEN_TYPES = (Scenario, Event, LoadLevel, RandomSpec, Excitation, CompiledScenario, NetworkConfig,
                   MicrogridCore, raw_env, np.random.Generator)
#: 0 and +-1 are in every adjacency matrix and saturated action: not evidence of anything
TRIVIAL = (0.0, 1.0, -1.0)
CASES = [("load_step", 0), ("line_switch", 0), ("comm_change", 0), ("random", 0), ("random", 7)]


@dataclasses.dataclass
class Markers:
    """What must not reach a policy: per event step, the facts of the events of that step."""

    by_step: dict[int, dict]  # step -> {"strings", "names", "numbers", "buses"}
    networks: list[np.ndarray]  # realised Kron-reduced g and b that differ from the nominal model

    def future(self, act_index: int) -> dict:
        """Markers of the events not yet observed before act number ``act_index`` (0-based).

        Events of step k fire at the start of step k; the first observation measured after them
        is the one handed to act number k + 1.
        """
        out = {"strings": [], "names": [], "numbers": [], "buses": []}
        for step, facts in self.by_step.items():
            if step >= act_index:
                for key in out:
                    out[key] += facts[key]
        return out


def markers_of(env) -> Markers:
    """The markers of a reset env's realised scenario (computed by the test, not the policy)."""
    core = env.core
    compiled = core.compiled[0]
    by_step = {}
    for step, events in compiled.events_by_step.items():
        facts = {"strings": [ev.label for ev in events], "names": [], "numbers": [], "buses": []}
        for ev in events:
            facts["numbers"].append(ev.t_s)
            if ev.kind == "load":
                facts["buses"].append(tuple(sorted(ev.buses)))
                facts["numbers"] += list(ev.level.resolve(core.preset))
            elif ev.kind == "line":
                facts["names"] += list(ev.lines)
            elif ev.edges is not None:
                facts["buses"] += [tuple(sorted(e)) for e in ev.edges]
        facts["numbers"] = [x for x in facts["numbers"] if x not in TRIVIAL]
        by_step[step] = facts
    nominal = nominal_model(env)
    configs = [compiled.initial]
    for step in sorted(compiled.events_by_step):
        for ev in compiled.events_by_step[step]:
            configs.append(apply_event(configs[-1], ev, core.grid, core.preset))
    networks = []
    for cfg in configs:
        y = reduce_network(core.grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, core.v_nominal).y_red
        if not np.allclose(y.real, nominal.g, rtol=1e-9, atol=0):
            networks += [y.real, y.imag]
    return Markers(by_step, networks)


def find_leaks(obj, markers: dict, networks: list[np.ndarray], path: str = "arg", seen=None) -> list[str]:
    """Paths inside ``obj`` where a marker is found (recursing through everything reachable)."""
    seen = set() if seen is None else seen
    if isinstance(obj, (types.ModuleType, type)) or id(obj) in seen:
        return []
    seen.add(id(obj))
    hits = []

    def rec(child, where):
        hits.extend(find_leaks(child, markers, networks, where, seen))

    if isinstance(obj, FORBIDDEN_TYPES):
        return [f"{path}: a {type(obj).__name__}"]
    if isinstance(obj, str):
        if any(s in obj for s in markers["strings"]) or obj in markers["names"]:
            hits.append(f"{path}: {obj!r}")
    elif isinstance(obj, (bool, np.bool_)) or obj is None:
        pass
    elif isinstance(obj, (int, np.integer)):
        pass  # counts (inverters, horizon steps): event times and load levels are floats
    elif isinstance(obj, (float, np.floating)):
        if any(np.isclose(float(obj), x, rtol=1e-7, atol=0) for x in markers["numbers"]):
            hits.append(f"{path}: {obj!r}")
    elif isinstance(obj, np.ndarray):
        if obj.dtype == object:
            for i, x in enumerate(obj.ravel()):
                rec(x, f"{path}[{i}]")
        elif np.issubdtype(obj.dtype, np.integer):
            if obj.ndim == 1:
                hits += _bus_hits(tuple(obj.tolist()), markers, path)
        elif np.issubdtype(obj.dtype, np.number):
            a = np.asarray(obj, dtype=float)
            for x in markers["numbers"]:
                if np.isclose(a, x, rtol=1e-7, atol=0).any():
                    hits.append(f"{path}: contains {x!r}")
            for net in networks:
                if a.shape == net.shape and np.allclose(a, net, rtol=1e-9, atol=0):
                    hits.append(f"{path}: a realised network admittance")
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            rec(k, f"{path} key")
            rec(v, f"{path}[{k!r}]")
    elif isinstance(obj, (list, tuple, set, frozenset)):
        hits += _bus_hits(tuple(obj), markers, path)
        for i, x in enumerate(obj):
            rec(x, f"{path}[{i}]")
    elif isinstance(obj, types.MethodType):
        rec(obj.__self__, f"{path}.__self__")
    elif isinstance(obj, types.FunctionType):
        for i, cell in enumerate(obj.__closure__ or ()):
            rec(cell.cell_contents, f"{path}.<closure {i}>")
        rec(obj.__defaults__, f"{path}.__defaults__")
    else:
        fields = dict(getattr(obj, "__dict__", {}))
        for name in getattr(type(obj), "__slots__", ()):
            if hasattr(obj, name):
                fields[name] = getattr(obj, name)
        for name, value in fields.items():
            rec(value, f"{path}.{name}")
    return hits


def _bus_hits(seq: tuple, markers: dict, path: str) -> list[str]:
    if not seq or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in seq):
        return []
    got = tuple(sorted(int(x) for x in seq))
    zero_based = tuple(b + 1 for b in got)
    return [f"{path}: buses {got}" for buses in markers["buses"] if buses in (got, zero_based)]


class Snoop:
    """A policy that searches every argument it is given for the future of the scenario."""

    name = "snoop"
    needs_model = True
    exchange_rounds = 1

    def __init__(self, markers: Markers):
        self.markers = markers
        self.leaks: list[str] = []
        self.n_acts = 0
        self.contexts: list[PolicyContext] = []
        self.observations: list[dict] = []
        self.notifications: list[tuple[int, np.ndarray]] = []

    def _search(self, what: str, obj) -> None:
        self.leaks += find_leaks(obj, self.markers.future(self.n_acts), self.markers.networks, what)

    def reset(self, context):
        self._search("context", context)
        self.contexts.append(context)
        self.agents = context.agents

    def set_endpoints(self, endpoints):
        self._search("endpoints", endpoints)
        self.endpoints = endpoints

    def act(self, observations):
        self._search(f"act {self.n_acts} observations", observations)
        self.observations.append({a: o.copy() for a, o in observations.items()})
        self.n_acts += 1
        for e in self.endpoints:
            e.outbox = np.array([1.0, -1.0])  # values that are no marker (TRIVIAL)
        return {a: np.zeros(1, np.float32) for a in self.agents}

    def refine(self, round_index):
        self._search(f"act {self.n_acts - 1} endpoints after round {round_index}", self.endpoints)
        return {a: np.zeros(1, np.float32) for a in self.agents}

    def set_communication_graph(self, adjacency):
        self._search(f"notification before act {self.n_acts}", adjacency)
        self.notifications.append((self.n_acts, np.array(adjacency)))


def twin_markers(scenario: str, seed: int) -> tuple[Markers, Scenario]:
    twin = parallel_env(scenario=scenario, preset="stressed")
    twin.reset(seed=seed)
    return markers_of(twin), twin.core.compiled[0].scenario


# --- the search finds each kind of leak when it is there -------------------------------------

def test_the_search_finds_the_scenario_its_events_and_the_realised_network():
    env = parallel_env(scenario="load_step", preset="stressed")
    env.reset(seed=0)
    m = markers_of(env)
    future = m.future(0)
    sc = env.core.compiled[0].scenario

    def leaks(obj):
        return find_leaks(obj, future, m.networks)

    assert leaks(types.SimpleNamespace(scenario=sc)) == ["arg.scenario: a Scenario"]
    assert leaks({"schedule": [[5.0, "at 5 s"]]}) == ["arg['schedule'][0][0]: 5.0"]
    assert leaks(np.array([0.1, 5.0])) == ["arg: contains 5.0"]
    assert leaks(sc.events[0].label + " soon") != []
    assert leaks([14, 9, 6, 5, 3]) == ["arg: buses (3, 5, 6, 9, 14)"]
    assert leaks(np.array([2, 4, 5, 8, 13])) == ["arg: buses (2, 4, 5, 8, 13)"]  # 0-based
    step_load_w = env.core.preset.step_load_p_w
    assert leaks({"p": step_load_w}) == [f"arg['p']: {step_load_w!r}"]
    cfg = env.core.config[0]  # t = 0: five buses unloaded, not the nominal network
    y = reduce_network(env.core.grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, env.core.v_nominal).y_red
    realised = NominalModel(y.real.copy(), y.imag.copy(), env.core.params, env.core.physics)
    assert leaks(realised) == ["arg.g: a realised network admittance", "arg.b: a realised network admittance"]
    assert leaks(lambda: env) == ["arg.<closure 0>: a raw_env"]
    assert leaks(types.SimpleNamespace(sim=env.core)) == ["arg.sim: a MicrogridCore"]
    assert leaks(make_context(env, with_model=True)) == []


# --- nothing of the future reaches a policy ----------------------------------------------------

@pytest.mark.parametrize(("scenario", "seed"), CASES)
def test_a_snooping_policy_finds_no_future_event_in_anything_it_is_given(scenario, seed):
    markers, drawn = twin_markers(scenario, seed)
    assert markers.future(0)["numbers"], "every case has an event after t = 0"
    policy = Snoop(markers)
    env = parallel_env(scenario=scenario, preset="stressed")
    rollout(policy, env, seed=seed)
    assert env.core.compiled[0].scenario == drawn  # the markers were those of this episode
    assert policy.n_acts == env.core.max_cycles
    assert policy.contexts[0].model is not None  # the model was searched too
    assert policy.leaks == []


def assert_same(x, y, path: str) -> None:
    """x and y hold the same values, field by field (arrays bit for bit)."""
    assert type(x) is type(y), path
    if dataclasses.is_dataclass(x):
        for f in dataclasses.fields(x):
            assert_same(getattr(x, f.name), getattr(y, f.name), f"{path}.{f.name}")
    elif isinstance(x, np.ndarray):
        assert np.array_equal(x, y), path
    elif isinstance(x, Mapping):
        assert dict(x) == dict(y), path
    elif isinstance(x, tuple):
        assert len(x) == len(y), path
        for i, (a, b) in enumerate(zip(x, y)):
            assert_same(a, b, f"{path}[{i}]")
    else:
        assert x == y, path


def _without_future_events(sc: Scenario) -> Scenario:
    return dataclasses.replace(sc, name=sc.name + "_no_future", events=tuple(e for e in sc.events if e.t_s == 0))


@pytest.mark.parametrize(("scenario", "seed"), CASES)
def test_what_a_policy_is_given_before_an_event_does_not_depend_on_it(scenario, seed):
    # the same scenario with every event after t = 0 removed: identical context, identical
    # observations up to and including the sample at the first event's time
    markers, drawn = twin_markers(scenario, seed)
    first = min(markers.by_step)
    runs = []
    for sc in (drawn, _without_future_events(drawn)):
        policy = Snoop(markers)
        rollout(policy, parallel_env(scenario=sc, preset="stressed"), seed=seed)
        runs.append(policy)
    real, counterfactual = runs
    a, b = real.contexts[0], counterfactual.contexts[0]
    assert_same(a, b, "context")
    for k in range(first + 1):
        for agent in a.agents:
            assert np.array_equal(real.observations[k][agent], counterfactual.observations[k][agent]), (k, agent)
    if scenario != "random":  # the event shows in the very next observation
        assert any(not np.array_equal(real.observations[first + 1][ag], counterfactual.observations[first + 1][ag])
                   for ag in a.agents)


# --- the context's facts -----------------------------------------------------------------------

def test_the_nominal_model_is_the_same_for_every_scenario_and_not_the_realised_network():
    models = []
    for scenario, seed in CASES:
        env = parallel_env(scenario=scenario, preset="stressed")
        env.reset(seed=seed)
        models.append(make_context(env, with_model=True).model)
    for m in models[1:]:
        assert np.array_equal(m.g, models[0].g) and np.array_equal(m.b, models[0].b)
    env = parallel_env(scenario="load_step", preset="stressed")
    env.reset(seed=0)
    grid, preset = env.core.grid, env.core.preset
    p = np.zeros(grid.n_buses)
    p[np.array(grid.load_buses) - 1] = preset.base_load_p_w
    q = np.zeros(grid.n_buses)
    q[np.array(grid.load_buses) - 1] = preset.base_load_q_var
    y = reduce_network(grid, np.ones(grid.n_lines, dtype=bool), p, q, env.core.v_nominal).y_red
    assert np.array_equal(models[0].g, y.real) and np.array_equal(models[0].b, y.imag)
    assert np.abs(env.core.g[0] - models[0].g).max() > 1e-4  # load_step starts with five buses unloaded


def test_the_context_is_read_only_and_carries_the_controller_block():
    env = parallel_env(scenario="nmpc_compare")
    env.reset(seed=0)
    ctx = make_context(env)
    assert dict(ctx.controller) == dict(load_scenario("nmpc_compare").controller)
    with pytest.raises(TypeError, match="does not support item assignment"):
        ctx.controller["horizon"] = 3
    with pytest.raises(ValueError, match="read-only"):
        ctx.adjacency[0, 1] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx.adjacency = np.zeros((5, 5))
    assert ctx.model is None and ctx.control_period_s == 0.01
    model = make_context(env, with_model=True).model
    for array in (ctx.obs_spec.v_ref_v, ctx.u_max_v, model.g, model.params.n_v_per_var):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 0.0
    assert ctx.obs_spec.v_ref_v is not env.core.obs_spec.v_ref_v
    env = parallel_env(scenario="load_step")
    env.reset(seed=0)
    assert dict(make_context(env).controller) == {}


def test_make_context_needs_a_reset_env():
    with pytest.raises(RuntimeError, match="make_context: reset the env first"):
        make_context(parallel_env(scenario="load_step"))


# --- the communication-graph notification -----------------------------------------------------

def test_the_graph_notification_comes_right_after_the_step_the_change_takes_effect_in():
    markers, sc = twin_markers("comm_change", 0)
    (k_event,) = markers.by_step  # the step whose start the change happens at: t_e / T_s
    assert k_event == 50
    policy = Snoop(markers)
    env = parallel_env(scenario="comm_change", preset="stressed")
    rollout(policy, env, seed=0)
    grid = env.core.grid
    ((n_acts, adjacency),) = policy.notifications
    assert n_acts == k_event + 1  # after act k_event (computed on the sample at t_e), before act k_event + 1
    assert np.array_equal(adjacency, grid.comm_adjacency("L2"))
    spec = policy.contexts[0].obs_spec
    degree = [spec.decode(policy.observations[k][a], i)["degree"] for k in (k_event, k_event + 1)
              for i, a in enumerate(env.possible_agents)]
    n = len(env.possible_agents)
    assert np.array_equal(degree[:n], grid.comm_adjacency("L1").sum(axis=1))  # the old links at t_e
    assert np.array_equal(degree[n:], grid.comm_adjacency("L2").sum(axis=1))  # the new ones with the notice
    assert np.array_equal(policy.contexts[0].adjacency, grid.comm_adjacency("L1"))


@pytest.mark.parametrize("scenario", ["load_step", "line_switch"])
def test_no_graph_notification_when_the_links_do_not_change(scenario):
    policy = Snoop(twin_markers(scenario, 0)[0])
    rollout(policy, scenario=scenario, preset="stressed", seed=0)
    assert policy.notifications == []


def test_a_distributed_policy_exchanges_over_the_notified_links():
    seen = []

    class Local:
        def reset(self, context, index):
            self.index = index

        def act(self, observation):
            return 0.0

        def plan(self):
            return self.index

        def refine(self, neighbour_plans):
            seen.append((self.index, sorted(neighbour_plans)))
            return 0.0

    env = parallel_env(scenario="comm_change", max_cycles=52)
    rollout(DistributedPolicy("probe", Local, exchange_rounds=1), env, seed=0)
    grid = env.core.grid
    n = grid.n_inverters
    by_step = [dict(seen[k * n:(k + 1) * n]) for k in range(52)]
    old = {i: np.flatnonzero(row).tolist() for i, row in enumerate(grid.comm_adjacency("L1"))}
    new = {i: np.flatnonzero(row).tolist() for i, row in enumerate(grid.comm_adjacency("L2"))}
    assert old != new
    assert by_step[50] == old and by_step[51] == new

"""The policy boundary is sealed: nothing handed to a policy leads to the simulator.

A policy is handed its PolicyContext, the observations, the communication-graph notifications,
its message endpoints (with what arrives in them) and, for a registered policy, its factory's
PolicyRequest (with its ``shared`` dict and ``log``). :func:`forbidden_reachable` follows
everything reachable from those (attributes, ``__dict__`` and ``__slots__``, dataclass fields,
closure cells, defaults, ``__self__`` and ``__func__`` of bound methods, ``__wrapped__``,
containers, mappings and ``MappingProxyType``, ``functools.partial``, numpy object arrays and
array bases, weak references, generator frames) and reports every object of a forbidden type:
the simulator core, the envs, scenarios and their parts, the compiled schedule and network
configurations, grids, presets, the fault runtime, the harness's plan channel, the CLI's run
state and every random generator. Modules, classes and functions' globals are not followed: a
policy may import any module anyway, and the walk is about what the harness hands over. The
walker is first shown to find a planted leak along each route; then a spy policy that defines every optional hook runs every shipped scenario,
faults included (listed from the package's data folder, so a new file is covered), through
the registered-policy path of ``mg-eval``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import inspect
import random
import types
import weakref
from collections import deque
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

import mg_envs
from mg_envs.evaluation import cli, policies as evaluation_policies
from mg_envs.evaluation.registry import PolicyRequest, ReportRequest, installed_policies
from mg_envs.policy.messages import Endpoint, PlanChannel
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import rollout

#: Every class of these modules is the simulator's, the scenario's or an env face's, never a policy's
#: business (the value types a policy is given, DroopParams, ObservationSpec and RewardWeights, live
#: in mg_envs.sim.physics, .observation and .reward, which are not listed).
SIM_MODULES = ("mg_envs.sim.core", "mg_envs.sim.networks", "mg_envs.sim.rows", "mg_envs.sim.fault_channel",
               "mg_envs.sim.row_substeps", "mg_envs.sim.substep", "mg_envs.scenarios.scenario",
               "mg_envs.scenarios.schedule", "mg_envs.scenarios.faults", "mg_envs.grids.grid",
               "mg_envs.grids.sparse_network", "mg_envs.grids.network", "mg_envs.grids.presets",
               "mg_envs.envs.pettingzoo_env", "mg_envs.envs.gym_env", "mg_envs.envs.vector_env")


def _classes(module_name: str) -> list[type]:
    module = importlib.import_module(module_name)
    return [c for _, c in inspect.getmembers(module, inspect.isclass) if c.__module__ == module_name]


FORBIDDEN = tuple(c for m in SIM_MODULES for c in _classes(m)) + (
    PlanChannel, evaluation_policies.RunSpec, evaluation_policies.PolicySource, cli.RunResult, ReportRequest,
    argparse.Namespace, np.random.Generator, np.random.RandomState, np.random.BitGenerator, np.random.SeedSequence,
    random.Random)
_SCALARS = (str, bytes, int, float, complex, bool, np.generic, type(None))


def test_the_forbidden_types_hold_what_the_boundary_promises_to_keep_out():
    from mg_envs.sim.core import MicrogridCore
    from mg_envs.sim.fault_channel import FaultRuntime
    from mg_envs.grids.grid import Grid
    from mg_envs.microgrid_v0 import raw_env
    from mg_envs.scenarios import Scenario
    from mg_envs.scenarios.schedule import CompiledScenario, NetworkConfig

    for cls in (MicrogridCore, Scenario, CompiledScenario, NetworkConfig, FaultRuntime, Grid, raw_env,
                np.random.Generator, np.random.RandomState, np.random.BitGenerator):
        assert cls in FORBIDDEN or issubclass(cls, FORBIDDEN), cls
    assert not issubclass(Endpoint, FORBIDDEN)


def _children(obj):
    """(label, child) for everything ``obj`` refers to that the walk follows."""
    if isinstance(obj, Mapping):
        for k, v in list(obj.items()):
            yield f"key {k!r}", k
            yield f"[{k!r}]", v
        return
    if isinstance(obj, (list, tuple, set, frozenset, deque)):
        for i, x in enumerate(list(obj)):
            yield f"[{i}]", x
        return
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            for i, x in enumerate(obj.ravel().tolist()):
                yield f"[{i}]", x
        if obj.base is not None:
            yield ".base", obj.base
        return
    if isinstance(obj, functools.partial):
        yield ".func", obj.func
        yield ".args", obj.args
        yield ".keywords", obj.keywords
    if isinstance(obj, types.MethodType):
        yield ".__self__", obj.__self__
        yield ".__func__", obj.__func__
        return
    if isinstance(obj, (types.BuiltinMethodType, types.MethodWrapperType)):
        yield ".__self__", obj.__self__
        return
    if isinstance(obj, types.FunctionType):
        for i, cell in enumerate(obj.__closure__ or ()):
            try:
                yield f".<closure {obj.__code__.co_freevars[i]}>", cell.cell_contents
            except ValueError:  # an empty cell
                pass
        yield ".__defaults__", obj.__defaults__
        yield ".__kwdefaults__", obj.__kwdefaults__
    if isinstance(obj, (classmethod, staticmethod)):
        yield ".__func__", obj.__func__
    if isinstance(obj, property):
        yield ".fget", obj.fget
        yield ".fset", obj.fset
    if isinstance(obj, weakref.ref):
        yield "()", obj()
    if isinstance(obj, (types.GeneratorType, types.CoroutineType)):
        frame = obj.gi_frame if isinstance(obj, types.GeneratorType) else obj.cr_frame
        if frame is not None:
            yield ".<frame locals>", dict(frame.f_locals)
    if isinstance(obj, types.CellType):
        yield ".cell_contents", obj.cell_contents
    fields = dict(getattr(obj, "__dict__", None) or {})
    for cls in type(obj).__mro__:
        for name in getattr(cls, "__slots__", ()):
            if name not in ("__dict__", "__weakref__") and hasattr(obj, name):
                fields[name] = getattr(obj, name)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            fields.setdefault(f.name, getattr(obj, f.name))
    wrapped = getattr(obj, "__wrapped__", None) if not isinstance(obj, type) else None
    if wrapped is not None:
        fields.setdefault("__wrapped__", wrapped)
    for name, value in fields.items():
        yield f".{name}", value


def forbidden_reachable(root, path: str = "arg", seen: set | None = None) -> list[str]:
    """Paths from ``root`` to every reachable object of a :data:`FORBIDDEN` type."""
    seen = set() if seen is None else seen
    hits, keep = [], []
    stack = [(root, path)]
    while stack:
        obj, where = stack.pop()
        if isinstance(obj, _SCALARS) or isinstance(obj, (types.ModuleType, type)) or id(obj) in seen:
            continue
        seen.add(id(obj))
        keep.append(obj)  # ids stay unique while the walk runs
        if isinstance(obj, FORBIDDEN):
            hits.append(f"{where}: a {type(obj).__module__}.{type(obj).__name__}")
            continue
        stack.extend((child, where + label) for label, child in _children(obj))
    return sorted(hits)


# ------------------------------------------------------------------ the walker finds planted leaks
@pytest.fixture(scope="module")
def sim():
    env = parallel_env(scenario="faults/packet_drop")
    env.reset(seed=0)
    return env


@dataclasses.dataclass(frozen=True, slots=True)
class _Slotted:
    inner: object


def _planted(sim) -> dict[str, tuple[object, str]]:
    core = sim.core
    holder = types.SimpleNamespace(core=core)

    def closure():
        return core

    class Bound:
        def __init__(self):
            self.rng = np.random.default_rng(0)

        def method(self):
            return self.rng

    def decorated():
        return None

    decorated.__wrapped__ = core.compiled[0].scenario
    objects = np.empty(2, dtype=object)
    objects[1] = core.faults
    channel = PlanChannel(core, 0)

    def gen(x):
        yield x

    g = gen(core.grid)
    next(g)
    return {
        "attribute": (holder, "arg.core: a mg_envs.sim.core.MicrogridCore"),
        "closure": (closure, "arg.<closure core>: a mg_envs.sim.core.MicrogridCore"),
        "bound method __self__": (Bound().method, "arg.__self__.rng: a numpy.random._generator.Generator"),
        "container": ([0, {"k": (1, [core.config[0]])}], "arg[1]['k'][1][0]: a mg_envs.scenarios.schedule.NetworkConfig"),
        "set": (frozenset({core}), "arg[0]: a mg_envs.sim.core.MicrogridCore"),
        "partial": (functools.partial(print, core.rngs[0]), "arg.args[0]: a numpy.random._generator.Generator"),
        "MappingProxy": (types.MappingProxyType({"f": core.faults}), "arg['f']: a mg_envs.sim.fault_channel.FaultRuntime"),
        "dataclass slots": (_Slotted(core.compiled[0]), "arg.inner: a mg_envs.scenarios.schedule.CompiledScenario"),
        "__wrapped__": (decorated, "arg.__wrapped__: a mg_envs.scenarios.scenario.Scenario"),
        "numpy object array": (objects, "arg[1]: a mg_envs.sim.fault_channel.FaultRuntime"),
        "weak reference": (weakref.ref(core), "arg(): a mg_envs.sim.core.MicrogridCore"),
        "generator frame": (g, "arg.<frame locals>['x']: a mg_envs.grids.grid.Grid"),
        "builtin bound method": ([core.rngs[0]].append, "arg.__self__[0]: a numpy.random._generator.Generator"),
        "the bit generator": (core.rngs[0].bit_generator, "arg: a numpy.random._pcg64.PCG64"),
        "the harness's channel": ((channel,), "arg[0]: a mg_envs.policy.messages.PlanChannel"),
        "an env": ({"env": sim}, "arg['env']: a mg_envs.envs.pettingzoo_env.raw_env"),
    }


@pytest.mark.parametrize("route", ["attribute", "closure", "bound method __self__", "container", "set", "partial",
                                   "MappingProxy", "dataclass slots", "__wrapped__", "numpy object array",
                                   "weak reference", "generator frame", "builtin bound method",
                                   "the bit generator", "the harness's channel", "an env"])
def test_the_walker_finds_a_leak_planted_along_each_route(sim, route):
    obj, expected = _planted(sim)[route]
    assert expected in forbidden_reachable(obj)


def test_the_walker_finds_nothing_in_clean_data(sim):
    from mg_envs.policy import make_context

    assert forbidden_reachable(make_context(sim, with_model=True)) == []
    assert forbidden_reachable({"a": np.zeros(3), "b": (1, "x", [2.0])}) == []


# ------------------------------------------------------------------ a spy on every shipped scenario
class Spy:
    """Defines every optional hook and walks everything it is given; returns zero actions."""

    name = "boundary-spy"
    needs_model = True
    exchange_rounds = 2

    def __init__(self, request=None):
        self.leaks: list[str] = []
        self.calls = {"reset": 0, "act": 0, "refine": 0, "notification": 0, "endpoints": 0}
        self.inboxes = 0
        if request is not None:
            self._walk("request", request)

    def _walk(self, what, obj):
        self.leaks += forbidden_reachable(obj, what)

    def reset(self, context):
        self.calls["reset"] += 1
        self._walk("context", context)
        self.agents = context.agents
        self.model = context.model

    def set_endpoints(self, endpoints):
        self.calls["endpoints"] += 1
        self._walk("endpoints", endpoints)
        self.endpoints = endpoints

    def set_communication_graph(self, adjacency):
        self.calls["notification"] += 1
        self._walk("notification", adjacency)

    def act(self, observations):
        self.calls["act"] += 1
        self._walk("observations", observations)
        for e in self.endpoints:
            e.outbox = np.full(3, float(e.index))
        return {a: np.zeros(1, np.float32) for a in self.agents}

    def refine(self, round_index):
        self.calls["refine"] += 1
        self._walk(f"endpoints after round {round_index}", self.endpoints)
        self.inboxes += sum(len(e.inbox) for e in self.endpoints)
        return {a: np.zeros(1, np.float32) for a in self.agents}


SPIES: list[Spy] = []


def spy_factory(request):
    """The factory of the registered spy: walks its PolicyRequest, returns a Spy."""
    spy = Spy(request)
    SPIES.append(spy)
    return spy


spy_factory.description = "walks everything a policy is given"


class _EntryPoint:
    name, value = "boundary-spy", "tests.test_policy_boundary:spy_factory"

    def load(self):
        return spy_factory


def _shipped_scenarios() -> list[tuple[str | None, str]]:
    """(grid, scenario name) of every scenario file of the package: top level and faults/ on the
    paper grid, every other folder on the grid of its name."""
    root = Path(mg_envs.__file__).parent / "data" / "scenarios"
    out = []
    for path in sorted(root.rglob("*.json")):
        rel = path.relative_to(root).with_suffix("").as_posix()
        folder = rel.split("/")[0] if "/" in rel else None
        if folder is None or folder == "faults":
            out.append((None, rel))
        else:
            out.append((folder, rel.split("/", 1)[1]))
    return out


def test_every_scenario_file_is_listed():
    found = _shipped_scenarios()
    assert (None, "faults/packet_drop") in found and ("ieee33", "load_step") in found
    assert len(found) == len(list((Path(mg_envs.__file__).parent / "data" / "scenarios").rglob("*.json")))


@pytest.mark.parametrize(("grid", "scenario"), _shipped_scenarios(), ids=lambda x: str(x))
def test_a_spy_policy_run_by_mg_eval_reaches_nothing_of_the_simulator(grid, scenario, tmp_path, monkeypatch,
                                                                      capsys):
    found = dict(installed_policies())
    found["boundary-spy"] = _EntryPoint()
    monkeypatch.setattr(evaluation_policies, "installed_policies", lambda: found)
    SPIES.clear()
    argv = ["run", "boundary-spy", "--scenario", scenario, "--out", str(tmp_path), "--no-plots"]
    if grid is not None:
        argv += ["--grid", grid]
    if scenario.endswith("identification"):
        argv += ["--max-cycles", "300"]  # 1 ms steps and no events: 0.3 s of its 10 s hand over all there is
    assert cli.main(argv) == 0, capsys.readouterr().err
    (spy,) = SPIES
    assert spy.leaks == []
    assert spy.calls["reset"] == spy.calls["endpoints"] == 1 and spy.model is not None
    assert spy.calls["act"] > 0 and spy.calls["refine"] == 2 * spy.calls["act"]
    assert spy.inboxes > 0  # plans arrived, and were walked


def test_the_requests_of_every_registered_policy_and_the_clis_logger_reach_nothing(tmp_path):
    from mg_envs.scenarios import load_scenario

    shared: dict = {}
    noisy, quiet = cli._logger(False), cli._logger(True)
    for name in installed_policies():
        for log in (noisy, quiet):
            run = evaluation_policies.RunSpec(load_scenario("faults/random_test"), "stressed", 3)
            request = run.request(name, shared, log)
            assert isinstance(request, PolicyRequest)
            assert forbidden_reachable(request, f"request of {name}") == []


def test_the_shipped_controllers_hold_nothing_of_the_simulator_after_a_fault_episode():
    """What the factories build from their requests, after an episode with exchanges."""
    from mg_envs.scenarios import load_scenario

    shared: dict = {}
    for name in ("droop", "consensus", "koopman-dmpc", "koopman-dmpc-exchange", "koopman-dmpc-paper", "central-mpc",
                 "nmpc-slsqp"):
        source = evaluation_policies.resolve_policy(name, shared)
        run = evaluation_policies.RunSpec(load_scenario("faults/packet_drop"), "paper", 0, max_cycles=4)
        policy = source.make(run)
        rollout(policy, scenario="faults/packet_drop", seed=0, max_cycles=4)
        assert forbidden_reachable(policy, name) == [], name
    assert forbidden_reachable(shared, "shared") == []

"""Compile a scenario against a grid and a preset: initial network configuration and a table of
events by control step. Also draws concrete scenarios from the randomized distribution.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from mg_envs.errors import ScenarioError
from mg_envs.faults import FAULT_EVENT_KINDS, apply_fault_event, check_fault_events, sample_faults
from mg_envs.grids.grid import Grid, adjacency_from_edges
from mg_envs.grids.presets import Preset
from mg_envs.scenarios import Event, LoadLevel, RandomSpec, Scenario


@dataclass(frozen=True)
class NetworkConfig:
    """What the network looks like between two events.

    Attributes:
        load_p_w, load_q_var: (n_buses,) load at every bus, drawn at V_ref (W, var).
        line_closed: bool (n_lines,).
        adjacency: (n_inv, n_inv) 0/1 communication graph.
        comm_graph: the graph's name (or ``"custom"``).
        link_up: (n_inv, n_inv) bool, False for a lost link (None: every link up).
        active: (n_inv,) bool, False for a tripped inverter (None: every inverter connected).
    """

    load_p_w: np.ndarray
    load_q_var: np.ndarray
    line_closed: np.ndarray
    adjacency: np.ndarray
    comm_graph: str
    link_up: np.ndarray | None = None
    active: np.ndarray | None = None

    def network_key(self) -> bytes:
        key = self.load_p_w.tobytes() + self.load_q_var.tobytes() + self.line_closed.tobytes()
        return key if self.active is None else key + b"active" + self.active.tobytes()


@dataclass(frozen=True)
class CompiledScenario:
    """A scenario bound to a grid and preset. ``events_by_step[k]`` fire at the start of step k."""

    scenario: Scenario
    n_steps: int
    initial: NetworkConfig
    initial_labels: tuple[str, ...]
    events_by_step: dict[int, tuple[Event, ...]]


def _check_refs(scenario: Scenario, grid: Grid, preset: Preset) -> None:
    where = f"scenario {scenario.name!r} on grid {grid.name!r}"
    if scenario.grid is not None and scenario.grid != grid.name:
        raise ScenarioError(
            f"{where}: the scenario is written for grid {scenario.grid!r} (its 'grid' field); run it "
            f"on that grid, or use the scenarios of grid {grid.name!r}"
        )
    try:
        preset.check_loads(grid.n_buses, f"preset {preset.name!r} on grid {grid.name!r}")
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    # a load may sit at any bus; the grid's load_buses are
    # where the default level applies and where random scenarios put loads
    for bus, _ in scenario.bus_loads:
        if not 1 <= bus <= grid.n_buses:
            raise ScenarioError(
                f"{where}: initial.loads.buses names bus {bus}; the grid's buses are 1..{grid.n_buses}"
            )
    for name in scenario.open_lines:
        _line(grid, name, f"{where}: initial.open_lines")
    if scenario.comm_graph is not None:
        _graph(grid, scenario.comm_graph, f"{where}: initial.comm_graph")
    check_fault_events(scenario.events, grid.n_inverters, where)
    for k, ev in enumerate(scenario.events):
        loc = f"{where}: events[{k}]"
        if ev.kind in FAULT_EVENT_KINDS:
            continue
        if ev.kind == "load":
            for bus in ev.buses:
                if not 1 <= bus <= grid.n_buses:
                    raise ScenarioError(f"{loc}.buses names bus {bus}; the grid's buses are 1..{grid.n_buses}")
        elif ev.kind == "line":
            for name in ev.lines:
                _line(grid, name, f"{loc}.lines")
        elif ev.graph is not None:
            _graph(grid, ev.graph, f"{loc}.graph")
        else:
            for a, b in ev.edges:
                if not (1 <= a <= grid.n_inverters and 1 <= b <= grid.n_inverters) or a == b:
                    raise ScenarioError(
                        f"{loc}.edges has ({a}, {b}); expected two different inverters in 1..{grid.n_inverters}"
                    )


def _line(grid: Grid, name: str, where: str) -> int:
    try:
        return grid.line_index(name)
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _graph(grid: Grid, name: str, where: str) -> np.ndarray:
    try:
        return grid.comm_adjacency(name)
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def initial_config(scenario: Scenario, grid: Grid, preset: Preset) -> NetworkConfig:
    """The network at t = 0 before the scenario's t = 0 events: loads, the grid's normal line
    status minus the scenario's open lines, and the communication graph."""
    p = np.zeros(grid.n_buses)
    q = np.zeros(grid.n_buses)
    for bus in grid.load_buses:
        p[bus - 1], q[bus - 1] = scenario.default_load.resolve(preset, bus)
    for bus, level in scenario.bus_loads:
        p[bus - 1], q[bus - 1] = level.resolve(preset, bus)
    closed = grid.normally_closed()
    for name in scenario.open_lines:
        closed[grid.line_index(name)] = False
    graph = scenario.comm_graph or grid.default_comm_graph
    return NetworkConfig(p, q, closed, grid.comm_adjacency(graph), graph)


def apply_event(config: NetworkConfig, event: Event, grid: Grid, preset: Preset) -> NetworkConfig:
    """The configuration after ``event`` (a new object; ``config`` is not changed)."""
    if event.kind in FAULT_EVENT_KINDS:
        return apply_fault_event(config, event)
    if event.kind == "load":
        p = config.load_p_w.copy()
        q = config.load_q_var.copy()
        for bus in event.buses:
            p[bus - 1], q[bus - 1] = event.level.resolve(preset, bus)
        return replace(config, load_p_w=p, load_q_var=q)
    if event.kind == "line":
        closed = config.line_closed.copy()
        for name in event.lines:
            closed[grid.line_index(name)] = event.closed
        return replace(config, line_closed=closed)
    if event.graph is not None:
        return replace(config, adjacency=grid.comm_adjacency(event.graph), comm_graph=event.graph)
    return replace(config, adjacency=adjacency_from_edges(grid.n_inverters, event.edges), comm_graph="custom")


def compile_scenario(scenario: Scenario, grid: Grid, preset: Preset) -> CompiledScenario:
    """Check every reference of ``scenario`` against ``grid`` and build the event table."""
    _check_refs(scenario, grid, preset)
    config = initial_config(scenario, grid, preset)
    labels = []
    by_step: dict[int, list[Event]] = {}
    for ev in sorted(scenario.events, key=lambda e: e.t_s):
        k = scenario.event_step(ev)
        if k == 0:
            config = apply_event(config, ev, grid, preset)
            labels.append(ev.label)
        else:
            by_step.setdefault(k, []).append(ev)
    return CompiledScenario(
        scenario, scenario.n_steps, config, tuple(labels), {k: tuple(v) for k, v in by_step.items()}
    )


# ---------------------------------------------------------------- the random distribution
#: Up to this many inverters :func:`random_connected_edges` draws its extra edges as it always did
#: (a permutation of every missing pair, O(n^2)), so the recorded trajectories stay bit-identical;
#: beyond it, the same distribution is drawn in O(n + n_extra) (random pairs, repeats redrawn).
DENSE_EDGE_DRAW_MAX_INVERTERS = 64


def random_connected_edges(n: int, n_extra: int, rng: np.random.Generator) -> tuple[tuple[int, int], ...]:
    """A random connected graph on inverters 1..n: a random spanning tree (each inverter, in a
    random order, joined to a uniformly drawn earlier one) plus ``n_extra`` distinct extra edges
    drawn uniformly among the pairs the tree lacks (all of them if fewer). Sorted 1-based pairs."""
    order = rng.permutation(n) + 1
    if n <= DENSE_EDGE_DRAW_MAX_INVERTERS:
        edges = set()
        for k in range(1, n):
            parent = order[rng.integers(0, k)]
            a, b = sorted((int(order[k]), int(parent)))
            edges.add((a, b))
        missing = [(a, b) for a in range(1, n + 1) for b in range(a + 1, n + 1) if (a, b) not in edges]
        for idx in rng.permutation(len(missing))[: max(0, n_extra)]:
            edges.add(missing[int(idx)])
        return tuple(sorted(edges))
    parents = order[rng.integers(0, np.arange(1, n))]  # child order[k] joins order[j], j uniform in 0..k-1
    lo, hi = np.minimum(order[1:], parents), np.maximum(order[1:], parents)
    edges = set(zip(lo.tolist(), hi.tolist()))
    want = min(max(0, n_extra), n * (n - 1) // 2 - len(edges))
    if want > n * (n - 1) // 4:  # more than half of all pairs: the output itself is O(n^2)
        missing = [(a, b) for a in range(1, n + 1) for b in range(a + 1, n + 1) if (a, b) not in edges]
        chosen = rng.choice(len(missing), size=want, replace=False)
        return tuple(sorted(edges | {missing[int(i)] for i in chosen}))
    target = len(edges) + want
    while len(edges) < target:  # each draw is new with probability > 1/2: O(want) draws expected
        pairs = rng.integers(1, n + 1, size=(2 * (target - len(edges)) + 8, 2))
        for a, b in pairs.tolist():
            if a != b:
                edges.add((a, b) if a < b else (b, a))
                if len(edges) == target:
                    break
    return tuple(sorted(edges))


def sample_scenario(base: Scenario, grid: Grid, rng: np.random.Generator) -> Scenario:
    """Draw one concrete scenario from ``base.random`` (a :class:`RandomSpec`) with ``rng``.

    Every draw comes from ``rng``: the same generator state gives the same scenario.
    """
    spec: RandomSpec = base.random
    dt = base.control_period_s
    bus_loads = []
    for bus in grid.load_buses:
        if rng.random() < spec.load_off_prob:
            bus_loads.append((bus, LoadLevel("off")))
        else:
            bus_loads.append((bus, LoadLevel(scale=float(rng.uniform(*spec.load_scale)))))
    comm_edges = None
    if rng.random() < spec.random_graph_prob:
        comm_edges = random_connected_edges(grid.n_inverters, int(rng.integers(spec.comm_extra_edges[0], spec.comm_extra_edges[1] + 1)), rng)
    kinds = list(spec.event_kinds)
    weights = np.array([spec.event_kinds[k] for k in kinds], dtype=float)
    weights /= weights.sum()
    n_events = int(rng.integers(spec.n_events[0], spec.n_events[1] + 1))
    lo_k = max(1, int(np.ceil(spec.event_time_s[0] / dt - 1e-9)))
    hi_k = min(base.n_steps - 1, int(np.floor(spec.event_time_s[1] / dt + 1e-9)))
    steps = sorted(int(rng.integers(lo_k, hi_k + 1)) for _ in range(n_events)) if hi_k >= lo_k else []
    normal = grid.normally_closed()
    closed = normal.copy()
    switchable = (np.arange(grid.n_lines) if grid.switchable_lines is None
                  else np.array([grid.line_index(x) for x in grid.switchable_lines], dtype=int))
    events = []
    for k in steps:
        kind = kinds[int(rng.choice(len(kinds), p=weights))]
        t = round(k * dt, 12)
        if kind == "load":
            n_load = len(grid.load_buses)
            if n_load == 0:
                continue  # a grid without load buses has no load to change
            n_b = int(rng.integers(min(spec.load_event_buses[0], n_load), min(spec.load_event_buses[1], n_load) + 1))
            buses = tuple(int(b) for b in rng.choice(grid.load_buses, size=n_b, replace=False))
            level = LoadLevel(scale=float(rng.uniform(*spec.step_scale))) if rng.random() >= spec.load_event_off_prob else LoadLevel("off")
            events.append(Event(t, "load", buses=buses, level=level))
        elif kind == "line":
            if switchable.size == 0:
                continue
            line = int(switchable[int(rng.integers(0, switchable.size))])
            leaving_normal = closed[line] == normal[line]
            if leaving_normal and np.count_nonzero(closed != normal) >= spec.max_open_lines:
                continue  # already at the limit of switched lines: skip rather than bias the draw
            closed[line] = not closed[line]
            events.append(Event(t, "line", lines=(grid.lines[line].name,), closed=bool(closed[line])))
        else:
            edges = random_connected_edges(grid.n_inverters, int(rng.integers(spec.comm_extra_edges[0], spec.comm_extra_edges[1] + 1)), rng)
            events.append(Event(t, "comm", edges=edges))
    if comm_edges is not None:
        events.insert(0, Event(0.0, "comm", edges=comm_edges))
    faults = base.faults
    if faults is not None and faults.random is not None:
        graph = (adjacency_from_edges(grid.n_inverters, comm_edges) if comm_edges is not None
                 else grid.comm_adjacency(base.comm_graph or grid.default_comm_graph))
        faults, drawn = sample_faults(faults, grid.n_inverters, graph, dt, base.n_steps, rng)
        events.extend(Event(t, kind, **fields) for t, kind, fields in drawn)
    return replace(
        base,
        name=f"{base.name}",
        bus_loads=tuple(bus_loads),
        events=tuple(events),
        random=None,
        faults=faults,
    )

"""Compile a scenario against a grid and a preset: initial network configuration and a table of
events by control step.

:class:`NetworkConfig` is what the network looks like between two events (loads, line status,
communication graph, lost links, tripped inverters); :func:`apply_event` is the one place where
an event (a fault event too) changes it. Concrete scenarios are drawn from a randomized one by
:mod:`mg_envs.scenarios.sampling`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from mg_envs.errors import ScenarioError
from mg_envs.grids.grid import Grid, adjacency_from_edges
from mg_envs.grids.presets import Preset
from mg_envs.scenarios.faults import FAULT_EVENT_KINDS, check_fault_events
from mg_envs.scenarios.scenario import Event, Scenario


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


def apply_fault_event(config: NetworkConfig, event: Event) -> NetworkConfig:
    """The configuration after a fault event (a new object; ``config`` is not changed)."""
    n = config.adjacency.shape[0]
    if event.kind == "link":
        up = np.ones((n, n), dtype=bool) if config.link_up is None else config.link_up.copy()
        for a, b in event.edges:
            up[a - 1, b - 1] = up[b - 1, a - 1] = event.closed
        return replace(config, link_up=None if up.all() else up)
    active = np.ones(n, dtype=bool) if config.active is None else config.active.copy()
    for i in event.inverters:
        active[i - 1] = event.kind == "reconnect"
    return replace(config, active=None if active.all() else active)


def effective_adjacency(config: NetworkConfig) -> np.ndarray:
    """The communication graph without the links of tripped inverters (a tripped unit is silent)."""
    if config.active is None:
        return config.adjacency
    keep = config.active.astype(float)
    return config.adjacency * keep[:, None] * keep[None, :]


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

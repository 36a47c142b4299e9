"""Random scenarios: one concrete scenario drawn from a randomized one at every reset.

:func:`sample_scenario` draws the loads, the events and the communication graphs of a scenario's
``random`` block (:class:`~mg_envs.scenarios.scenario.RandomSpec`), :func:`sample_faults` the
faults of its ``faults.random`` block (:class:`~mg_envs.scenarios.faults.RandomFaults`). Every
draw comes from the generator given: the same generator state gives the same scenario.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from mg_envs.grids.grid import Grid, adjacency_from_edges
from mg_envs.scenarios.faults import RANDOM_KINDS, FaultSpec, NoiseSpec
from mg_envs.scenarios.scenario import Event, LoadLevel, RandomSpec, Scenario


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


def sample_faults(spec: FaultSpec, n_inv: int, adjacency: np.ndarray, dt: float, n_steps: int,
                  rng: np.random.Generator) -> tuple[FaultSpec, list[tuple[float, str, dict]]]:
    """Draw one episode's faults from ``spec.random`` with ``rng``.

    Returns the concrete :class:`FaultSpec` (no ``random``) and fault events as
    ``(t_s, kind, fields)``. Link losses hit an edge of ``adjacency`` (the graph at t = 0); a
    trip never takes the last connected inverter.
    """
    rnd = spec.random
    kinds = [k for k in RANDOM_KINDS if rnd.kinds.get(k, 0) > 0]
    w = np.array([rnd.kinds[k] for k in kinds])
    drop, delay, noise = spec.packet_drop_prob, spec.comm_delay_steps, spec.noise
    events: list[tuple[float, str, dict]] = []
    edges = [(int(i) + 1, int(j) + 1) for i, j in zip(*np.nonzero(np.triu(adjacency, 1)))]
    tripped: set[int] = set()
    for _ in range(int(rng.integers(rnd.n_faults[0], rnd.n_faults[1] + 1))):
        kind = kinds[int(rng.choice(len(kinds), p=w / w.sum()))]
        k0 = int(np.clip(round(rng.uniform(*rnd.time_s) / dt), 1, n_steps - 1))
        k1 = k0 + max(1, int(round(rng.uniform(*rnd.outage_s) / dt)))
        t0, t1 = round(k0 * dt, 12), round(k1 * dt, 12)
        if kind == "packet_drop":
            drop = float(rng.uniform(*rnd.drop_prob))
        elif kind == "delay":
            delay = int(rng.integers(rnd.delay_steps[0], rnd.delay_steps[1] + 1))
        elif kind == "noise":
            s = float(rng.uniform(*rnd.noise_scale))
            noise = NoiseSpec(*(s * rnd.noise_std.stds))
        elif kind == "link_loss" and edges:
            edge = edges[int(rng.integers(0, len(edges)))]
            events.append((t0, "link", {"edges": (edge,), "closed": False}))
            if k1 < n_steps:
                events.append((t1, "link", {"edges": (edge,), "closed": True}))
        elif kind == "trip" and len(tripped) < n_inv - 1:
            i = int(rng.choice([x for x in range(1, n_inv + 1) if x not in tripped]))
            tripped.add(i)  # at most one trip per inverter per episode
            events.append((t0, "trip", {"inverters": (i,)}))
            if k1 < n_steps:
                events.append((t1, "reconnect", {"inverters": (i,)}))
    return replace(spec, packet_drop_prob=drop, comm_delay_steps=delay, noise=noise, random=None), events

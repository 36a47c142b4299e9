"""The communication graphs of a grid: adjacency from edges, and the electrical neighbours that
a grid without a named graph talks to (the inverters next to each other along the feeder).
"""

from __future__ import annotations

from collections import deque

import numpy as np


def adjacency_from_edges(n: int, edges) -> np.ndarray:
    """Symmetric 0/1 adjacency (n, n) from 1-based undirected edges."""
    adj = np.zeros((n, n))
    for a, b in edges:
        adj[a - 1, b - 1] = adj[b - 1, a - 1] = 1.0
    return adj


def electrical_neighbours(
    n_buses: int, lines, inverter_buses, line_closed=None
) -> tuple[tuple[int, int], ...]:
    """Communication edges between electrically adjacent inverters (1-based, sorted).

    Inverters i and j are neighbours when they sit at the same bus, or when a path of closed
    lines joins their buses without passing through a third bus that holds an inverter: the
    inverters next to each other along the feeder. The graph is connected whenever the network
    is. For inverters behind coupling lines, pass the network buses they attach to (a bus may
    then repeat) and the network lines.

    Args:
        n_buses: number of buses.
        lines: :class:`Line` objects.
        inverter_buses: 1-based bus of every inverter (repeats allowed).
        line_closed: bool (n_lines,) status (default: the lines' normal state).
    """
    if line_closed is None:
        line_closed = [not ln.normally_open for ln in lines]
    nbrs: list[list[int]] = [[] for _ in range(n_buses)]
    for ln, closed in zip(lines, line_closed):
        if closed:
            nbrs[ln.from_bus - 1].append(ln.to_bus - 1)
            nbrs[ln.to_bus - 1].append(ln.from_bus - 1)
    at_bus: dict[int, list[int]] = {}
    for k, b in enumerate(inverter_buses):
        at_bus.setdefault(b - 1, []).append(k + 1)
    edges = set()
    for start, here in at_bus.items():
        edges.update((a, b) for a in here for b in here if a < b)
        seen = {start}
        queue = deque([start])
        while queue:
            bus = queue.popleft()
            for nxt in nbrs[bus]:
                if nxt in seen:
                    continue
                seen.add(nxt)
                if nxt in at_bus:
                    edges.update(tuple(sorted((a, b))) for a in here for b in at_bus[nxt])
                else:
                    queue.append(nxt)
    return tuple(sorted(edges))

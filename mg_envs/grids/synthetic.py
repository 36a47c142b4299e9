"""A seeded family of synthetic lossy microgrids, from a handful to thousands of inverters.

``synthetic_grid(n, topology)`` builds a grid of ``2 n`` buses: a backbone of ``n`` load buses
(buses ``1..n``) and ``n`` inverter buses (``n + 1..2 n``), inverter ``k`` joined to backbone
bus ``k`` by a short, mostly inductive coupling line (its output filter and transformer). The
backbone is

- ``"feeder"``: a radial tree; backbone bus ``k`` hangs off one of the (up to) three buses
  before it, drawn at random, so the feeder has laterals of random length;
- ``"ring"``: a closed ring ``1 - 2 - ... - n - 1``;
- ``"meshed"``: the ring plus ``max(1, round(chord_fraction * n))`` random chords between
  backbone buses at least two apart on the ring.

Every line is lossy. A backbone line has inductance ``L ~ U(l_mh)`` (mH) and resistance
``R = (R/X) * 2 pi f0 L`` with ``R/X ~ U(r_over_x)``; a coupling line has ``L ~ U(stub_l_mh)``
and ``R/X = stub_r_over_x``. The defaults (0.5-3 mH, R/X 0.1-0.5; couplings 0.5-1.5 mH,
R/X 0.1) keep the line reactances in the range of the paper's 14-bus grid while adding the
resistance of medium-voltage lines. Every draw comes from ``numpy.random.default_rng(seed)``:
the same arguments give the same grid.

The loads sit at the backbone buses (``load_buses = 1..n``); no load sits at an inverter bus.
The communication graphs are generated from the grid and stored in it by name:

- ``"electrical"`` (the default): inverters ``i`` and ``j`` talk when their backbone buses are
  joined by a line (electrical neighbours); connected because the backbone is;
- ``"electrical_2hop"``: inverters whose backbone buses are at most two lines apart.
"""

from __future__ import annotations

import math

import numpy as np

from mg_envs.grids.grid import Grid, Line

TOPOLOGIES = ("feeder", "ring", "meshed")


def _check_range(name: str, value, lo_min: float = 0.0) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r}: expected a pair (low, high) of numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo_min <= lo <= hi):
        raise ValueError(f"{name}={value!r}: expected finite {lo_min:g} <= low <= high")
    return lo, hi


def _backbone_edges(n: int, topology: str, rng: np.random.Generator, chord_fraction: float):
    """0-based backbone edges (a, b), a < b, in a fixed order."""
    if topology == "feeder":
        return [(int(rng.integers(max(0, k - 3), k)), k) for k in range(1, n)]
    edges = [(k, k + 1) for k in range(n - 1)] + [(0, n - 1)]
    if topology == "meshed":
        present = set(edges)
        want = max(1, round(chord_fraction * n))
        tries = 0
        while want > 0 and tries < 100 * n:
            tries += 1
            a, b = sorted(int(x) for x in rng.integers(0, n, size=2))
            ring_gap = min(b - a, n - (b - a))
            if ring_gap < 2 or (a, b) in present:
                continue
            present.add((a, b))
            edges.append((a, b))
            want -= 1
    return edges


def synthetic_grid(
    n_inverters: int,
    topology: str = "feeder",
    seed: int = 0,
    *,
    l_mh: tuple[float, float] = (0.5, 3.0),
    r_over_x: tuple[float, float] = (0.1, 0.5),
    stub_l_mh: tuple[float, float] = (0.5, 1.5),
    stub_r_over_x: float = 0.1,
    chord_fraction: float = 0.1,
    f0_hz: float = 60.0,
) -> Grid:
    """A synthetic lossy grid with ``n_inverters`` inverters and ``2 * n_inverters`` buses.

    Args:
        n_inverters: number of inverters, >= 3.
        topology: ``"feeder"``, ``"ring"`` or ``"meshed"`` (see the module docstring).
        seed: seed of the generator that draws the tree, the chords and the line data.
        l_mh: (low, high) of the backbone line inductances (mH).
        r_over_x: (low, high) of the backbone lines' R/X ratio.
        stub_l_mh: (low, high) of the inverter coupling line inductances (mH).
        stub_r_over_x: R/X of the coupling lines.
        chord_fraction: chords per backbone bus of a meshed grid.
        f0_hz: nominal frequency (Hz).

    Lines are named ``L1..`` (backbone, in the order built) and ``S1..Sn`` (coupling of
    inverter k).
    """
    if not (isinstance(n_inverters, (int, np.integer)) and not isinstance(n_inverters, bool)
            and n_inverters >= 3):
        raise ValueError(f"n_inverters={n_inverters!r}: expected an integer >= 3")
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology={topology!r}: expected one of {TOPOLOGIES}")
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed={seed!r}: expected an integer >= 0")
    l_lo, l_hi = _check_range("l_mh", l_mh)
    rx_lo, rx_hi = _check_range("r_over_x", r_over_x)
    s_lo, s_hi = _check_range("stub_l_mh", stub_l_mh)
    if l_lo <= 0 or s_lo <= 0:
        raise ValueError(f"l_mh={l_mh!r}, stub_l_mh={stub_l_mh!r}: inductances must be positive")
    if not (math.isfinite(stub_r_over_x) and stub_r_over_x >= 0):
        raise ValueError(f"stub_r_over_x={stub_r_over_x!r}: expected a finite number >= 0")
    if not (math.isfinite(chord_fraction) and 0 <= chord_fraction <= 1):
        raise ValueError(f"chord_fraction={chord_fraction!r}: expected a number in [0, 1]")
    if not (math.isfinite(f0_hz) and f0_hz > 0):
        raise ValueError(f"f0_hz={f0_hz!r}: expected a positive frequency")
    n = int(n_inverters)
    rng = np.random.default_rng(int(seed))
    omega0 = 2.0 * math.pi * f0_hz
    edges = _backbone_edges(n, topology, rng, chord_fraction)
    lines = []
    for k, (a, b) in enumerate(edges):
        ind = float(rng.uniform(l_lo, l_hi))
        rx = float(rng.uniform(rx_lo, rx_hi))
        lines.append(Line(f"L{k + 1}", a + 1, b + 1, round(ind, 6), round(rx * omega0 * ind * 1e-3, 6)))
    for k in range(n):
        ind = float(rng.uniform(s_lo, s_hi))
        lines.append(Line(f"S{k + 1}", k + 1, n + k + 1, round(ind, 6),
                          round(stub_r_over_x * omega0 * ind * 1e-3, 6)))
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for a, b in edges:
        neighbours[a].add(b)
        neighbours[b].add(a)
    one_hop = sorted({(min(a, b) + 1, max(a, b) + 1) for a, b in edges})
    two_hop = set(one_hop)
    for a in range(n):
        for b in neighbours[a]:
            for c in neighbours[b]:
                if c != a:
                    two_hop.add((min(a, c) + 1, max(a, c) + 1))
    return Grid(
        name=f"synthetic_{topology}_{n}_seed{seed}",
        n_buses=2 * n,
        lines=tuple(lines),
        inverter_buses=tuple(range(n + 1, 2 * n + 1)),
        load_buses=tuple(range(1, n + 1)),
        comm_graphs={"electrical": tuple(one_hop), "electrical_2hop": tuple(sorted(two_hop))},
        default_comm_graph="electrical",
        f0_hz=float(f0_hz),
        description=(
            f"Synthetic {topology} microgrid (seed {seed}): {n} backbone load buses, {n} inverter "
            f"buses on coupling lines; backbone L ~ U{(l_lo, l_hi)} mH with R/X ~ U{(rx_lo, rx_hi)}, "
            f"couplings L ~ U{(s_lo, s_hi)} mH with R/X {stub_r_over_x:g}"
        ),
    )

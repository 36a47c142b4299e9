"""The grid as data: buses, lines, inverter buses, load buses and communication graphs.

The paper's IEEE 14-bus grid is the shipped default (``mg_envs/data/grids/ieee14_paper.json``);
any other grid with any number of inverters loads from a file of the same shape, without code
changes. Buses are numbered from 1 in files and in messages; arrays are indexed from 0.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mg_envs.errors import GridError, did_you_mean, reject_unknown_keys

GRID_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Line:
    """One lossless (optionally resistive) line between two buses.

    Attributes:
        name: label used by scenarios (``"B4"``).
        from_bus, to_bus: 1-based bus numbers.
        l_mh: series inductance in millihenry.
        r_ohm: series resistance in ohm (the paper's lines are lossless: 0).
    """

    name: str
    from_bus: int
    to_bus: int
    l_mh: float
    r_ohm: float = 0.0


@dataclass(frozen=True)
class Grid:
    """A microgrid topology.

    Attributes:
        name: identifier.
        n_buses: number of buses, numbered 1..n_buses.
        lines: the branches, in file order (their index is the line index of events).
        inverter_buses: 1-based buses holding the grid-forming inverters; inverter k (agent
            ``inverter_{k+1}``) sits at ``inverter_buses[k]``.
        load_buses: 1-based buses that may hold a constant-impedance load.
        comm_graphs: named undirected communication graphs over inverters (1-based pairs).
        default_comm_graph: the graph used when a scenario names none.
        f0_hz: nominal frequency used to turn inductances into reactances.
    """

    name: str
    n_buses: int
    lines: tuple[Line, ...]
    inverter_buses: tuple[int, ...]
    load_buses: tuple[int, ...]
    comm_graphs: dict[str, tuple[tuple[int, int], ...]] = field(hash=False)
    default_comm_graph: str
    f0_hz: float = 60.0
    description: str = ""

    def __post_init__(self) -> None:
        where = f"grid {self.name!r}"
        if self.n_buses < 1:
            raise GridError(f"{where}: n_buses must be >= 1, got {self.n_buses}")
        if not self.inverter_buses:
            raise GridError(f"{where}: inverter_buses is empty; a microgrid needs one inverter")
        for b in (*self.inverter_buses, *self.load_buses):
            if not 1 <= b <= self.n_buses:
                raise GridError(
                    f"{where}: bus {b} is outside 1..{self.n_buses}; buses are numbered from 1"
                )
        if len(set(self.inverter_buses)) != len(self.inverter_buses):
            raise GridError(f"{where}: inverter_buses {list(self.inverter_buses)} repeat a bus")
        names = [ln.name for ln in self.lines]
        if len(set(names)) != len(names):
            raise GridError(f"{where}: line names repeat: {names}")
        for ln in self.lines:
            if not (1 <= ln.from_bus <= self.n_buses and 1 <= ln.to_bus <= self.n_buses):
                raise GridError(
                    f"{where}: line {ln.name} joins buses {ln.from_bus}-{ln.to_bus}, "
                    f"expected buses in 1..{self.n_buses}"
                )
            if ln.from_bus == ln.to_bus:
                raise GridError(f"{where}: line {ln.name} joins bus {ln.from_bus} to itself")
            if not (np.isfinite(ln.l_mh) and ln.l_mh > 0):
                raise GridError(
                    f"{where}: line {ln.name} has l_mh={ln.l_mh}; expected a positive inductance"
                )
            if not (np.isfinite(ln.r_ohm) and ln.r_ohm >= 0):
                raise GridError(f"{where}: line {ln.name} has r_ohm={ln.r_ohm}; expected >= 0")
        n = self.n_inverters
        for gname, edges in self.comm_graphs.items():
            for a, b in edges:
                if not (1 <= a <= n and 1 <= b <= n) or a == b:
                    raise GridError(
                        f"{where}: communication graph {gname!r} has edge ({a}, {b}); "
                        f"expected two different inverters in 1..{n}"
                    )
        if self.default_comm_graph not in self.comm_graphs:
            raise GridError(
                f"{where}: default_comm_graph {self.default_comm_graph!r} is not one of "
                f"{sorted(self.comm_graphs)}{did_you_mean(self.default_comm_graph, self.comm_graphs)}"
            )

    @property
    def n_inverters(self) -> int:
        return len(self.inverter_buses)

    @property
    def n_lines(self) -> int:
        return len(self.lines)

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(f"inverter_{k + 1}" for k in range(self.n_inverters))

    def line_index(self, name: str) -> int:
        """0-based index of the line called ``name``; a clear error if there is none."""
        names = [ln.name for ln in self.lines]
        if name not in names:
            raise GridError(
                f"grid {self.name!r} has no line {name!r}{did_you_mean(name, names)}; "
                f"lines are {names}"
            )
        return names.index(name)

    def comm_adjacency(self, graph: str) -> np.ndarray:
        """Symmetric 0/1 adjacency matrix (n_inverters, n_inverters) of a named graph."""
        if graph not in self.comm_graphs:
            raise GridError(
                f"grid {self.name!r} has no communication graph {graph!r}"
                f"{did_you_mean(graph, self.comm_graphs)}; graphs are {sorted(self.comm_graphs)}"
            )
        return adjacency_from_edges(self.n_inverters, self.comm_graphs[graph])


def adjacency_from_edges(n: int, edges) -> np.ndarray:
    """Symmetric 0/1 adjacency (n, n) from 1-based undirected edges."""
    adj = np.zeros((n, n))
    for a, b in edges:
        adj[a - 1, b - 1] = adj[b - 1, a - 1] = 1.0
    return adj


_GRID_KEYS = {
    "format_version", "name", "description", "f0_hz", "n_buses", "inverter_buses",
    "load_buses", "lines", "comm_graphs", "default_comm_graph",
}
_LINE_KEYS = {"name", "from_bus", "to_bus", "l_mh", "r_ohm"}


def grid_from_dict(data: dict[str, Any], source: str = "<dict>") -> Grid:
    """Build a :class:`Grid` from the JSON structure of a grid file, with named errors."""
    if not isinstance(data, dict):
        raise GridError(f"{source}: a grid file holds a JSON object, got {type(data).__name__}")
    reject_unknown_keys(data, _GRID_KEYS, source, GridError)
    version = data.get("format_version", GRID_FORMAT_VERSION)
    if version != GRID_FORMAT_VERSION:
        raise GridError(
            f"{source}: format_version {version!r} is not supported; expected {GRID_FORMAT_VERSION}"
        )
    for key in ("name", "n_buses", "inverter_buses", "lines", "comm_graphs"):
        if key not in data:
            raise GridError(f"{source}: missing required field {key!r}")
    lines = []
    for k, ln in enumerate(data["lines"]):
        reject_unknown_keys(ln, _LINE_KEYS, f"{source}: lines[{k}]", GridError)
        try:
            lines.append(
                Line(
                    name=str(ln["name"]),
                    from_bus=int(ln["from_bus"]),
                    to_bus=int(ln["to_bus"]),
                    l_mh=float(ln["l_mh"]),
                    r_ohm=float(ln.get("r_ohm", 0.0)),
                )
            )
        except KeyError as exc:
            raise GridError(f"{source}: lines[{k}] is missing field {exc.args[0]!r}") from None
    graphs = {
        str(g): tuple((int(a), int(b)) for a, b in edges)
        for g, edges in data["comm_graphs"].items()
    }
    try:
        return _grid(data, lines, graphs)
    except GridError as exc:
        msg = str(exc)
        raise GridError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def _grid(data: dict[str, Any], lines: list[Line], graphs: dict) -> Grid:
    return Grid(
        name=str(data["name"]),
        n_buses=int(data["n_buses"]),
        lines=tuple(lines),
        inverter_buses=tuple(int(b) for b in data["inverter_buses"]),
        load_buses=tuple(int(b) for b in data.get("load_buses", [])),
        comm_graphs=graphs,
        default_comm_graph=str(data.get("default_comm_graph", next(iter(graphs), ""))),
        f0_hz=float(data.get("f0_hz", 60.0)),
        description=str(data.get("description", "")),
    )


def shipped_grids() -> list[str]:
    """Names of the grids shipped with the package."""
    folder = resources.files("mg_envs") / "data" / "grids"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


@lru_cache(maxsize=32)
def _load_shipped(name: str) -> Grid:
    path = resources.files("mg_envs") / "data" / "grids" / f"{name}.json"
    return grid_from_dict(json.loads(path.read_text()), source=f"grid file {name}.json")


def load_grid(grid: str | Path | Grid | dict | None = None) -> Grid:
    """Return a :class:`Grid` from a shipped name, a JSON file path, a dict or a Grid.

    ``None`` gives the paper's 14-bus grid.
    """
    if grid is None:
        return _load_shipped("ieee14_paper")
    if isinstance(grid, Grid):
        return grid
    if isinstance(grid, dict):
        return grid_from_dict(grid)
    text = str(grid)
    if text in shipped_grids():
        return _load_shipped(text)
    path = Path(text)
    if path.suffix == ".json" or path.exists():
        if not path.is_file():
            raise GridError(f"grid file {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise GridError(f"grid file {path} is not valid JSON: {exc}") from None
        return grid_from_dict(data, source=f"grid file {path}")
    raise GridError(
        f"unknown grid {text!r}{did_you_mean(text, shipped_grids())}; shipped grids are "
        f"{shipped_grids()}, or pass a path to a grid JSON file"
    )

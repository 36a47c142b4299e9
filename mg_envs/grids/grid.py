"""The grid as data: buses, lines, inverter buses, load buses, communication graphs, presets.

The paper's IEEE 14-bus grid is the shipped default (``mg_envs/data/grids/ieee14_paper.json``);
any other grid with any number of inverters loads from a file of the same shape, without code
changes. Buses are numbered from 1 in files and in messages; arrays are indexed from 0.

Besides the paper's grid the package ships benchmark networks converted from pandapower by
``python -m mg_envs.grid_convert`` (``cigre_lv``, ``ieee33``, ``cigre_mv``); those files also
carry their own parameter presets (voltage level, ratings, per-bus loads), because the paper's
presets are for a 120 V grid. Synthetic grids are made by name: ``"synthetic_feeder_100"``
(or ``..._ring_...``, ``..._meshed_...``, with an optional ``_seed<k>`` suffix) calls
:func:`mg_envs.grids.synthetic.synthetic_grid`. Files are read and written by
:mod:`mg_envs.grids.grid_io`; pandapower networks converted by
:mod:`mg_envs.grids.pandapower_import` and :mod:`mg_envs.grids.pandapower_export`. The public
face of all of them is :mod:`mg_envs.grid`.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from mg_envs import validate as check
from mg_envs.errors import GridError, did_you_mean
from mg_envs.grids.presets import Preset
from mg_envs.grids.topology import adjacency_from_edges, electrical_neighbours

GRID_FORMAT_VERSION = 1
#: Line inductances a grid may hold (mH): 1 nH (shorter is one bus) to 1 kH.
MIN_L_MH, MAX_L_MH = 1e-6, 1e6
#: Largest line resistance (ohm).
MAX_R_OHM = 1e6
#: Largest magnitude of a line's shunt conductance or susceptance (microsiemens).
MAX_SHUNT_US = 1e9
#: Where an open line is disconnected (:attr:`Line.open_at`).
OPEN_AT = ("both", "from", "to")
#: Nominal frequencies a grid may have (Hz).
MIN_F0_HZ, MAX_F0_HZ = 1.0, 1000.0
#: A grid's name is an identifier, never a path: letters, digits, ``_``, ``-`` and ``.``, starting
#: with a letter or digit (so neither ``..`` nor ``/tmp/x`` nor a hidden file), at most
#: :data:`MAX_NAME_LENGTH` characters (scenario folders are looked up by it).
MAX_NAME_LENGTH = 100
GRID_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def check_grid_name(name: Any, where: str = "grid") -> str:
    """``name`` if it is a valid grid name (:data:`GRID_NAME`), else GridError naming it."""
    if not isinstance(name, str):
        raise GridError(f"{where} name={check.show(name)}; expected a string")
    if not (len(name) <= MAX_NAME_LENGTH and GRID_NAME.fullmatch(name)):
        raise GridError(
            f"{where} name {check.show(name)} is not an identifier; expected 1-{MAX_NAME_LENGTH} letters, digits, "
            "'_', '-' or '.', starting with a letter or digit (a grid's name is never a path: pass a path to a "
            "grid file as the grid itself)"
        )
    return name


class FrozenMapping(Mapping):
    """A read-only mapping: the dict fields of a frozen :class:`Grid` (communication graphs,
    presets), so that a grid shared by many envs (the shipped grids are cached) cannot be changed
    through one of them. Equal to a dict with the same items; pickles and copies as a value."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping = ()) -> None:
        object.__setattr__(self, "_items", dict(items))

    def __getitem__(self, key):
        return self._items[key]

    def __iter__(self) -> Iterator:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __setattr__(self, key, value):
        raise AttributeError(f"a grid's {type(self).__name__} is read-only")

    def __reduce__(self):
        return type(self), (self._items,)

    def __repr__(self) -> str:
        return repr(self._items)


def bus_number(value: Any, where: str, n_buses: int | None = None) -> int:
    """``value`` as an int bus number (a whole float or numpy integer too), else GridError; the
    range 1..n_buses is checked by :class:`Grid`, whose messages name the line or list."""
    try:
        return check.integer(value, where, GridError, minimum=-check.MAX_COUNT)
    except GridError:
        expected = f"in 1..{n_buses}" if n_buses is not None else "(buses are numbered from 1)"
        raise GridError(f"{where}={check.show(value)}; expected an integer bus number {expected}") from None


def _sequence(value: Any, where: str) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise GridError(f"{where}={check.show(value)}; expected a list")
    return tuple(value)


@dataclass(frozen=True)
class Line:
    """One branch between two buses: the pi model of a line or a transformer.

    A series resistance and inductance, and a shunt admittance ``g + j b`` split in two halves,
    one at each end (the pi model: a line's charging capacitance, b = 2 pi f0 C > 0; a
    transformer's magnetising branch, g >= 0 for the iron losses and b < 0 for the magnetising
    current). The paper's lines are series inductances only (no shunt).

    Attributes:
        name: label used by scenarios (``"B4"``).
        from_bus, to_bus: 1-based bus numbers.
        l_mh: series inductance in millihenry (reactance 2 pi f0 L).
        r_ohm: series resistance in ohm (the paper's lines are lossless: 0).
        normally_open: the line is open in the grid's normal state (a tie switch); scenarios
            may close it.
        g_shunt_us, b_shunt_us: the whole shunt conductance and susceptance of the pi model at
            f0 (microsiemens), half at each end; 0 for a series branch.
        open_at: where the line is disconnected when it is open: ``"both"`` ends (default), or only
            its ``"from"`` or ``"to"`` end (a line switch at that end, as in pandapower): the open
            line then still hangs from its other end, and its charging loads that bus.
    """

    name: str
    from_bus: int
    to_bus: int
    l_mh: float
    r_ohm: float = 0.0
    normally_open: bool = False
    g_shunt_us: float = 0.0
    b_shunt_us: float = 0.0
    open_at: str = "both"

    def __post_init__(self) -> None:
        # the types, as the grid file's reader checks them (the ranges are checked by Grid, which
        # knows the buses); numpy scalars become Python numbers, whole floats integers
        if not (isinstance(self.name, str) and self.name):
            raise GridError(f"line name={check.show(self.name)}; expected a non-empty string")
        where = f"line {self.name!r}: "
        set_ = object.__setattr__
        for key in ("from_bus", "to_bus"):
            set_(self, key, bus_number(getattr(self, key), where + key))
        for key in ("l_mh", "r_ohm", "g_shunt_us", "b_shunt_us"):
            set_(self, key, check.number(getattr(self, key), where + key, GridError))
        if not isinstance(self.normally_open, (bool, np.bool_)):
            raise GridError(f"{where}normally_open={check.show(self.normally_open)}; expected true or false")
        set_(self, "normally_open", bool(self.normally_open))
        if self.open_at not in OPEN_AT:
            raise GridError(f"{where}open_at={check.show(self.open_at)}; expected one of {list(OPEN_AT)}")
        # the ranges, with the messages a grid gives (the buses' range needs the grid: Grid checks it)
        ln = f"line {self.name}"
        if self.from_bus == self.to_bus:
            raise GridError(f"{ln} joins bus {self.from_bus} to itself")
        if not self.l_mh > 0:
            raise GridError(f"{ln} has l_mh={self.l_mh}; expected a positive inductance")
        if not MIN_L_MH <= self.l_mh <= MAX_L_MH:
            raise GridError(f"{ln} has l_mh={self.l_mh}; expected an inductance in [{MIN_L_MH:g}, {MAX_L_MH:g}] mH "
                            "(a shorter line is the same bus: merge the two)")
        if not self.r_ohm >= 0:
            raise GridError(f"{ln} has r_ohm={self.r_ohm}; expected a resistance >= 0")
        if self.r_ohm > MAX_R_OHM:
            raise GridError(f"{ln} has r_ohm={self.r_ohm}; expected a resistance <= {MAX_R_OHM:g} ohm")
        if not 0.0 <= self.g_shunt_us <= MAX_SHUNT_US:
            raise GridError(f"{ln} has g_shunt_us={self.g_shunt_us}; expected a shunt conductance in "
                            f"[0, {MAX_SHUNT_US:g}] microsiemens")
        if not abs(self.b_shunt_us) <= MAX_SHUNT_US:
            raise GridError(f"{ln} has b_shunt_us={self.b_shunt_us}; expected a shunt susceptance in "
                            f"[-{MAX_SHUNT_US:g}, {MAX_SHUNT_US:g}] microsiemens")

    @property
    def has_shunt(self) -> bool:
        """True when the branch has a shunt admittance (a pi model, not a series branch)."""
        return self.g_shunt_us != 0.0 or self.b_shunt_us != 0.0


@dataclass(frozen=True)
class Grid:
    """A microgrid topology.

    Attributes:
        name: identifier.
        n_buses: number of buses, numbered 1..n_buses.
        lines: the branches, in file order (their index is the line index of events).
        inverter_buses: 1-based buses holding the grid-forming inverters; inverter k (agent
            ``inverter_{k+1}``) sits at ``inverter_buses[k]``.
        load_buses: 1-based buses where the default load level of a scenario applies.
        comm_graphs: named undirected communication graphs over inverters (1-based pairs).
        default_comm_graph: the graph used when a scenario names none.
        f0_hz: nominal frequency used to turn inductances into reactances.
        description: what the grid is, where its numbers come from.
        source: the publications and data the numbers were taken from.
        v_base_v: the nominal voltage of the network (V), when it has one (``None`` for the
            paper's grid, whose voltage is set by its presets).
        bus_names: optional names of the buses (as in the source data), ``n_buses`` of them.
        presets: parameter presets that belong to this grid (name -> :class:`Preset`).
        default_preset: the preset used when none is given (``None``: the package's ``paper``).
        switchable_lines: names of the lines random scenarios may open or close (default: all).
        line_charging: use the branches' shunt admittances (line charging, transformer
            magnetising branches: the pi model); False keeps the series branches only, as if
            every ``g_shunt_us`` and ``b_shunt_us`` were 0.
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
    source: str = ""
    v_base_v: float | None = None
    bus_names: tuple[str, ...] = ()
    presets: dict[str, Preset] = field(default_factory=dict, hash=False)
    default_preset: str | None = None
    switchable_lines: tuple[str, ...] | None = None
    line_charging: bool = True

    def __post_init__(self) -> None:
        self._normalise()
        where = f"grid {self.name!r}"
        if self.n_buses < 1:
            raise GridError(f"{where}: n_buses must be >= 1, got {self.n_buses}")
        if not self.inverter_buses:
            raise GridError(f"{where}: inverter_buses is empty; a microgrid needs one inverter")
        for key in ("inverter_buses", "load_buses"):
            for b in getattr(self, key):
                if not 1 <= b <= self.n_buses:
                    raise GridError(
                        f"{where}: {key}: bus {b} is outside 1..{self.n_buses}; buses are numbered from 1"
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
        joined = set(self.inverter_buses).union(*({ln.from_bus, ln.to_bus} for ln in self.lines))
        if self.n_buses > len(joined):  # the buses in ``joined`` lie in 1..n_buses (checked above)
            first = min(set(range(1, len(joined) + 2)) - joined)
            raise GridError(
                f"{where}: n_buses={self.n_buses} but bus {first} ({self.n_buses - len(joined)} buses in all) has "
                "no line and no inverter; expected every bus 1..n_buses joined by a line or holding an inverter"
            )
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
        if not (np.isfinite(self.f0_hz) and MIN_F0_HZ <= self.f0_hz <= MAX_F0_HZ):
            raise GridError(f"{where}: f0_hz={self.f0_hz}; expected a frequency in [{MIN_F0_HZ:g}, {MAX_F0_HZ:g}] Hz")
        if self.v_base_v is not None and not (np.isfinite(self.v_base_v) and self.v_base_v > 0):
            raise GridError(f"{where}: v_base_v={self.v_base_v}; expected a positive voltage in V")
        if self.v_base_v is not None and self.v_base_v > 1e7:
            raise GridError(f"{where}: v_base_v={self.v_base_v}; expected a voltage <= 1e+07 V")
        if self.bus_names and len(self.bus_names) != self.n_buses:
            raise GridError(
                f"{where}: bus_names has {len(self.bus_names)} names, expected n_buses={self.n_buses}"
            )
        if self.default_preset is not None and self.default_preset not in self.presets:
            raise GridError(
                f"{where}: default_preset {self.default_preset!r} is not one of the grid's presets "
                f"{sorted(self.presets)}{did_you_mean(self.default_preset, self.presets)}"
            )
        for pname, preset in self.presets.items():
            preset.per_inverter(n)  # one value or one per inverter, checked now
            preset.check_loads(self.n_buses, f"{where}: presets.{pname}")
        for name in self.switchable_lines or ():
            self.line_index(name)

    def _normalise(self) -> None:
        """Check every field's type (the messages of the grid file's reader) and store it in its
        immutable canonical form: tuples of Python ints and floats, read-only mappings."""
        name = check_grid_name(self.name)
        where = f"grid {name!r}: "
        set_ = object.__setattr__
        set_(self, "n_buses", check.integer(self.n_buses, where + "n_buses", GridError, minimum=-check.MAX_COUNT))
        lines = _sequence(self.lines, where + "lines")
        for k, ln in enumerate(lines):
            if not isinstance(ln, Line):
                raise GridError(f"{where}lines[{k}]={check.show(ln)}; expected a Line")
        set_(self, "lines", lines)
        for key in ("inverter_buses", "load_buses"):
            buses = _sequence(getattr(self, key), where + key)
            set_(self, key, tuple(bus_number(b, f"{where}{key}[{k}]", self.n_buses) for k, b in enumerate(buses)))
        if not isinstance(self.comm_graphs, Mapping):
            raise GridError(f"{where}comm_graphs={check.show(self.comm_graphs)}; expected a mapping of named edge "
                            "lists like {'electrical': ((1, 2), (2, 3))}")
        graphs = {}
        for gname, edges in self.comm_graphs.items():
            loc = f"{where}comm_graphs.{gname}"
            if not isinstance(gname, str):
                raise GridError(f"{where}comm_graphs has the key {check.show(gname)}; expected graph names (strings)")
            pairs = []
            for k, e in enumerate(_sequence(edges, loc)):  # low first; the range is checked with the inverters
                pairs.append(check.edge(e, f"{loc}[{k}]", GridError))
            graphs[gname] = tuple(pairs)
        set_(self, "comm_graphs", FrozenMapping(graphs))
        for key in ("default_comm_graph", "description", "source"):
            check.string(getattr(self, key), where + key, GridError)
        set_(self, "f0_hz", check.number(self.f0_hz, where + "f0_hz", GridError))
        if self.v_base_v is not None:
            set_(self, "v_base_v", check.number(self.v_base_v, where + "v_base_v", GridError))
        set_(self, "bus_names", check.strings(self.bus_names, where + "bus_names", GridError))
        if not isinstance(self.presets, Mapping):
            raise GridError(f"{where}presets={check.show(self.presets)}; expected a mapping of named presets")
        for pname, preset in self.presets.items():
            if not (isinstance(pname, str) and isinstance(preset, Preset)):
                raise GridError(f"{where}presets.{pname}={check.show(preset)}; expected a Preset under a string name")
        set_(self, "presets", FrozenMapping(self.presets))
        if self.default_preset is not None:
            check.string(self.default_preset, where + "default_preset", GridError)
        if self.switchable_lines is not None:
            set_(self, "switchable_lines", check.strings(self.switchable_lines, where + "switchable_lines", GridError))
        if not isinstance(self.line_charging, (bool, np.bool_)):
            raise GridError(f"{where}line_charging={check.show(self.line_charging)}; expected true or false")
        set_(self, "line_charging", bool(self.line_charging))

    @property
    def n_inverters(self) -> int:
        return len(self.inverter_buses)

    @property
    def n_lines(self) -> int:
        return len(self.lines)

    @property
    def has_shunts(self) -> bool:
        """True when the network in force has shunt admittances (some branch is a pi model and
        :attr:`line_charging` is on)."""
        return self.line_charging and any(ln.has_shunt for ln in self.lines)

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(f"inverter_{k + 1}" for k in range(self.n_inverters))

    def normally_closed(self) -> np.ndarray:
        """bool (n_lines,): the line status of the grid's normal state (tie lines open)."""
        return np.array([not ln.normally_open for ln in self.lines], dtype=bool)

    @cached_property
    def _line_positions(self) -> dict[str, int]:
        return {ln.name: k for k, ln in enumerate(self.lines)}

    def line_index(self, name: str) -> int:
        """0-based index of the line called ``name`` (O(1)); a clear error if there is none."""
        k = self._line_positions.get(name) if isinstance(name, str) else None
        if k is None:
            names = [ln.name for ln in self.lines]
            shown = names if len(names) <= 40 else names[:40] + ["..."]
            raise GridError(
                f"grid {self.name!r} has no line {name!r}{did_you_mean(str(name), names)}; "
                f"lines are {shown}"
            )
        return k

    def comm_adjacency(self, graph: str) -> np.ndarray:
        """Symmetric 0/1 adjacency matrix (n_inverters, n_inverters) of a named graph."""
        if graph not in self.comm_graphs:
            raise GridError(
                f"grid {self.name!r} has no communication graph {graph!r}"
                f"{did_you_mean(graph, self.comm_graphs)}; graphs are {sorted(self.comm_graphs)}"
            )
        return adjacency_from_edges(self.n_inverters, self.comm_graphs[graph])


__all__ = [
    "GRID_FORMAT_VERSION", "GRID_NAME", "MAX_NAME_LENGTH", "FrozenMapping", "Grid", "Line", "adjacency_from_edges",
    "bus_number", "check_grid_name", "electrical_neighbours",
]

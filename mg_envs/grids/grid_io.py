"""Grid files: JSON to :class:`~mg_envs.grids.grid.Grid` and back, the shipped grids, synthetic names.

Every field is checked for its type and range; an error names the file, the field (``lines[3].r_ohm``),
the value and what was expected. The format (version 1)::

    {"format_version": 1, "name": ..., "description": ..., "source": ..., "f0_hz": 50.0,
     "v_base_v": 400.0, "n_buses": 44, "bus_names": [...],
     "inverter_buses": [...], "load_buses": [...],
     "lines": [{"name": "L1", "from_bus": 1, "to_bus": 2, "l_mh": 0.3, "r_ohm": 0.1,
                "normally_open": false, "g_shunt_us": 0.0, "b_shunt_us": 12.5}, ...],
     "switchable_lines": [...], "line_charging": true,
     "comm_graphs": {"electrical": [[1, 2], ...]}, "default_comm_graph": "electrical",
     "presets": {"nominal": {<Preset fields>}}, "default_preset": "nominal"}

Only ``name``, ``n_buses``, ``inverter_buses``, ``lines`` and ``comm_graphs`` are required.
"""

from __future__ import annotations

import json
import re
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from mg_envs import validate as check
from mg_envs.errors import GridError, PresetError, did_you_mean, reject_unknown_keys
from mg_envs.grids.grid import GRID_FORMAT_VERSION, Grid, Line, bus_number
from mg_envs.grids.presets import preset_from_dict, preset_to_dict
from mg_envs.grids.synthetic import synthetic_grid

_GRID_KEYS = {
    "format_version", "name", "description", "source", "f0_hz", "v_base_v", "n_buses", "bus_names",
    "inverter_buses", "load_buses", "lines", "switchable_lines", "comm_graphs", "default_comm_graph",
    "presets", "default_preset", "line_charging",
}
_LINE_KEYS = {"name", "from_bus", "to_bus", "l_mh", "r_ohm", "normally_open", "g_shunt_us", "b_shunt_us", "open_at"}
#: ``synthetic_<topology>_<n>`` or ``synthetic_<topology>_<n>_seed<k>``
#: Largest synthetic grid by name (each inverter adds two buses and two lines). The env holds the
#: communication graph as dense n x n matrices (adjacency and Laplacian per row, in the env and in
#: each compiled scenario), so beyond about a thousand inverters its construction grows as n^2 in
#: memory and time; this is where it still builds in gigabytes and tens of seconds
#: (benchmarks/bench_build.py, benchmarks/results_build.json).
MAX_SYNTHETIC_INVERTERS = 5000
SYNTHETIC_NAME = re.compile(r"^synthetic[_-](feeder|ring|meshed)[_-](\d+)(?:[_-]seed(\d+))?$")


def _int(value, where: str) -> int:
    return check.integer(value, where, GridError, minimum=-check.MAX_COUNT)


def _num(value, where: str) -> float:
    return check.number(value, where, GridError)


def _list(value, where: str) -> list:
    if not isinstance(value, list):
        raise GridError(f"{where}={value!r}; expected a list")
    return value


def _bool(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise GridError(f"{where}={value!r}; expected true or false")
    return value


def _str(value, where: str) -> str:
    if not isinstance(value, str):
        raise GridError(f"{where}={value!r}; expected a string")
    return value


def _line(ln, where: str) -> Line:
    if not isinstance(ln, dict):
        raise GridError(f"{where}={ln!r}; expected an object with name, from_bus, to_bus, l_mh")
    reject_unknown_keys(ln, _LINE_KEYS, where, GridError)
    for key in ("name", "from_bus", "to_bus", "l_mh"):
        if key not in ln:
            raise GridError(f"{where} is missing field {key!r}")
    # the ranges of r_ohm and l_mh are checked by Line, which names the line
    r = _num(ln.get("r_ohm", 0.0), f"{where}.r_ohm")
    l_mh = _num(ln["l_mh"], f"{where}.l_mh")
    is_open = ln.get("normally_open", False)
    if not isinstance(is_open, bool):
        raise GridError(f"{where}.normally_open={is_open!r}; expected true or false")
    try:
        return Line(
            name=_str(ln["name"], f"{where}.name"),
            from_bus=bus_number(ln["from_bus"], f"{where}.from_bus"),
            to_bus=bus_number(ln["to_bus"], f"{where}.to_bus"),
            l_mh=l_mh, r_ohm=r, normally_open=is_open,
            g_shunt_us=_num(ln.get("g_shunt_us", 0.0), f"{where}.g_shunt_us"),
            b_shunt_us=_num(ln.get("b_shunt_us", 0.0), f"{where}.b_shunt_us"),
            open_at=_str(ln.get("open_at", "both"), f"{where}.open_at"),
        )
    except GridError as exc:
        msg = str(exc)
        raise GridError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def _graphs(data, where: str) -> dict[str, tuple[tuple[int, int], ...]]:
    if not isinstance(data, dict) or not data:
        raise GridError(f"{where}={data!r}; expected an object of named edge lists like "
                        '{"electrical": [[1, 2], [2, 3]]}')
    out = {}
    for name, edges in data.items():
        loc = f"{where}.{name}"
        pairs = []
        for k, e in enumerate(_list(edges, loc)):
            if not (isinstance(e, list) and len(e) == 2):
                raise GridError(f"{loc}[{k}]={e!r}; expected an [inverter, inverter] pair")
            pairs.append((_int(e[0], f"{loc}[{k}][0]"), _int(e[1], f"{loc}[{k}][1]")))
        out[str(name)] = tuple(pairs)
    return out


def grid_from_dict(data: dict[str, Any], source: str = "<dict>") -> Grid:
    """Build a :class:`Grid` from the JSON structure of a grid file, with named errors."""
    if not isinstance(data, dict):
        raise GridError(f"{source}: a grid file holds a JSON object, got {type(data).__name__}")
    try:
        return _grid_from_dict(data, source)
    except GridError as exc:
        msg = str(exc)
        raise GridError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    except PresetError as exc:
        raise GridError(f"{source}: {exc}") from None


def _grid_from_dict(data: dict[str, Any], source: str) -> Grid:
    reject_unknown_keys(data, _GRID_KEYS, source, GridError)
    version = data.get("format_version", GRID_FORMAT_VERSION)
    if version != GRID_FORMAT_VERSION:
        raise GridError(f"format_version {version!r} is not supported; expected {GRID_FORMAT_VERSION}")
    for key in ("name", "n_buses", "inverter_buses", "lines", "comm_graphs"):
        if key not in data:
            raise GridError(f"missing required field {key!r}")
    lines = [_line(ln, f"lines[{k}]") for k, ln in enumerate(_list(data["lines"], "lines"))]
    graphs = _graphs(data["comm_graphs"], "comm_graphs")
    presets = {}
    raw_presets = data.get("presets", {})
    if not isinstance(raw_presets, dict):
        raise GridError(f"presets={raw_presets!r}; expected an object of named presets")
    for pname, pdata in raw_presets.items():
        presets[str(pname)] = preset_from_dict(pdata, name=str(pname), where=f"presets.{pname}")
    switchable = data.get("switchable_lines")
    v_base = data.get("v_base_v")
    n_buses = _int(data["n_buses"], "n_buses")
    return Grid(
        name=_str(data["name"], "name"),
        n_buses=n_buses,
        lines=tuple(lines),
        inverter_buses=tuple(bus_number(b, f"inverter_buses[{k}]", n_buses)
                             for k, b in enumerate(_list(data["inverter_buses"], "inverter_buses"))),
        load_buses=tuple(bus_number(b, f"load_buses[{k}]", n_buses)
                         for k, b in enumerate(_list(data.get("load_buses", []), "load_buses"))),
        comm_graphs=graphs,
        default_comm_graph=_str(data.get("default_comm_graph", next(iter(graphs))), "default_comm_graph"),
        f0_hz=_num(data.get("f0_hz", 60.0), "f0_hz"),
        description=_str(data.get("description", ""), "description"),
        source=_str(data.get("source", ""), "source"),
        v_base_v=None if v_base is None else _num(v_base, "v_base_v"),
        bus_names=tuple(_str(s, f"bus_names[{k}]") for k, s in enumerate(_list(data.get("bus_names", []), "bus_names"))),
        presets=presets,
        default_preset=None if data.get("default_preset") is None else _str(data["default_preset"], "default_preset"),
        switchable_lines=None if switchable is None else tuple(
            _str(s, f"switchable_lines[{k}]") for k, s in enumerate(_list(switchable, "switchable_lines"))),
        line_charging=_bool(data.get("line_charging", True), "line_charging"),
    )


def grid_to_dict(grid: Grid) -> dict[str, Any]:
    """The JSON structure of ``grid`` (``grid_from_dict(grid_to_dict(g)) == g``)."""
    out: dict[str, Any] = {"format_version": GRID_FORMAT_VERSION, "name": grid.name}
    if grid.description:
        out["description"] = grid.description
    if grid.source:
        out["source"] = grid.source
    out["f0_hz"] = grid.f0_hz
    if grid.v_base_v is not None:
        out["v_base_v"] = grid.v_base_v
    out["n_buses"] = grid.n_buses
    if grid.bus_names:
        out["bus_names"] = list(grid.bus_names)
    out["inverter_buses"] = list(grid.inverter_buses)
    out["load_buses"] = list(grid.load_buses)
    lines = []
    for ln in grid.lines:
        d = {"name": ln.name, "from_bus": ln.from_bus, "to_bus": ln.to_bus, "l_mh": ln.l_mh, "r_ohm": ln.r_ohm}
        if ln.normally_open:
            d["normally_open"] = True
        for key in ("g_shunt_us", "b_shunt_us"):
            if getattr(ln, key) != 0.0:
                d[key] = getattr(ln, key)
        if ln.open_at != "both":
            d["open_at"] = ln.open_at
        lines.append(d)
    out["lines"] = lines
    if grid.switchable_lines is not None:
        out["switchable_lines"] = list(grid.switchable_lines)
    if not grid.line_charging:
        out["line_charging"] = False
    out["comm_graphs"] = {g: [list(e) for e in edges] for g, edges in grid.comm_graphs.items()}
    out["default_comm_graph"] = grid.default_comm_graph
    if grid.presets:
        out["presets"] = {k: preset_to_dict(p) for k, p in grid.presets.items()}
    if grid.default_preset is not None:
        out["default_preset"] = grid.default_preset
    return out


def _grid_dir():
    return resources.files("mg_envs") / "data" / "grids"


def shipped_grids() -> list[str]:
    """Names of the grids shipped with the package as files."""
    return sorted(p.name[:-5] for p in _grid_dir().iterdir() if p.name.endswith(".json"))


@lru_cache(maxsize=32)
def _load_shipped(name: str) -> Grid:
    path = _grid_dir() / f"{name}.json"
    return grid_from_dict(json.loads(path.read_text()), source=f"grid file {name}.json")


@lru_cache(maxsize=16)
def _synthetic(topology: str, n: int, seed: int) -> Grid:
    try:
        return synthetic_grid(n, topology, seed)
    except ValueError as exc:
        raise GridError(f"synthetic grid {topology} {n} seed {seed}: {exc}") from None


def load_grid(grid: "str | Path | Grid | dict | None" = None) -> Grid:
    """Return a :class:`Grid` from a shipped name, a synthetic name, a JSON path, a dict or a Grid.

    ``None`` gives the paper's 14-bus grid. ``"synthetic_feeder_100"`` (``_ring_``,
    ``_meshed_``; optional ``_seed<k>``, default seed 0) builds a synthetic grid.
    """
    if grid is None:
        return _load_shipped("ieee14_paper")
    if isinstance(grid, Grid):
        return grid
    if isinstance(grid, dict):
        return grid_from_dict(grid)
    if not isinstance(grid, (str, Path)):
        raise GridError(f"grid={grid!r}; expected a shipped or synthetic grid name, a path to a grid JSON file, "
                        "a dict or a Grid")
    text = str(grid)
    if text in shipped_grids():
        return _load_shipped(text)
    match = SYNTHETIC_NAME.match(text)
    if match:
        topology, n, seed = match.group(1), int(match.group(2)), int(match.group(3) or 0)
        if n > MAX_SYNTHETIC_INVERTERS:
            raise GridError(f"grid {text!r} asks for {n} inverters; synthetic grids by name have at most "
                            f"{MAX_SYNTHETIC_INVERTERS} (beyond it the env's dense communication-graph matrices "
                            "take gigabytes: build a larger one with mg_envs.grids.synthetic.synthetic_grid at your own cost)")
        return _synthetic(topology, n, seed)
    path = Path(text)
    if path.suffix == ".json" or path.exists():
        return grid_from_dict(check.read_json(path, "grid file", GridError), source=f"grid file {path}")
    raise GridError(
        f"unknown grid {text!r}{did_you_mean(text, shipped_grids())}; shipped grids are "
        f"{shipped_grids()}, synthetic grids are named like 'synthetic_feeder_100' "
        "(feeder, ring or meshed; optional '_seed<k>'), or pass a path to a grid JSON file"
    )


__all__ = ["MAX_SYNTHETIC_INVERTERS", "SYNTHETIC_NAME", "grid_from_dict", "grid_to_dict", "load_grid", "shipped_grids"]

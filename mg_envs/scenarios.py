"""Scenarios as data: frozen dataclasses loaded from JSON files, validated, compiled to arrays.

A scenario says what the grid looks like at t = 0 (loads, open lines, communication graph,
initial voltages) and which timed events follow. The shipped files live in
``mg_envs/data/scenarios/``; copy one, edit it and pass its path as ``scenario=``.

Load levels are written as ``"base"``, ``"step"`` or ``"off"`` (the preset's base or step load,
or nothing), as ``{"scale": x}`` (x times the base load) or as ``{"p_w": P, "q_var": Q}``. On a
grid whose preset holds per-bus loads (the benchmark grids) ``base``, ``step`` and ``scale``
resolve bus by bus.

A scenario may name the grid it is written for (``"grid": "ieee33"``); it is then an error to
run it on another grid. Scenarios of a shipped grid live in ``mg_envs/data/scenarios/<grid>/``
and are found by their short name when the grid is given (``load_scenario("load_step",
grid)``, ``parallel_env(grid="ieee33", scenario="load_step")``) or by ``"<grid>/<name>"``;
the files directly in ``mg_envs/data/scenarios/`` are the paper grid's and the grid-generic
ones (the random splits, identification). Fault scenarios sit in a ``faults/`` subfolder of
either and are named ``faults/<name>`` (``faults/trip``); every shipped grid has ``load_step``,
``line_switch``, ``comm_change``, the random splits and the fault scenarios (the other grids'
fault files are written by :mod:`mg_envs.fault_scenarios`).

Names are never paths: a name is looked up among the files the package ships (a grid's name
only picks a shipped grid's folder, any other grid gets the generic scenarios), and a string
is read as a file only when it ends with ``.json`` or names an existing file and is no
shipped name. Your own scenario is a file: copy a shipped one, edit it and pass its path.

Events take effect at the start of the control interval that begins at their time; a time off
the control grid is an error (never silently rounded).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any


from mg_envs import validate as check
from mg_envs.errors import ScenarioError, did_you_mean, reject_unknown_keys
from mg_envs.faults import FAULT_EVENT_KINDS, FaultSpec, fault_event_fields, faults_from_dict

SCENARIO_FORMAT_VERSION = 1
EVENT_KINDS = ("load", "line", "comm")
LEVEL_WORDS = ("base", "step", "off")
VOLTAGE_KINDS = ("flat", "uniform")


@dataclass(frozen=True)
class LoadLevel:
    """A load level: a preset word (``base``/``step``/``off``), a scale of base, or explicit P, Q."""

    word: str | None = None
    scale: float | None = None
    p_w: float | None = None
    q_var: float | None = None

    def resolve(self, preset, bus: int = 1) -> tuple[float, float]:
        """(P in W, Q in var) of this level at 1-based ``bus`` on ``preset``.

        ``bus`` matters only for presets with per-bus loads (:attr:`Preset.per_bus_loads`).
        """
        if self.word in ("base", "step"):
            return preset.load(self.word, bus)
        if self.word == "off":
            return 0.0, 0.0
        if self.scale is not None:
            p, q = preset.load("base", bus)
            return self.scale * p, self.scale * q
        return float(self.p_w), float(self.q_var)

    def to_json(self):
        if self.word is not None:
            return self.word
        if self.scale is not None:
            return {"scale": self.scale}
        return {"p_w": self.p_w, "q_var": self.q_var}


@dataclass(frozen=True)
class Event:
    """A timed change. ``kind`` is ``load`` (buses, level), ``line`` (lines, closed), ``comm``
    (graph), or a fault (:mod:`mg_envs.faults`): ``link`` (edges, closed: restored or lost),
    ``trip`` or ``reconnect`` (inverters, 1-based)."""

    t_s: float
    kind: str
    buses: tuple[int, ...] = ()
    level: LoadLevel | None = None
    lines: tuple[str, ...] = ()
    closed: bool | None = None
    graph: str | None = None
    edges: tuple[tuple[int, int], ...] | None = None
    inverters: tuple[int, ...] = ()

    @property
    def label(self) -> str:
        if self.kind == "link":
            return f"links {[list(e) for e in self.edges]} {'restored' if self.closed else 'lost'}"
        if self.kind in ("trip", "reconnect"):
            return f"inverters {list(self.inverters)} {'tripped' if self.kind == 'trip' else 'reconnected'}"
        if self.kind == "load":
            return f"load {self.level.to_json()} at buses {list(self.buses)}"
        if self.kind == "line":
            return f"lines {list(self.lines)} {'closed' if self.closed else 'opened'}"
        return f"communication graph -> {self.graph or 'custom'}"


@dataclass(frozen=True)
class Excitation:
    """Identification excitation: u_i piecewise constant, redrawn in [low_v, high_v] every hold_s."""

    hold_s: float = 1.7
    low_v: float = -1.0
    high_v: float = 1.0
    n_windows: int = 20
    validation_fraction: float = 0.25


@dataclass(frozen=True)
class RandomSpec:
    """The randomized training distribution; one concrete scenario is drawn at every reset."""

    split: str = "train"
    salt: int = 0
    load_scale: tuple[float, float] = (0.5, 1.5)
    load_off_prob: float = 0.2
    n_events: tuple[int, int] = (1, 3)
    event_kinds: dict[str, float] = field(default_factory=lambda: {"load": 0.5, "line": 0.3, "comm": 0.2}, hash=False)
    event_time_s: tuple[float, float] = (1.0, 8.0)
    step_scale: tuple[float, float] = (0.5, 1.5)
    max_open_lines: int = 2
    comm_extra_edges: tuple[int, int] = (0, 3)
    random_graph_prob: float = 0.5
    load_event_buses: tuple[int, int] = (1, 3)
    load_event_off_prob: float = 0.2


@dataclass(frozen=True)
class Scenario:
    """One scenario. Times in s; buses are 1-based; lines by name (``"B4"``)."""

    name: str
    duration_s: float = 10.0
    control_period_s: float = 0.1
    description: str = ""
    paper_section: str = ""
    grid: str | None = None
    default_load: LoadLevel = LoadLevel("base")
    bus_loads: tuple[tuple[int, LoadLevel], ...] = ()
    open_lines: tuple[str, ...] = ()
    comm_graph: str | None = None
    initial_voltage: str = "flat"
    initial_voltage_frac: tuple[float, float] = (1.0, 1.0)
    failure_band_frac: tuple[float, float] | None = (0.5, 1.5)
    events: tuple[Event, ...] = ()
    excitation: Excitation | None = None
    random: RandomSpec | None = None
    controller: dict[str, Any] = field(default_factory=dict, hash=False)
    faults: FaultSpec | None = None

    def __post_init__(self) -> None:
        where = f"scenario {self.name!r}"
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ScenarioError(f"{where}: duration_s={self.duration_s!r}; expected a positive number of seconds")
        if not (math.isfinite(self.control_period_s) and 0 < self.control_period_s <= self.duration_s):
            raise ScenarioError(
                f"{where}: control_period_s={self.control_period_s!r}; expected 0 < control_period_s <= duration_s"
            )
        if self.duration_s / self.control_period_s > check.MAX_STEPS:
            raise ScenarioError(
                f"{where}: duration_s={self.duration_s!r} is {self.duration_s / self.control_period_s:.3g} control "
                f"periods of {self.control_period_s!r} s; expected at most {check.MAX_STEPS} control steps"
            )
        if not _on_grid(self.duration_s, self.control_period_s):
            raise ScenarioError(
                f"{where}: duration_s={self.duration_s} is not a multiple of control_period_s="
                f"{self.control_period_s}; make it one (e.g. {self.n_steps * self.control_period_s:g})"
            )
        if self.initial_voltage not in VOLTAGE_KINDS:
            raise ScenarioError(
                f"{where}: initial.voltage.kind={self.initial_voltage!r}{did_you_mean(self.initial_voltage, VOLTAGE_KINDS)}; "
                f"expected one of {VOLTAGE_KINDS}"
            )
        lo, hi = self.initial_voltage_frac
        if not (0 <= lo <= hi):
            raise ScenarioError(f"{where}: initial voltage range {lo}..{hi} x V_ref; expected 0 <= low <= high")
        for k, ev in enumerate(self.events):
            loc = f"{where}: events[{k}]"
            if not (math.isfinite(ev.t_s) and 0 <= ev.t_s < self.duration_s):
                raise ScenarioError(f"{loc}.t_s={ev.t_s!r}; expected 0 <= t_s < duration_s={self.duration_s}")
            if not _on_grid(ev.t_s, self.control_period_s):
                raise ScenarioError(
                    f"{loc}.t_s={ev.t_s!r} is not on the control grid (a multiple of control_period_s="
                    f"{self.control_period_s}); events take effect at the start of a control interval, so "
                    f"move it to {round(ev.t_s / self.control_period_s) * self.control_period_s:g}"
                )

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.control_period_s))

    def event_step(self, event: Event) -> int:
        return int(round(event.t_s / self.control_period_s))


def _on_grid(t: float, dt: float) -> bool:
    k = t / dt
    return abs(k - round(k)) < 1e-9 * max(1.0, abs(k))


# ---------------------------------------------------------------- parsing from JSON structures
_TOP_KEYS = {
    "format_version", "name", "description", "paper_section", "grid", "duration_s", "control_period_s",
    "initial", "events", "excitation", "random", "controller", "faults",
}
_INITIAL_KEYS = {"loads", "open_lines", "comm_graph", "voltage", "failure_band_frac"}
E = ScenarioError
LEVEL_HINT = '\'base\', \'step\', \'off\', {"scale": x} or {"p_w": P, "q_var": Q}'


def _level(value, where: str) -> LoadLevel:
    if isinstance(value, str):
        if value not in LEVEL_WORDS:
            raise ScenarioError(
                f"{where}={value!r}{did_you_mean(value, LEVEL_WORDS)}; expected one of {LEVEL_WORDS}, "
                f'{{"scale": x}} or {{"p_w": P, "q_var": Q}}'
            )
        return LoadLevel(word=value)
    if isinstance(value, dict):
        if "scale" in value:
            reject_unknown_keys(value, {"scale"}, where, ScenarioError)
            return LoadLevel(scale=check.number(value["scale"], f"{where}.scale", E, minimum=0.0,
                                                maximum=check.MAX_SCALE, unit="x base load"))
        reject_unknown_keys(value, {"p_w", "q_var"}, where, ScenarioError)
        if "p_w" not in value:
            raise ScenarioError(f"{where}: missing 'p_w' (active load in W)")
        return LoadLevel(
            p_w=check.number(value["p_w"], f"{where}.p_w", E, minimum=0.0, maximum=check.MAX_POWER_W, unit="W"),
            q_var=check.number(value.get("q_var", 0.0), f"{where}.q_var", E, minimum=-check.MAX_POWER_W,
                               maximum=check.MAX_POWER_W, unit="var"),
        )
    raise ScenarioError(f"{where}={value!r}; expected {LEVEL_HINT}")


def _event(data, where: str) -> Event:
    data = check.mapping(data, where, E, '{"t_s": 5.0, "kind": "load", "buses": [3], "level": "step"}')
    kind = data.get("kind")
    kinds = EVENT_KINDS + FAULT_EVENT_KINDS
    if not isinstance(kind, str) or kind not in kinds:
        raise ScenarioError(
            f"{where}.kind={kind!r}{did_you_mean(str(kind), kinds)}; expected one of {EVENT_KINDS} "
            f"or a fault kind {FAULT_EVENT_KINDS}"
        )
    if "t_s" not in data:
        raise ScenarioError(f"{where}: missing 't_s' (event time in seconds)")
    t = check.number(data["t_s"], f"{where}.t_s", E, minimum=0.0, unit="s")
    if kind in FAULT_EVENT_KINDS:
        return Event(t, kind, **fault_event_fields(data, kind, where))
    if kind == "load":
        reject_unknown_keys(data, {"t_s", "kind", "buses", "level"}, where, ScenarioError)
        buses = check.sequence(data.get("buses"), f"{where}.buses", E, "[3, 5] (bus numbers)", non_empty=True)
        buses = tuple(check.integer(b, f"{where}.buses[{k}]", E) for k, b in enumerate(buses))
        return Event(t, kind, buses=buses, level=_level(data.get("level"), f"{where}.level"))
    if kind == "line":
        reject_unknown_keys(data, {"t_s", "kind", "lines", "status"}, where, ScenarioError)
        lines = check.strings(data.get("lines"), f"{where}.lines", E, "['B4'] (line names)", non_empty=True)
        status = check.string(data.get("status"), f"{where}.status", E, choices=("open", "closed"))
        return Event(t, kind, lines=lines, closed=status == "closed")
    reject_unknown_keys(data, {"t_s", "kind", "graph", "edges"}, where, ScenarioError)
    if data.get("graph") is None and data.get("edges") is None:
        raise ScenarioError(f"{where}: a comm event needs 'graph' (a name of the grid's graphs) or 'edges'")
    graph = None if data.get("graph") is None else check.string(data["graph"], f"{where}.graph", E)
    edges = None
    if "edges" in data:
        raw = check.sequence(data["edges"], f"{where}.edges", E, "[[1, 2], [2, 3]] (inverter pairs)")
        edges = tuple(check.edge(e, f"{where}.edges[{k}]", E) for k, e in enumerate(raw))
    return Event(t, kind, graph=graph, edges=edges)


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    """Build a :class:`Scenario` from the JSON structure of a scenario file, with named errors.

    Every field is checked for its type and range before anything is built: the error names the
    file and the field (``events[2].buses``), the value and what was expected.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario holds a JSON object, got {type(data).__name__}")
    try:
        return _scenario_from_dict(data, source)
    except ScenarioError as exc:
        msg = str(exc)
        raise ScenarioError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def _scenario_from_dict(data: dict[str, Any], source: str) -> Scenario:
    reject_unknown_keys(data, _TOP_KEYS, source, ScenarioError)
    version = data.get("format_version", SCENARIO_FORMAT_VERSION)
    if isinstance(version, bool) or version != SCENARIO_FORMAT_VERSION:
        raise ScenarioError(f"format_version={version!r}; expected {SCENARIO_FORMAT_VERSION}")
    if "name" not in data:
        raise ScenarioError("missing required field 'name'")
    name = check.string(data["name"], "name", E)
    duration = check.number(data.get("duration_s", 10.0), "duration_s", E)
    period = check.number(data.get("control_period_s", 0.1), "control_period_s", E)
    initial = check.mapping(data.get("initial", {}), "initial", E, '{"loads": {"default": "base"}}')
    reject_unknown_keys(initial, _INITIAL_KEYS, "initial", ScenarioError)
    loads = check.mapping(initial.get("loads", {}), "initial.loads", E, '{"default": "base", "buses": {"3": "off"}}')
    reject_unknown_keys(loads, {"default", "buses"}, "initial.loads", ScenarioError)
    default = _level(loads.get("default", "base"), "initial.loads.default")
    bus_loads = []
    for bus, level in check.mapping(loads.get("buses", {}), "initial.loads.buses", E, '{"3": "off", "5": "step"}').items():
        try:
            b = int(bus)
        except ValueError:
            raise ScenarioError(f"initial.loads.buses key {bus!r}; expected a bus number") from None
        bus_loads.append((b, _level(level, f"initial.loads.buses[{bus}]")))
    open_lines = check.strings(initial.get("open_lines", []), "initial.open_lines", E, "['B4'] (line names)")
    comm_graph = initial.get("comm_graph")
    if comm_graph is not None:
        comm_graph = check.string(comm_graph, "initial.comm_graph", E)
    voltage = check.mapping(initial.get("voltage", {"kind": "flat"}), "initial.voltage", E, '{"kind": "flat"}')
    reject_unknown_keys(voltage, {"kind", "low_frac", "high_frac"}, "initial.voltage", ScenarioError)
    vkind = check.string(voltage.get("kind", "flat"), "initial.voltage.kind", E, choices=VOLTAGE_KINDS)
    vfrac = (1.0, 1.0)
    if vkind == "uniform":
        vfrac = tuple(check.number(voltage.get(key, default_frac), f"initial.voltage.{key}", E, minimum=0.0,
                                   maximum=check.MAX_VOLTAGE_FRAC, unit="x V_ref")
                      for key, default_frac in (("low_frac", 0.0), ("high_frac", 1.0)))
    band = initial.get("failure_band_frac", [0.5, 1.5])
    band = None if band is None else check.pair(band, "initial.failure_band_frac", E)
    events = tuple(_event(e, f"events[{k}]") for k, e in enumerate(
        check.sequence(data.get("events", []), "events", E, '[{"t_s": 5.0, "kind": "load", ...}]')))
    excitation = None
    if data.get("excitation") is not None:
        excitation = _excitation(data["excitation"], "excitation")
    random = None
    if data.get("random") is not None:
        random = _random_spec(data["random"], "random", duration)
    grid = data.get("grid")
    if grid is not None:
        grid = check.string(grid, "grid", E)
    faults = None
    if data.get("faults") is not None:
        faults = faults_from_dict(data["faults"], "faults", duration)
        if faults.random is not None and random is None:
            raise ScenarioError("faults.random: random faults are drawn at every reset with the scenario's "
                                "'random' block; add one (e.g. that of random_train)")
    controller = _controller(data.get("controller", {}), "controller")
    return Scenario(
        name=name,
        duration_s=duration,
        control_period_s=period,
        description=check.string(data.get("description", ""), "description", E),
        paper_section=check.string(data.get("paper_section", ""), "paper_section", E),
        grid=grid,
        default_load=default,
        bus_loads=tuple(bus_loads),
        open_lines=open_lines,
        comm_graph=comm_graph,
        initial_voltage=vkind,
        initial_voltage_frac=vfrac,
        failure_band_frac=band,
        events=events,
        excitation=excitation,
        random=random,
        controller=dict(controller),
        faults=faults,
    )


#: The settings a scenario may give its model-predictive controllers (Koopman-DMPC, central MPC, NMPC).
CONTROLLER_KEYS = ("horizon", "q_weight", "r_weight", "s_weight", "v_min_v", "v_max_v")
#: Longest prediction horizon a scenario may ask for (control steps; the QP grows with it).
MAX_HORIZON = 1000


def _controller(data, where: str) -> dict[str, Any]:
    block = check.mapping(data, where, E, '{"horizon": 10, "q_weight": 1.0, "v_min_v": 170.0}')
    reject_unknown_keys(block, CONTROLLER_KEYS, where, ScenarioError)
    out: dict[str, Any] = {}
    if "horizon" in block:
        out["horizon"] = check.integer(block["horizon"], f"{where}.horizon", E, minimum=1, maximum=MAX_HORIZON)
    for key in ("q_weight", "r_weight", "s_weight"):
        if key in block:
            out[key] = check.number(block[key], f"{where}.{key}", E, minimum=0.0, maximum=1e12)
    for key in ("v_min_v", "v_max_v"):
        if key in block:
            out[key] = check.number(block[key], f"{where}.{key}", E, positive=True, maximum=1e7, unit="V")
    if out.get("v_min_v", 0.0) > out.get("v_max_v", math.inf):
        raise ScenarioError(f"{where}: v_min_v={out['v_min_v']} > v_max_v={out['v_max_v']}; expected v_min_v <= v_max_v")
    return out


def _excitation(data, where: str) -> Excitation:
    ex = check.mapping(data, where, E, '{"hold_s": 1.7, "low_v": -1.0, "high_v": 1.0}')
    reject_unknown_keys(ex, {"hold_s", "low_v", "high_v", "n_windows", "validation_fraction"}, where, ScenarioError)
    excitation = Excitation(
        hold_s=check.number(ex.get("hold_s", 1.7), f"{where}.hold_s", E, positive=True, unit="s"),
        low_v=check.number(ex.get("low_v", -1.0), f"{where}.low_v", E, unit="V"),
        high_v=check.number(ex.get("high_v", 1.0), f"{where}.high_v", E, unit="V"),
        n_windows=check.integer(ex.get("n_windows", 20), f"{where}.n_windows", E, minimum=1,
                                maximum=check.MAX_WINDOWS),
        validation_fraction=check.number(ex.get("validation_fraction", 0.25), f"{where}.validation_fraction", E,
                                         minimum=0.0, maximum=0.9),
    )
    if excitation.low_v > excitation.high_v:
        raise ScenarioError(f"{where} low_v={excitation.low_v} > high_v={excitation.high_v}; expected low_v <= high_v")
    return excitation


def _random_spec(data, where: str, duration_s: float) -> RandomSpec:
    allowed = {"split", "salt", "load_scale", "load_off_prob", "n_events", "event_kinds",
               "event_time_s", "step_scale", "max_open_lines", "comm_extra_edges", "random_graph_prob",
               "load_event_buses", "load_event_off_prob"}
    data = check.mapping(data, where, E, '{"split": "train", "load_scale": [0.5, 1.5]}')
    reject_unknown_keys(data, allowed, where, ScenarioError)
    kinds = check.mapping(data.get("event_kinds", {"load": 0.5, "line": 0.3, "comm": 0.2}), f"{where}.event_kinds",
                          E, '{"load": 0.5, "line": 0.3, "comm": 0.2}')
    for k, w in kinds.items():
        if k not in EVENT_KINDS:
            raise ScenarioError(f"{where}.event_kinds: unknown kind {k!r}{did_you_mean(k, EVENT_KINDS)}; "
                                f"expected some of {EVENT_KINDS}")
        kinds[k] = check.number(w, f"{where}.event_kinds.{k}", E, minimum=0.0, maximum=1e12)
    if sum(kinds.values()) <= 0:
        raise ScenarioError(f"{where}.event_kinds={kinds}; expected at least one positive weight")
    probs = {key: check.probability(data.get(key, default), f"{where}.{key}", E)
             for key, default in (("load_off_prob", 0.2), ("random_graph_prob", 0.5), ("load_event_off_prob", 0.2))}
    scale = {"minimum": 0.0, "maximum": check.MAX_SCALE}
    return RandomSpec(
        split=check.string(data.get("split", "train"), f"{where}.split", E),
        salt=check.integer(data.get("salt", 0), f"{where}.salt", E, maximum=2**63 - 1),
        load_scale=check.pair(data.get("load_scale", [0.5, 1.5]), f"{where}.load_scale", E, **scale),
        load_off_prob=probs["load_off_prob"],
        n_events=check.pair(data.get("n_events", [1, 3]), f"{where}.n_events", E, whole=True,
                            maximum=check.MAX_EVENTS),
        event_kinds=kinds,
        event_time_s=check.pair(data.get("event_time_s", [1.0, 8.0]), f"{where}.event_time_s", E,
                                minimum=0.0, maximum=duration_s),
        step_scale=check.pair(data.get("step_scale", [0.5, 1.5]), f"{where}.step_scale", E, **scale),
        max_open_lines=check.integer(data.get("max_open_lines", 2), f"{where}.max_open_lines", E),
        comm_extra_edges=check.pair(data.get("comm_extra_edges", [0, 3]), f"{where}.comm_extra_edges", E, whole=True),
        random_graph_prob=probs["random_graph_prob"],
        load_event_buses=check.pair(data.get("load_event_buses", [1, 3]), f"{where}.load_event_buses", E,
                                    whole=True, minimum=1),
        load_event_off_prob=probs["load_event_off_prob"],
    )


# ---------------------------------------------------------------- shipped files
#: Aliases: ``random`` is the training split.
ALIASES = {"random": "random_train"}
#: The subfolder of fault scenarios (at the top and in each grid's folder): names ``faults/<stem>``.
FAULTS = "faults"


def _scenario_dir():
    return resources.files("mg_envs") / "data" / "scenarios"


def _json_files(folder, prefix: str = "") -> dict[str, Any]:
    """``{prefix + stem: file}`` of the ``*.json`` files in ``folder`` and, as ``faults/<stem>``,
    in its ``faults`` subfolder."""
    out = {}
    for sub, pre in ((folder, prefix), (folder / FAULTS, f"{prefix}{FAULTS}/")):
        if sub.is_dir():
            out.update({pre + f.name[:-5]: f for f in sub.iterdir() if f.is_file() and f.name.endswith(".json")})
    return out


@lru_cache(maxsize=1)
def _catalog() -> dict[str | None, dict[str, Any]]:
    """Every shipped scenario file by key: ``None`` for the files at the top (the paper grid's and
    the grid-generic ones), a shipped grid's name for its own folder. Built once from the package's
    own folder; a lookup is a dict lookup on these keys, so no name ever becomes a path."""
    from mg_envs.grids.grid_io import shipped_grids

    root = _scenario_dir()
    catalog: dict[str | None, dict[str, Any]] = {None: _json_files(root)}
    for grid in shipped_grids():
        catalog[grid] = _json_files(root / grid) if (root / grid).is_dir() else {}
    return catalog


@lru_cache(maxsize=256)
def _written_for(name: str) -> str | None:
    """The ``grid`` field of a top-level shipped scenario file (None: grid-generic)."""
    return json.loads(_catalog()[None][name].read_text()).get("grid")


def _grid_key(grid) -> str | None:
    """The catalog key of ``grid`` (a Grid or a name): its name when that is a shipped grid's, else None.

    A name is only ever compared with the shipped grids' names, never used as a folder.
    """
    if grid is None:
        return None
    name = getattr(grid, "name", grid)
    return name if isinstance(name, str) and name in _catalog() else None


def _grid_label(grid) -> str | None:
    if grid is None:
        return None
    name = getattr(grid, "name", grid)
    return name if isinstance(name, str) else repr(name)


def _runs_on(name: str, grid) -> bool:
    """Whether the top-level file ``name`` runs on ``grid``: generic, or written for it (the paper
    grid when ``grid`` is None)."""
    written = _written_for(name)
    if written is None:
        return True
    label = _grid_label(grid)
    return written == (label if label is not None else "ieee14_paper")


def shipped_scenarios(grid=None) -> list[str]:
    """Names of the shipped scenarios, fault scenarios (``faults/...``) included: without ``grid``
    the files at the top of the scenario folder (the paper grid's and the grid-generic ones); with
    a grid (or its name) those that run on it: a shipped grid's own and the generic ones, for
    any other grid the generic ones."""
    top = _catalog()[None]
    if grid is None:
        return sorted(top)
    key = _grid_key(grid)
    own = set(_catalog()[key]) if key is not None else set()
    return sorted(own | {s for s in top if _runs_on(s, grid)})


def _available(grid) -> list[str]:
    return shipped_scenarios(grid) + list(ALIASES)


def scenario_path(name: str, grid=None) -> Path:
    """Path of a shipped scenario file (to copy and edit): ``name``, ``"<grid>/<name>"`` (a shipped
    grid's own file), or the grid's own file of that name when ``grid`` (a Grid or its name) is given.

    Names are keys of the package's own scenario folder, never paths: an unknown one is a
    :class:`ScenarioError` listing what the grid has.
    """
    if not isinstance(name, str):
        raise ScenarioError(f"scenario name {name!r}; expected a string such as 'load_step'")
    name = ALIASES.get(name, name)
    catalog = _catalog()
    head, _, rest = name.partition("/")
    if rest and head in catalog:  # "<grid>/<name>": the shipped grid's scenario of that name
        return scenario_path(rest, head)
    key = _grid_key(grid)
    if key is not None and name in catalog[key]:
        return Path(str(catalog[key][name]))
    label = _grid_label(grid)
    where = "" if grid is None else f" (on grid {label!r})"
    if name in catalog[None]:
        if _runs_on(name, grid):
            return Path(str(catalog[None][name]))
        raise ScenarioError(
            f"scenario {name!r} is written for grid {_written_for(name)!r}; grid {label!r} has no "
            f"scenario of that name; its scenarios are {_available(grid)}"
        )
    shown = name if len(name) <= 80 else name[:77] + "..."
    raise ScenarioError(
        f"unknown scenario {shown!r}{did_you_mean(name, _available(grid))}; shipped scenarios are "
        f"{_available(grid)}{where}, or pass a path to a JSON file"
    )


def _is_file(text: str) -> bool:
    """Whether ``text`` names an existing file (False for names the OS refuses, e.g. too long)."""
    try:
        return Path(text).is_file()
    except (OSError, ValueError):
        return False


def is_file_argument(scenario: "str | Path", grid=None) -> bool:
    """Whether :func:`load_scenario` reads ``scenario`` as a file: a :class:`~pathlib.Path`, or a
    string that is no shipped name (on ``grid``) and ends with ``.json`` or names an existing file."""
    if isinstance(scenario, Path):
        return True
    text = str(scenario)
    if ALIASES.get(text, text) in _available(grid):
        return False
    return text.endswith(".json") or _is_file(text)


def load_scenario(scenario: "str | Path | Scenario | dict", grid=None) -> Scenario:
    """A :class:`Scenario` from a shipped name, a JSON file path, a dict, or as given.

    A string is a shipped name unless it ends with ``.json`` or names an existing file (a
    :class:`~pathlib.Path` is always a file). With ``grid`` (a Grid or its name) a short name
    finds the grid's own scenario first (see the module docstring).
    """
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return scenario_from_dict(scenario)
    if not isinstance(scenario, (str, Path)):
        raise ScenarioError(f"scenario={scenario!r}; expected a shipped scenario name, a path to a JSON file, "
                            "a dict or a Scenario")
    text = str(scenario)
    if is_file_argument(scenario, grid):
        path = Path(text)
        try:
            data = check.read_json(path, "scenario file", ScenarioError)
        except OSError as exc:  # e.g. a name longer than the file system allows
            raise ScenarioError(f"scenario file {text[:80]!r}{'...' if len(text) > 80 else ''}: "
                                f"{exc.strerror or exc}; expected a readable JSON file") from None
        return scenario_from_dict(data, source=f"scenario file {path}")
    path = scenario_path(text, grid)
    return scenario_from_dict(json.loads(path.read_text()), source=f"scenario file {path.name}")

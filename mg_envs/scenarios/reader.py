"""Scenario files: the JSON structure of a scenario to a :class:`~mg_envs.scenarios.scenario.Scenario`.

Every field is checked for its type and range before anything is built: the error names the file
and the field (``events[2].buses``), the value and what was expected. The ``faults`` block and
the fault events are read by :mod:`mg_envs.scenarios.faults`.
"""

from __future__ import annotations

import math
from typing import Any

from mg_envs import validate as check
from mg_envs.errors import ScenarioError, did_you_mean, reject_unknown_keys
from mg_envs.scenarios.task import VfWeights, check_task
from mg_envs.scenarios.faults import FAULT_EVENT_KINDS, fault_event_fields, faults_from_dict
from mg_envs.scenarios.scenario import (
    EVENT_KINDS, LEVEL_WORDS, SCENARIO_FORMAT_VERSION, VOLTAGE_KINDS, Event, Excitation, LoadLevel, RandomSpec,
    Scenario,
)


_TOP_KEYS = {
    "format_version", "name", "description", "paper_section", "grid", "duration_s", "control_period_s",
    "initial", "events", "excitation", "random", "controller", "faults", "task", "task_weights",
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
    task = data.get("task")
    if task is not None:
        check_task(task, E, "task")
    weights = None
    if data.get("task_weights") is not None:
        block = check.mapping(data["task_weights"], "task_weights", E, '{"w_freq": 1.0, "w_q_share": 0.1}')
        try:
            weights = VfWeights.from_any(dict(block), E)
        except ScenarioError:
            raise
        except (TypeError, ValueError) as exc:
            raise ScenarioError(str(exc)) from None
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
        task=task,
        task_weights=weights,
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

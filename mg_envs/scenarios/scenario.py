"""Scenarios as data: frozen dataclasses of what the grid looks like at t = 0 and which timed events follow.

A scenario says what the grid looks like at t = 0 (loads, open lines, communication graph,
initial voltages) and which timed events follow. Load levels are written as ``"base"``,
``"step"`` or ``"off"`` (the preset's base or step load, or nothing), as ``{"scale": x}`` (x
times the base load) or as ``{"p_w": P, "q_var": Q}``. On a grid whose preset holds per-bus
loads (the benchmark grids) ``base``, ``step`` and ``scale`` resolve bus by bus.

Events take effect at the start of the control interval that begins at their time; a time off
the control grid is an error (never silently rounded). Scenario files are read by
:mod:`mg_envs.scenarios.reader`, the shipped ones found by :mod:`mg_envs.scenarios.shipped`, and a
scenario is compiled against a grid by :mod:`mg_envs.scenarios.schedule`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from mg_envs import validate as check
from mg_envs.errors import ScenarioError, did_you_mean
from mg_envs.scenarios.faults import FaultSpec
from mg_envs.scenarios.task import VfWeights, check_task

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
    (graph), or a fault (:mod:`mg_envs.scenarios.faults`): ``link`` (edges, closed: restored or lost),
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
    #: the control task the scenario is written for (None: either; :mod:`mg_envs.scenarios.task`)
    task: str | None = None
    #: the V+f reward's weights (:class:`mg_envs.scenarios.task.VfWeights`), None: the defaults
    task_weights: VfWeights | None = None

    def __post_init__(self) -> None:
        where = f"scenario {self.name!r}"
        if self.task is not None:
            check_task(self.task, ScenarioError, f"{where}: task")
        if self.task_weights is not None and self.task == "voltage":
            raise ScenarioError(f"{where}: task_weights are the weights of task 'voltage_frequency', but the "
                                "scenario is written for task 'voltage'; drop task_weights or the task")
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

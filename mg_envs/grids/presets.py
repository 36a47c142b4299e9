"""Parameter presets: the inverters' droop parameters and the load levels.

``paper`` is the paper's tables (Microgrid Parameters, Microgrid loads); ``stressed`` is the
same grid where control matters. Every inverter parameter may be a scalar (the same for every
inverter) or a list with one value per inverter. Every load level may be a scalar (the same at
every load bus) or a list with one value per bus of the grid (``n_buses`` values, 0 where no
load sits): the benchmark grids converted from pandapower carry presets of that kind in their
grid files (``Grid.presets``), with their own voltage level, ratings and per-bus loads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from mg_envs import validate as check
from mg_envs.errors import PresetError, did_you_mean, reject_unknown_keys

#: The paper's V_ref: 120 V rms as an amplitude, 120*sqrt(2) = 169.71 V.
V_REF_PAPER_V = 120.0 * math.sqrt(2.0)


@dataclass(frozen=True)
class Preset:
    """Droop parameters and load levels. Units are in the field names.

    Attributes:
        p_ref_w: active power set point P_ref per inverter (W).
        q_ref_var: reactive power set point Q_ref per inverter (var).
        m_rad_s_per_w: frequency droop gain m (rad/s per W).
        n_v_per_var: voltage droop gain n (V per var).
        v_ref_v: voltage reference V_ref (V, amplitude).
        tau_s: power-measurement filter time constant tau (s).
        base_load_p_w, base_load_q_var: the base load at a load bus (W, var); one number for
            every load bus, or one per bus of the grid (``n_buses`` values).
        step_load_p_w, step_load_q_var: the load switched on by ``load_step`` (W, var); one
            number or one per bus.
        u_max_frac: the action scale u_max as a fraction of V_ref (u = u_max * a).
        s_rated_va: apparent-power rating S_n per inverter (VA); its rated current is
            I_n = S_n / V_ref, its loading |S| / S_n. ``None``: unrated (no loading, no limit).
        i_max_pu: the current limit per inverter, per unit of its rated current (grid-forming
            inverters limit at 1.1-1.5); applied when the simulator's ``current_limit`` is on.
    """

    name: str
    p_ref_w: float | tuple[float, ...] = 10_000.0
    q_ref_var: float | tuple[float, ...] = 5_000.0
    m_rad_s_per_w: float | tuple[float, ...] = 1e-4
    n_v_per_var: float | tuple[float, ...] = 1e-4
    v_ref_v: float | tuple[float, ...] = V_REF_PAPER_V
    tau_s: float | tuple[float, ...] = 0.1
    base_load_p_w: float | tuple[float, ...] = 1_000.0
    base_load_q_var: float | tuple[float, ...] = 0.0
    step_load_p_w: float | tuple[float, ...] = 1_000.0
    step_load_q_var: float | tuple[float, ...] = 1_000.0
    u_max_frac: float = 0.1
    s_rated_va: float | tuple[float, ...] | None = None
    i_max_pu: float | tuple[float, ...] = 1.2

    def __post_init__(self) -> None:
        where = f"preset {self.name!r}"
        for f in fields(self):
            if f.name == "name" or (f.name == "s_rated_va" and self.s_rated_va is None):
                continue
            low, high, unit = FIELD_RANGES[f.name]
            bounds = {"minimum": low, "maximum": high, "unit": unit, "positive": f.name == "u_max_frac"}
            value = getattr(self, f.name)
            if f.name == "u_max_frac":
                value = check.number(value, f"{where}: u_max_frac", PresetError, **bounds)
            else:
                value = check.numbers(value, f"{where}: {f.name}", PresetError, **bounds)
            # a float or a tuple of floats, never a caller's list or array: a preset (and the
            # grids that carry presets, shared between envs) cannot be changed after it is made
            object.__setattr__(self, f.name, value)

    def per_inverter(self, n_inverters: int) -> "InverterParams":
        """Broadcast the inverter parameters to arrays of shape (n_inverters,) (``s_rated_va`` of an
        unrated preset stays None)."""
        out = {"s_rated_va": None}
        for key in ("p_ref_w", "q_ref_var", "m_rad_s_per_w", "n_v_per_var", "v_ref_v", "tau_s", "s_rated_va",
                    "i_max_pu"):
            if getattr(self, key) is None:
                continue
            value = np.asarray(getattr(self, key), dtype=float)
            if value.ndim == 0:
                value = np.full(n_inverters, float(value))
            elif value.shape != (n_inverters,):
                raise PresetError(
                    f"preset {self.name!r}: {key} has {value.size} values, expected 1 or "
                    f"{n_inverters} (one per inverter)"
                )
            out[key] = value
        return InverterParams(**out)

    @property
    def per_bus_loads(self) -> bool:
        """True when the load levels hold one value per bus (grid presets) rather than one."""
        return any(np.ndim(getattr(self, k)) > 0 for k in _LOAD_KEYS)

    def check_loads(self, n_buses: int, where: str = "") -> None:
        """Raise :class:`PresetError` unless every load level has 1 or ``n_buses`` values."""
        for key in _LOAD_KEYS:
            size = np.size(getattr(self, key))
            if np.ndim(getattr(self, key)) > 0 and size != n_buses:
                raise PresetError(
                    f"{where or f'preset {self.name!r}'}: {key} has {size} values, expected 1 or "
                    f"{n_buses} (one per bus of the grid)"
                )

    def load(self, level: str, bus: int) -> tuple[float, float]:
        """(P in W, Q in var) of the preset's ``"base"`` or ``"step"`` load at 1-based ``bus``."""
        out = []
        for key in (f"{level}_load_p_w", f"{level}_load_q_var"):
            value = getattr(self, key)
            out.append(float(value[bus - 1]) if np.ndim(value) > 0 else float(value))
        return out[0], out[1]

    def with_overrides(self, **changes: Any) -> "Preset":
        """A copy with some fields changed; unknown field names are an error."""
        allowed = [f.name for f in fields(self)]
        reject_unknown_keys(changes, allowed, f"preset {self.name!r} override", PresetError)
        return replace(self, **{k: (tuple(v) if isinstance(v, list) else v) for k, v in changes.items()})


@dataclass(frozen=True)
class InverterParams:
    """Per-inverter parameter arrays, each of shape (n_inverters,)."""

    p_ref_w: np.ndarray
    q_ref_var: np.ndarray
    m_rad_s_per_w: np.ndarray
    n_v_per_var: np.ndarray
    v_ref_v: np.ndarray
    tau_s: np.ndarray
    s_rated_va: np.ndarray | None = None
    i_max_pu: np.ndarray | None = None

    @property
    def i_rated(self) -> np.ndarray | None:
        """Rated current I_n = S_n / V_ref per inverter (A in the model's units: |S| = |E| |I|), or None."""
        return None if self.s_rated_va is None else self.s_rated_va / self.v_ref_v


_LOAD_KEYS = ("base_load_p_w", "base_load_q_var", "step_load_p_w", "step_load_q_var")
#: (lowest, highest, unit) of every preset field: wide enough for any microgrid, narrow enough that
#: the simulation's arithmetic stays finite (powers up to :data:`mg_envs.validate.MAX_POWER_W`).
FIELD_RANGES = {
    "p_ref_w": (-check.MAX_POWER_W, check.MAX_POWER_W, "W"),
    "q_ref_var": (-check.MAX_POWER_W, check.MAX_POWER_W, "var"),
    "m_rad_s_per_w": (0.0, 1.0, "rad/s per W"),
    "n_v_per_var": (0.0, 1.0, "V per var"),
    "v_ref_v": (1.0, 1e7, "V"),
    "tau_s": (1e-6, 1e3, "s"),
    "base_load_p_w": (0.0, check.MAX_POWER_W, "W"),
    "base_load_q_var": (-check.MAX_POWER_W, check.MAX_POWER_W, "var"),
    "step_load_p_w": (0.0, check.MAX_POWER_W, "W"),
    "step_load_q_var": (-check.MAX_POWER_W, check.MAX_POWER_W, "var"),
    "u_max_frac": (0.0, 1.0, "x V_ref"),
    "s_rated_va": (1e-6, check.MAX_POWER_W, "VA"),
    "i_max_pu": (0.01, 10.0, "x rated current"),
}


def preset_from_dict(data: dict[str, Any], name: str, where: str) -> Preset:
    """A :class:`Preset` from its JSON structure (every field optional; lists become tuples)."""
    if not isinstance(data, dict):
        raise PresetError(f"{where}={data!r}; expected an object of preset fields")
    allowed = [f.name for f in fields(Preset) if f.name != "name"]
    reject_unknown_keys(data, allowed, where, PresetError)
    values: dict[str, Any] = {}
    for key, value in data.items():
        items = value if isinstance(value, list) else [value]
        for x in items:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise PresetError(f"{where}.{key}={value!r}; expected a number or a list of numbers")
        values[key] = check.numbers(value, f"{where}.{key}", PresetError)
    return Preset(name=name, **values)


def preset_to_dict(preset: Preset) -> dict[str, Any]:
    """The JSON structure of ``preset`` (without its name)."""
    out = {}
    for f in fields(preset):
        if f.name != "name" and not (f.name == "s_rated_va" and preset.s_rated_va is None):
            value = getattr(preset, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


#: The paper gives no inverter rating: each inverter is rated here at the apparent power of its
#: set point, |P_ref + j Q_ref| = |10 kW + j 5 kvar| (our choice, used only for the loading and the
#: optional current limit).
S_RATED_PAPER_VA = math.hypot(10_000.0, 5_000.0)

PRESETS: dict[str, Preset] = {
    "paper": Preset(name="paper", s_rated_va=S_RATED_PAPER_VA),
    "stressed": Preset(
        name="stressed",
        s_rated_va=S_RATED_PAPER_VA,
        q_ref_var=0.0,
        n_v_per_var=1e-3,
        base_load_p_w=3_000.0,
        base_load_q_var=1_500.0,
        step_load_p_w=3_000.0,
        step_load_q_var=1_500.0,
    ),
}


def get_preset(preset: "str | Preset | dict | None" = None, grid=None) -> Preset:
    """Return a preset by name, from a dict of overrides, or as given.

    Names are looked up first in ``grid.presets`` (the presets a grid file carries), then in
    :data:`PRESETS` (``"paper"``, ``"stressed"``, made for the paper's 120 V grid). ``None`` is the
    grid's ``default_preset``, or ``"paper"`` for a grid without one. A dict names its ``base``
    (default: the same as ``None``) and overrides fields of it. A grid with its own presets
    refuses the package's ``paper``/``stressed``: their ratings and loads are those of the
    120 V grid.
    """
    own = getattr(grid, "presets", None) or {}
    default = getattr(grid, "default_preset", None) or "paper"
    if isinstance(preset, Preset):
        return preset
    if preset is None:
        preset = default
    if isinstance(preset, dict):
        data = dict(preset)
        base = get_preset(check.string(data.pop("base", default), "preset.base", PresetError), grid)
        name = check.string(data.pop("name", base.name + "_custom"), "preset.name", PresetError)
        return replace(base.with_overrides(**data), name=name)
    if not isinstance(preset, str):
        raise PresetError(f"preset={preset!r}; expected a preset name, a dict of overrides or a Preset")
    known = sorted(own) if own else sorted(PRESETS)
    if preset in own:
        return own[preset]
    if own and preset in PRESETS:
        raise PresetError(
            f"preset {preset!r} is made for the paper's 120 V grid; grid {grid.name!r} carries its "
            f"own presets {known} (ratings, voltage level and loads of that network): use one of them"
        )
    if preset not in PRESETS:
        raise PresetError(
            f"unknown preset {preset!r}{did_you_mean(str(preset), known)}; expected one of {known}"
        )
    return PRESETS[preset]

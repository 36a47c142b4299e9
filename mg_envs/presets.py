"""Parameter presets: the inverters' droop parameters and the load levels.

``paper`` is the paper's tables (Microgrid Parameters, Microgrid loads); ``stressed`` is the
same grid where control matters (DESIGN.md section 2). Every inverter parameter may be a scalar
(the same for every inverter) or a list with one value per inverter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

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
        base_load_p_w, base_load_q_var: the base load at a load bus (W, var).
        step_load_p_w, step_load_q_var: the load switched on by ``load_step`` (W, var).
        u_max_frac: the action scale u_max as a fraction of V_ref (u = u_max * a).
    """

    name: str
    p_ref_w: float | tuple[float, ...] = 10_000.0
    q_ref_var: float | tuple[float, ...] = 5_000.0
    m_rad_s_per_w: float | tuple[float, ...] = 1e-4
    n_v_per_var: float | tuple[float, ...] = 1e-4
    v_ref_v: float | tuple[float, ...] = V_REF_PAPER_V
    tau_s: float | tuple[float, ...] = 0.1
    base_load_p_w: float = 1_000.0
    base_load_q_var: float = 0.0
    step_load_p_w: float = 1_000.0
    step_load_q_var: float = 1_000.0
    u_max_frac: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "name":
                continue
            value = np.asarray(getattr(self, f.name), dtype=float)
            if not np.all(np.isfinite(value)):
                raise PresetError(f"preset {self.name!r}: {f.name}={value} must be finite")
        for key in ("tau_s", "v_ref_v", "u_max_frac"):
            if np.any(np.asarray(getattr(self, key)) <= 0):
                raise PresetError(
                    f"preset {self.name!r}: {key}={getattr(self, key)} must be positive"
                )
        for key in ("m_rad_s_per_w", "n_v_per_var"):
            if np.any(np.asarray(getattr(self, key)) < 0):
                raise PresetError(
                    f"preset {self.name!r}: {key}={getattr(self, key)} must be >= 0"
                )

    def per_inverter(self, n_inverters: int) -> "InverterParams":
        """Broadcast the inverter parameters to arrays of shape (n_inverters,)."""
        out = {}
        for key in ("p_ref_w", "q_ref_var", "m_rad_s_per_w", "n_v_per_var", "v_ref_v", "tau_s"):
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


PRESETS: dict[str, Preset] = {
    "paper": Preset(name="paper"),
    "stressed": Preset(
        name="stressed",
        q_ref_var=0.0,
        n_v_per_var=1e-3,
        base_load_p_w=3_000.0,
        base_load_q_var=1_500.0,
        step_load_p_w=3_000.0,
        step_load_q_var=1_500.0,
    ),
}


def get_preset(preset: str | Preset | dict) -> Preset:
    """Return a preset by name (``"paper"``, ``"stressed"``), from a dict, or as given."""
    if isinstance(preset, Preset):
        return preset
    if isinstance(preset, dict):
        data = dict(preset)
        base_name = str(data.pop("base", "paper"))
        base = PRESETS.get(base_name)
        if base is None:
            raise PresetError(
                f"preset dict: base={base_name!r} is not a preset{did_you_mean(base_name, PRESETS)}; "
                f"expected one of {sorted(PRESETS)}"
            )
        name = str(data.pop("name", base.name + "_custom"))
        return replace(base.with_overrides(**data), name=name)
    if preset not in PRESETS:
        raise PresetError(
            f"unknown preset {preset!r}{did_you_mean(str(preset), PRESETS)}; "
            f"expected one of {sorted(PRESETS)}"
        )
    return PRESETS[preset]

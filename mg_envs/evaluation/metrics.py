"""The metrics of an episode, as users import them, and the table ``mg-eval`` prints them in.

Every metric is defined once, in :mod:`mg_envs.policy.metrics` (pure numpy functions on one
episode's arrays; they live in the policy layer because
:meth:`mg_envs.policy.trajectory.Trajectory.metrics` computes them). This module hands them all on
(``from mg_envs.evaluation.metrics import compute_metrics, time_outside_box_s``) and adds
:func:`format_table`, the plain-text table of metrics dicts side by side.
"""

from __future__ import annotations

import math

import numpy as np

from mg_envs.policy.metrics import (
    BOX_TOL_V, METRIC_UNITS, TIMING_UNITS, ControlEffort, compute_metrics, consensus_error_v, control_effort,
    episode_cost, loading_metrics, q_sharing_error, settling_times_per_inverter_s, settling_times_s, time_outside_band_s,
    time_outside_box_s, timing_metrics, timing_stats, voltage_max_deviation_pct, voltage_rms_deviation_pct,
)
from mg_envs.policy.vf_metrics import (  # the voltage-and-frequency task's
    VF_METRIC_UNITS, compute_vf_metrics, frequency_deviation_rad_s, frequency_nadir_rad_s,
    frequency_restoration_times_s, p_sharing_error, vf_episode_cost,
)

__all__ = [
    "BOX_TOL_V", "METRIC_UNITS", "TIMING_UNITS", "ControlEffort", "compute_metrics", "consensus_error_v",
    "control_effort", "episode_cost", "format_table", "loading_metrics", "q_sharing_error", "settling_times_per_inverter_s",
    "settling_times_s", "time_outside_band_s", "time_outside_box_s", "timing_metrics", "timing_stats",
    "voltage_max_deviation_pct", "voltage_rms_deviation_pct", "VF_METRIC_UNITS", "compute_vf_metrics",
    "frequency_deviation_rad_s", "frequency_nadir_rad_s", "frequency_restoration_times_s", "p_sharing_error",
    "vf_episode_cost",
]


def _cell(key: str, value) -> str:
    if isinstance(value, (list, tuple, np.ndarray)):
        return " / ".join(_cell(key, x) for x in value) or "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "never" if key.startswith("settling") and value > 0 else str(value)
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def format_table(rows: dict[str, dict]) -> str:
    """Plain-text table of metrics dicts side by side: one column per policy, one row per metric.

    ``rows`` maps a policy name to a :func:`compute_metrics` dict. Metrics follow METRIC_UNITS's
    order, then any other key; a missing value is "-", NaN is "-", an infinite settling time is
    "never" (other infinities "inf"), lists are joined with " / ".
    """
    keys = [k for k in METRIC_UNITS if any(k in m for m in rows.values())]
    keys += sorted({k for m in rows.values() for k in m} - set(keys))
    header = ["metric", "unit", *rows]
    units = {**VF_METRIC_UNITS, **METRIC_UNITS}
    body = [[k, units.get(k, ""), *(_cell(k, m[k]) if k in m else "-" for m in rows.values())] for k in keys]
    widths = [max(len(str(r[c])) for r in [header, *body]) for c in range(len(header))]
    lines = ["  ".join(str(c).ljust(wd) for c, wd in zip(r, widths)).rstrip() for r in [header, *body]]
    lines.insert(1, "  ".join("-" * wd for wd in widths))
    return "\n".join(lines)

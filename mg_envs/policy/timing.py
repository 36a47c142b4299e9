"""Controller timing metrics: the median and p99 of the times the evaluation harness records
(``act()`` of the fleet, each inverter's own cycle, the solver time a controller reports), in µs.
"""

from __future__ import annotations

import math

import numpy as np


def timing_stats(times_s) -> dict[str, float]:
    """Median, p99 (numpy's default linear percentile), mean and max of durations in s.

    Only the finite entries count (NaN marks a step without a report). Returns keys
    ``median_s``, ``p99_s``, ``mean_s``, ``max_s``; all NaN when no entry is finite.
    """
    x = np.asarray([] if times_s is None else times_s, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return dict.fromkeys(("median_s", "p99_s", "mean_s", "max_s"), math.nan)
    return {"median_s": float(np.median(x)), "p99_s": float(np.percentile(x, 99)),
            "mean_s": float(np.mean(x)), "max_s": float(np.max(x))}


#: The timing columns: what each one times, in microseconds (median and p99 over the samples).
TIMING_UNITS: dict[str, str] = {
    "act_time_fleet_us_median": "us per step, act() of the whole fleet",
    "act_time_fleet_us_p99": "us per step, act() of the whole fleet",
    "cycle_time_per_inverter_us_median": "us per step, one inverter's own controller",
    "cycle_time_per_inverter_us_p99": "us per step, one inverter's own controller",
    "solver_time_per_inverter_us_median": "us per step, one inverter's solver (reported)",
    "solver_time_per_inverter_us_p99": "us per step, one inverter's solver (reported)",
}


def timing_metrics(act_time_fleet_s=None, cycle_time_per_inverter_s=None,
                   solver_time_per_inverter_s=None) -> dict[str, float]:
    """The timing columns (keys of TIMING_UNITS), in microseconds.

    Args:
        act_time_fleet_s: (T,) wall time of one ``act`` call that computes every inverter's
            action, in s; the evaluation harness times it the same way for every policy.
        cycle_time_per_inverter_s: (T, n_inv) or flat, in s: each inverter's own controller per
            step, where each inverter's controller runs separately (a distributed policy).
        solver_time_per_inverter_s: like ``cycle_time_per_inverter_s``, the solver's own time as
            the controller reports it.

    None or all-NaN input gives NaN columns ("does not apply"): a policy that computes the fleet
    in one call has no per-inverter cycle time. Median and p99 are over the finite samples
    (every step, and every inverter for the per-inverter columns).
    """
    out = {}
    for prefix, times in (("act_time_fleet", act_time_fleet_s), ("cycle_time_per_inverter", cycle_time_per_inverter_s),
                          ("solver_time_per_inverter", solver_time_per_inverter_s)):
        stats = timing_stats(times)
        out[f"{prefix}_us_median"] = stats["median_s"] * 1e6
        out[f"{prefix}_us_p99"] = stats["p99_s"] * 1e6
    return out

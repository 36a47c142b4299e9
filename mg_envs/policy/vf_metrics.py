"""The voltage-and-frequency task's metrics: frequency deviation, restoration and nadir, sharing
errors, and the V+f episode cost, defined once for the reward's check, the CLI and the reports.

Pure numpy functions on one episode's arrays, with the conventions of
:mod:`mg_envs.policy.metrics` (whose helpers they share); ``omega_rad_s`` (T, n_inv) is each
inverter's frequency deviation in rad/s, ``p_w`` (T, n_inv) its active power, ``m_rad_s_per_w``
(n_inv,) its frequency droop gain and ``u_omega_rad_s`` (T, n_inv) its frequency input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mg_envs.policy.metrics import (
    check_2d, check_like, check_per_inverter, check_times, control_effort, control_period_s, p_sharing_error,
    q_sharing_error, rms_of, settling_after_events, v_ref_per_inverter, voltage_max_deviation_pct,
    voltage_rms_deviation_pct,
)
from mg_envs.sim.vf_task import VfWeights, vf_stage_cost

#: Frequency restoration band (rad/s): restored means |omega_i| <= this for every inverter.
FREQ_TOL_RAD_S = 1e-3
#: The steady-state metrics of the V+f task are taken over the last FINAL_WINDOW_S of the record.
FINAL_WINDOW_S = 1.0


def frequency_deviation_rad_s(omega_rad_s) -> tuple[float, float]:
    """(RMS, max) of |omega_i| over samples and inverters (rad/s). NaN propagates; empty gives NaN."""
    om = check_2d("omega_rad_s", omega_rad_s)
    if not om.size:
        return math.nan, math.nan
    return float(rms_of(om)), float(np.max(np.abs(om)))


def frequency_restoration_times_s(t_s, omega_rad_s, event_times_s: Sequence[float], tol_rad_s: float = FREQ_TOL_RAD_S,
                                  window_end_s: float | None = None) -> np.ndarray:
    """Frequency restoration time of the grid after each event, in s, shape (n_events,): the first
    instant from which every |omega_i| <= ``tol_rad_s`` until the window's end (the windows and edge
    cases of :func:`settling_times_per_inverter_s`: 0.0 if no sample leaves the band, ``inf`` if
    one is outside at the window's end, a non-finite sample is outside)."""
    om = check_2d("omega_rad_s", omega_rad_s)
    t = check_times(t_s, om.shape[0])
    with np.errstate(invalid="ignore"):
        inside = np.abs(om) <= tol_rad_s
    per_inverter = settling_after_events(t, inside, event_times_s, window_end_s)
    return np.max(per_inverter, axis=1) if per_inverter.shape[1] else np.zeros(per_inverter.shape[0])


def frequency_nadir_rad_s(t_s, omega_rad_s, event_times_s: Sequence[float]) -> np.ndarray:
    """The frequency nadir after each event, (n_events,) rad/s: the lowest omega_i of any inverter
    in the event's window (the windows of :func:`frequency_restoration_times_s`; NaN for an empty
    window). A load step up dips the frequency, so its nadir is negative; the peak of a load step
    down is the negated nadir of -omega."""
    om = check_2d("omega_rad_s", omega_rad_s)
    t = check_times(t_s, om.shape[0])
    events = np.asarray(event_times_s, dtype=float).ravel()
    eps = 1e-6 * (control_period_s(t) if t.size > 1 else 1.0)
    starts = np.searchsorted(t, events - eps, side="left")
    out = np.full(events.size, np.nan)
    for e, a in enumerate(starts):
        b = int(starts[e + 1]) if e + 1 < events.size else t.size
        if a < b:
            out[e] = float(np.min(om[a:b]))
    return out


def vf_episode_cost(v_v, p_w, q_var, omega_rad_s, u_v, u_omega_rad_s, v_ref_v, m_rad_s_per_w, n_v_per_var,
                    adjacency, u_max_v, u_omega_max_rad_s: float, weights=None) -> float:
    """Sum over steps and inverters of :func:`mg_envs.sim.vf_task.vf_stage_cost` (the V+f reward's
    cost, without its band penalty) on a fixed communication graph ``adjacency`` (n_inv, n_inv);
    step k's input change is u_k - u_{k-1}, u_{-1} = 0."""
    v = check_2d("v_v", v_v)
    p, q, om = check_like("p_w", p_w, v), check_like("q_var", q_var, v), check_like("omega_rad_s", omega_rad_s, v)
    u, uw = check_like("u_v", u_v, v), check_like("u_omega_rad_s", u_omega_rad_s, v)
    a = np.asarray(adjacency, dtype=float)
    lap = np.diag(a.sum(axis=1)) - a
    mp = p * check_per_inverter("m_rad_s_per_w", m_rad_s_per_w, v.shape[1], allow_scalar=False)
    nq = q * check_per_inverter("n_v_per_var", n_v_per_var, v.shape[1], allow_scalar=False)
    du = np.diff(u, axis=0, prepend=0.0)
    duw = np.diff(uw, axis=0, prepend=0.0)
    cost = vf_stage_cost(om, mp @ lap.T, v, v_ref_per_inverter(v_ref_v, v.shape[1]), nq @ lap.T, du, duw,
                         check_per_inverter("u_max_v", u_max_v, v.shape[1]), float(u_omega_max_rad_s),
                         VfWeights.from_any(weights))
    return float(np.sum(cost))


def compute_vf_metrics(t_s, v_v, p_w, q_var, omega_rad_s, u_v, u_omega_rad_s, v_ref_v, m_rad_s_per_w, n_v_per_var,
                       event_times_s: Sequence[float] = (), dt_s: float | None = None,
                       final_window_s: float = FINAL_WINDOW_S) -> dict[str, float | list]:
    """The V+f task's metrics of one episode (units in :data:`VF_METRIC_UNITS`), arrays (T, n_inv)
    as in the module docstring plus ``p_w`` (W), ``omega_rad_s`` and ``u_omega_rad_s`` (rad/s).

    Over the finite prefix: frequency RMS/max deviation, restoration time and nadir after each
    event, active and reactive sharing errors (:func:`p_sharing_error`, :func:`q_sharing_error`),
    voltage RMS/max deviation, the effort of both inputs; and the same errors over the last
    ``final_window_s`` (the steady state a trade-off curve compares)."""
    v = check_2d("v_v", v_v)
    p, q, om = check_like("p_w", p_w, v), check_like("q_var", q_var, v), check_like("omega_rad_s", omega_rad_s, v)
    u, uw = check_like("u_v", u_v, v), check_like("u_omega_rad_s", u_omega_rad_s, v)
    t, ref = check_times(t_s, v.shape[0]), v_ref_per_inverter(v_ref_v, v.shape[1])
    dt = control_period_s(t) if dt_s is None else float(dt_s)
    bad = ~np.all(np.isfinite(v) & np.isfinite(p) & np.isfinite(q) & np.isfinite(om), axis=1)
    n = int(np.argmax(bad)) if bad.any() else v.shape[0]
    tail = slice(max(0, n - max(1, int(round(final_window_s / dt)))), n)
    f_rms, f_max = frequency_deviation_rad_s(om[:n])
    restore = frequency_restoration_times_s(t, om, event_times_s)
    nadir = frequency_nadir_rad_s(t, om, event_times_s)
    p_err, p_rel = p_sharing_error(p[:n], m_rad_s_per_w)
    q_err, q_rel = q_sharing_error(q[:n], n_v_per_var)
    effort_v = control_effort(u[:n], dt)
    effort_w = control_effort(uw[:n], dt)
    return {
        "failed": bool(bad.any()),
        "freq_rms_dev_rad_s": f_rms,
        "freq_max_dev_rad_s": f_max,
        "freq_restoration_time_s": [float(x) for x in restore],
        "freq_restoration_time_max_s": float(np.max(restore)) if restore.size else math.nan,
        "freq_nadir_rad_s": [float(x) for x in nadir],
        "freq_final_max_dev_rad_s": float(np.max(np.abs(om[tail]))) if n else math.nan,
        "p_sharing_err_rad_s": p_err,
        "p_sharing_err_rel": p_rel,
        "p_sharing_err_final_rel": p_sharing_error(p[tail], m_rad_s_per_w)[1],
        "q_sharing_err_v": q_err,
        "q_sharing_err_rel": q_rel,
        "q_sharing_err_final_rel": q_sharing_error(q[tail], n_v_per_var)[1],
        "v_rms_dev_pct": float(voltage_rms_deviation_pct(v[:n], ref)),
        "v_max_dev_pct": float(voltage_max_deviation_pct(v[:n], ref)),
        "v_final_rms_dev_pct": float(voltage_rms_deviation_pct(v[tail], ref)) if n else math.nan,
        "v_final_max_dev_pct": float(voltage_max_deviation_pct(v[tail], ref)) if n else math.nan,
        "control_effort_v2s": effort_v.total_v2s if n else math.nan,
        "control_effort_omega_rad2_s": effort_w.total_v2s if n else math.nan,
    }


VF_METRIC_UNITS = {
    "failed": "bool",
    "freq_rms_dev_rad_s": "rad/s (RMS of omega_i)",
    "freq_max_dev_rad_s": "rad/s (max |omega_i|)",
    "freq_restoration_time_s": "s per event (|omega_i| <= 1e-3 rad/s from then on)",
    "freq_restoration_time_max_s": "s",
    "freq_nadir_rad_s": "rad/s per event (lowest omega_i)",
    "freq_final_max_dev_rad_s": "rad/s (max |omega_i| over the last 1 s)",
    "p_sharing_err_rad_s": "rad/s (RMS spread of m_i P_i)",
    "p_sharing_err_rel": "1 (per mean |m_i P_i|)",
    "p_sharing_err_final_rel": "1 (over the last 1 s)",
    "q_sharing_err_v": "V (RMS spread of n_i Q_i)",
    "q_sharing_err_rel": "1 (per mean |n_i Q_i|)",
    "q_sharing_err_final_rel": "1 (over the last 1 s)",
    "v_rms_dev_pct": "% of V_ref",
    "v_max_dev_pct": "% of V_ref",
    "v_final_rms_dev_pct": "% of V_ref (over the last 1 s)",
    "v_final_max_dev_pct": "% of V_ref (over the last 1 s)",
    "control_effort_v2s": "V^2 s (sum u^2 dt)",
    "control_effort_omega_rad2_s": "rad^2/s (sum u_omega^2 dt)",
}

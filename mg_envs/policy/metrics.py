"""Evaluation metrics, defined once for the CLI, the tests and the RL evaluation.

Pure numpy functions on one episode's arrays. They sit in the policy layer, below the evaluation,
because :meth:`mg_envs.policy.trajectory.Trajectory.metrics` computes them; the evaluation layer
hands them on as :mod:`mg_envs.evaluation.metrics` (with the table that prints them), which is
where users import them from. Conventions (units in the names):

- ``t_s`` (T,): sample times in s on a uniform control grid. The value at ``t_s[k]`` is the state
  at the END of control step k, so ``t_s[0]`` is normally one control period. An event at time t
  takes effect at the start of the interval that begins at t, hence the sample at
  ``t_s[k] == t`` is still the pre-event state.
- ``v_v`` (T, n_inv): inverter voltages in V; ``v_ref_v``: scalar or (n_inv,) in V.
- ``q_var`` (T, n_inv): reactive powers in var; ``n_v_per_var`` (n_inv,): droop gains in V/var.
- ``u_v`` (T, n_inv): secondary input applied during step k, in V.
- ``lv_v`` (T, n_inv): consensus error (L V)_i of the sample ``v_v[k]``, in V.
- ``loading`` (T, n_inv): each inverter's loading |S| / S_n (1), when its preset rates it.

Non-finite voltages (a failed episode) are allowed. The single-metric functions propagate NaN,
except the band-based ones (settling, time outside the band or a box), which count a non-finite
sample as outside. :func:`compute_metrics` computes the other metrics over the finite prefix (the
rows before the first non-finite value) and reports ``failed`` and ``n_steps_finite``. The
timing columns live in :mod:`mg_envs.policy.timing`, the V+f task's metrics in
:mod:`mg_envs.policy.vf_metrics`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from mg_envs.policy.timing import TIMING_UNITS, timing_metrics, timing_stats  # noqa: F401 (names of this module)
from mg_envs.sim.reward import RewardWeights, outside_band, stage_cost


def check_2d(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"expected {name} with 2 dims (T, n_inv) but found {a.ndim}")
    return a


def check_like(name: str, x, ref: np.ndarray) -> np.ndarray:
    a = check_2d(name, x)
    if a.shape != ref.shape:
        raise ValueError(f"expected {name} with shape {ref.shape} (T, n_inv) like v_v but found {a.shape}")
    return a


def check_per_inverter(name: str, x, n_inv: int, allow_scalar: bool = True) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if not ((allow_scalar and a.ndim == 0) or a.shape == (n_inv,)):
        found = a.shape if a.ndim else "a scalar"
        what = "scalar or shape" if allow_scalar else "shape"
        raise ValueError(f"expected {name} {what} ({n_inv},) but found {found}")
    return np.broadcast_to(a, (n_inv,))


def v_ref_per_inverter(v_ref_v, n_inv: int) -> np.ndarray:
    ref = check_per_inverter("v_ref_v", v_ref_v, n_inv)
    if not np.all(np.isfinite(ref) & (ref > 0)):
        raise ValueError(f"expected v_ref_v finite and > 0 but found {ref}")
    return ref


def check_times(t_s, n_rows: int) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.shape != (n_rows,):
        raise ValueError(f"expected t_s with shape ({n_rows},) like v_v's rows but found {t.shape}")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        k = int(np.flatnonzero(~(np.diff(t) > 0))[0])
        raise ValueError(f"expected t_s strictly increasing but t_s[{k}] = {t[k]!r} and t_s[{k + 1}] = "
                         f"{t[k + 1]!r}; sort the record or drop duplicate samples")
    return t


def control_period_s(t: np.ndarray) -> float:
    if t.size < 2:
        raise ValueError(f"cannot infer the control period from t_s with {t.size} sample(s); pass dt_s")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not np.allclose(steps, dt, rtol=1e-6, atol=0.0):
        raise ValueError(
            f"expected a uniform control period in t_s but found steps from {steps.min()} to {steps.max()} s"
        )
    return dt


def rms_of(x, axis=None):
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return math.nan if axis is None else np.full(np.delete(x.shape, axis), np.nan)
    return np.sqrt(np.mean(np.square(x), axis=axis))


def _deviation_pct(v_v, v_ref_v) -> np.ndarray:
    v = check_2d("v_v", v_v)
    ref = v_ref_per_inverter(v_ref_v, v.shape[1])
    return (v - ref) / ref * 100.0


def voltage_rms_deviation_pct(v_v, v_ref_v, axis: int | None = None):
    """RMS of the relative voltage deviation, in % of V_ref: sqrt(mean(((V - V_ref) / V_ref * 100)^2)).

    ``axis=None`` averages over time and inverters (a float); ``axis=0`` over time only, giving
    one value per inverter (n_inv,). NaN in ``v_v`` gives NaN; an empty record gives NaN.
    """
    return rms_of(_deviation_pct(v_v, v_ref_v), axis=axis)


def voltage_max_deviation_pct(v_v, v_ref_v, axis: int | None = None):
    """Largest |V - V_ref| / V_ref * 100 (in %), over everything or along ``axis`` (0: per inverter).

    NaN in ``v_v`` gives NaN; an empty record gives NaN.
    """
    dev = np.abs(_deviation_pct(v_v, v_ref_v))
    if dev.size == 0:
        return rms_of(dev, axis=axis)  # NaN of the right shape
    return float(np.max(dev)) if axis is None else np.max(dev, axis=axis)


def settling_times_per_inverter_s(t_s, v_v, v_ref_v, event_times_s: Sequence[float],
                                  tol_frac: float = 0.005, window_end_s: float | None = None) -> np.ndarray:
    """Settling time of each inverter after each event, in s, shape (n_events, n_inv).

    The window of an event at t_e holds the samples k with t_e <= t_s[k] < (next event's time),
    the last window ending at the record's end, or at ``window_end_s`` (samples t_s[k] <= it).
    Times are compared with a tolerance of 1e-6 control periods. The sample AT t_e counts (it is
    the pre-event state). Inside means |V - V_ref| <= tol_frac * V_ref; a non-finite sample is
    outside. The settling instant is the first t_s[k] of the window from which every sample up to
    the window's end is inside, and the result is t_s[k] - t_e; 0.0 if no sample of the window is
    outside; ``inf`` if the window's last sample is outside; NaN if the window holds no sample
    (an event after the record's end, or two events within one control period).
    Event times must be non-decreasing, in s.
    """
    v = check_2d("v_v", v_v)
    t, ref = check_times(t_s, v.shape[0]), v_ref_per_inverter(v_ref_v, v.shape[1])
    return settling_after_events(t, np.abs(v - ref) <= tol_frac * ref, event_times_s, window_end_s)


def settling_after_events(t: np.ndarray, inside: np.ndarray, event_times_s, window_end_s) -> np.ndarray:
    """The windows and settling instants of :func:`settling_times_per_inverter_s` for any
    (T, n_inv) ``inside`` mask (the frequency restoration uses it with its own band)."""
    events = np.asarray(event_times_s, dtype=float).ravel()
    if np.any(np.diff(events) < 0) or not np.all(np.isfinite(events)):
        raise ValueError(f"expected finite, non-decreasing event_times_s but found {events.tolist()}")
    eps = 1e-6 * (control_period_s(t) if t.size > 1 else 1.0)
    end = t.size if window_end_s is None else int(np.searchsorted(t, window_end_s + eps, side="right"))
    starts = np.searchsorted(t, events - eps, side="left")
    out = np.full((events.size, inside.shape[1]), np.nan)
    for e, a in enumerate(starts):
        b = min(int(starts[e + 1]), end) if e + 1 < events.size else end
        if a >= b:
            continue
        outside = ~inside[a:b]
        k = b - np.argmax(outside[::-1], axis=0)  # one past the last outside sample
        out[e] = np.where(k < b, t[np.minimum(k, b - 1)] - events[e], np.inf)
        out[e, ~outside.any(axis=0)] = 0.0
    return out


def settling_times_s(t_s, v_v, v_ref_v, event_times_s: Sequence[float],
                     tol_frac: float = 0.005, window_end_s: float | None = None) -> np.ndarray:
    """Settling time of the whole grid after each event, in s, shape (n_events,).

    The first instant from which EVERY inverter stays inside +-tol_frac * V_ref until the window's
    end: the max over inverters of :func:`settling_times_per_inverter_s` (same windows and edge
    cases: 0.0 if nobody leaves the band, ``inf`` if someone is outside at the window's end).
    """
    per_inverter = settling_times_per_inverter_s(t_s, v_v, v_ref_v, event_times_s, tol_frac, window_end_s)
    if per_inverter.shape[1] == 0:
        return np.zeros(per_inverter.shape[0])
    return np.max(per_inverter, axis=1)


def time_outside_band_s(t_s, v_v, v_ref_v, band_frac: float = 0.05, dt_s: float | None = None,
                        per_inverter: bool = False):
    """Time outside the band |V - V_ref| > band_frac * V_ref (0.95-1.05 V_ref), in s.

    Counts samples times the control period ``dt_s`` (inferred from ``t_s`` if None): the samples
    where ANY inverter is outside (a float), or per inverter (n_inv,) with ``per_inverter=True``.
    A non-finite voltage counts as outside.
    """
    v = check_2d("v_v", v_v)
    t, ref = check_times(t_s, v.shape[0]), v_ref_per_inverter(v_ref_v, v.shape[1])
    dt = control_period_s(t) if dt_s is None else float(dt_s)
    out = outside_band(v, ref, band_frac) | ~np.isfinite(v)
    return np.sum(out, axis=0) * dt if per_inverter else float(np.sum(out.any(axis=1)) * dt)


#: Default tolerance of :func:`time_outside_box_s` (V): a soft box held by a slack penalty lets
#: the voltage sit a few 1e-5 V past its edge, which is the solver's rounding, not a violation.
BOX_TOL_V = 0.01


def time_outside_box_s(t_s, v_v, v_min_v, v_max_v, tol_v: float = BOX_TOL_V, dt_s: float | None = None,
                       per_inverter: bool = False):
    """Time outside the voltage box [v_min_v, v_max_v] (V) by more than ``tol_v``, in s.

    The box is absolute (a controller's constraint such as 170-171 V), where
    :func:`time_outside_band_s` is relative to V_ref. ``v_min_v`` and ``v_max_v`` are scalars or
    (n_inv,) in V. A sample is outside when V < v_min_v - tol_v or V > v_max_v + tol_v, or V is
    non-finite; the result counts samples times the control period ``dt_s`` (inferred from
    ``t_s`` if None): the samples where ANY inverter is outside (a float), or per inverter
    (n_inv,) with ``per_inverter=True``.
    """
    v = check_2d("v_v", v_v)
    t = check_times(t_s, v.shape[0])
    lo, hi = check_per_inverter("v_min_v", v_min_v, v.shape[1]), check_per_inverter("v_max_v", v_max_v, v.shape[1])
    if not (math.isfinite(float(tol_v)) and float(tol_v) >= 0.0):
        raise ValueError(f"tol_v={tol_v!r}: expected a finite tolerance >= 0 V")
    if not np.all(np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)):
        raise ValueError(f"expected a box with finite v_min_v <= v_max_v but found v_min_v={lo.tolist()}, "
                         f"v_max_v={hi.tolist()}")
    dt = control_period_s(t) if dt_s is None else float(dt_s)
    with np.errstate(invalid="ignore"):
        out = (v < lo - tol_v) | (v > hi + tol_v) | ~np.isfinite(v)
    return np.sum(out, axis=0) * dt if per_inverter else float(np.sum(out.any(axis=1)) * dt)


def q_sharing_error(q_var, n_v_per_var, adjacency=None) -> tuple[float, float]:
    """Reactive-power sharing error: (error in V, error relative to mean |n_i Q_i|).

    Proportional sharing means x_i = n_i Q_i (V) is equal for all i. Without ``adjacency`` the
    spread at sample k is the population standard deviation of x_k across inverters; with an
    (n_inv, n_inv) ``adjacency`` it is the weighted RMS of the neighbour differences,
    sqrt(sum_{i<j} w_ij (x_i - x_j)^2 / sum_{i<j} w_ij), w_ij = (a_ij + a_ji) / 2. The error is
    the RMS over time of the spread; the relative error divides it by mean_{k,i} |x_ki| (0.0 when
    that mean is 0, which implies x == 0). NaN in ``q_var`` gives NaN; empty gives NaN.
    """
    q = check_2d("q_var", q_var)
    return _sharing_error(q * check_per_inverter("n_v_per_var", n_v_per_var, q.shape[1], allow_scalar=False), adjacency)


def p_sharing_error(p_w, m_rad_s_per_w, adjacency=None) -> tuple[float, float]:
    """Active-power sharing error: (error in rad/s, error relative to mean |m_i P_i|).

    The definition of :func:`q_sharing_error` on x_i = m_i P_i (rad/s): proportional sharing
    means m_i P_i equal for all i (P_i in W, m_i the frequency droop gains in rad/s per W).
    """
    p = check_2d("p_w", p_w)
    return _sharing_error(p * check_per_inverter("m_rad_s_per_w", m_rad_s_per_w, p.shape[1], allow_scalar=False),
                          adjacency)


def _sharing_error(x: np.ndarray, adjacency) -> tuple[float, float]:
    """(RMS over time of the spread of x across inverters, that over mean |x|); see q_sharing_error."""
    if adjacency is None:
        sq_spread = np.var(x, axis=1) if x.size else np.zeros(0)
    else:
        a = np.asarray(adjacency, dtype=float)
        if a.shape != (x.shape[1],) * 2:
            raise ValueError(f"expected adjacency with shape {(x.shape[1],) * 2} but found {a.shape}")
        w = np.triu((a + a.T) / 2.0, k=1)
        if not w.sum() > 0:
            raise ValueError("expected adjacency with at least one edge of positive weight but found none")
        diff = x[:, :, None] - x[:, None, :]
        sq_spread = np.einsum("ij,kij->k", w, diff * diff) / w.sum()
    err = math.sqrt(np.mean(sq_spread)) if sq_spread.size else math.nan
    scale = float(np.mean(np.abs(x))) if x.size else math.nan
    return float(err), (0.0 if scale == 0.0 else float(err / scale))


def consensus_error_v(lv_v, axis: int | None = None):
    """RMS of the consensus error (L V)_i in V, over everything or along ``axis`` (0: per inverter)."""
    return rms_of(check_2d("lv_v", lv_v), axis=axis)


class ControlEffort(NamedTuple):
    """Control effort of an episode (see :func:`control_effort`)."""

    per_inverter_v2s: np.ndarray  # (n_inv,) sum_k u_ki^2 dt, V^2 s
    total_v2s: float  # sum over inverters of per_inverter_v2s, V^2 s
    du_rms_v: float  # RMS over steps and inverters of u_k - u_{k-1}, V


def control_effort(u_v, dt_s: float, u_initial_v=0.0) -> ControlEffort:
    """Energy of the secondary input, sum_k u_k^2 dt (V^2 s), and the RMS of its increments (V).

    ``u_v`` (T, n_inv) in V, ``dt_s`` the control period in s. Increments are u_k - u_{k-1} with
    u_{-1} = ``u_initial_v`` (scalar or (n_inv,), V), as in the cost's ``delta_u`` term.
    """
    u = check_2d("u_v", u_v)
    per_inverter = np.sum(u * u, axis=0) * float(dt_s)
    du = np.diff(u, axis=0, prepend=check_per_inverter("u_initial_v", u_initial_v, u.shape[1])[None, :])
    return ControlEffort(per_inverter, float(np.sum(per_inverter)), float(rms_of(du)))


def episode_cost(v_v, u_v, lv_v, v_ref_v, weights: RewardWeights | dict | None = None, u_initial_v=0.0) -> float:
    """Sum over steps and inverters of :func:`mg_envs.sim.reward.stage_cost` (V^2, not scaled).

    Step k uses v_v[k], u_v[k], lv_v[k] and u_prev = u_v[k-1] (``u_initial_v`` for k = 0). The
    band penalty and ``cost_scale_v2`` of the reward are not included. NaN propagates.
    """
    v = check_2d("v_v", v_v)
    u, lv = check_like("u_v", u_v, v), check_like("lv_v", lv_v, v)
    u_prev = np.concatenate([check_per_inverter("u_initial_v", u_initial_v, v.shape[1])[None, :], u[:-1]])
    cost = stage_cost(v, u, u_prev, lv, v_ref_per_inverter(v_ref_v, v.shape[1]), RewardWeights.from_any(weights))
    return float(np.sum(cost))


def loading_metrics(t_s, loading, dt_s: float | None = None) -> dict[str, float]:
    """``max_loading`` (the largest |S| / S_n of any inverter) and ``time_over_rating_s`` (the time
    any inverter is loaded above its rating, loading > 1) of a (T, n_inv) record. A non-finite
    sample counts as over the rating; an empty record gives NaN and 0."""
    x = check_2d("loading", loading)
    dt = control_period_s(check_times(t_s, x.shape[0])) if dt_s is None else float(dt_s)
    finite = x[np.all(np.isfinite(x), axis=1)]
    over = ~np.all(np.isfinite(x) & (x <= 1.0), axis=1)
    return {"max_loading": float(np.max(finite)) if finite.size else math.nan,
            "time_over_rating_s": float(np.sum(over) * dt)}


METRIC_UNITS: dict[str, str] = {
    "failed": "bool: a non-finite value in the record",
    "n_steps": "samples",
    "n_steps_finite": "samples before the first non-finite value",
    "v_rms_dev_pct": "% of V_ref",
    "v_max_dev_pct": "% of V_ref",
    "settling_time_s": "s per event (+-0.5 % V_ref)",
    "settling_time_max_s": "s",
    "time_outside_band_s": "s (any inverter outside 0.95-1.05 V_ref)",
    "q_sharing_err_v": "V (RMS spread of n_i Q_i)",
    "q_sharing_err_rel": "1 (per mean |n_i Q_i|)",
    "consensus_err_rms_v": "V (RMS of (L V)_i)",
    "control_effort_v2s": "V^2 s (sum u^2 dt)",
    "du_rms_v": "V (RMS of u_k - u_{k-1})",
    "episode_cost": "V^2 (sum of stage_cost)",
    "max_loading": "1 (largest |S| / S_n of any inverter; rated presets)",
    "time_over_rating_s": "s (any inverter above |S| = S_n; rated presets)",
    **TIMING_UNITS,
}


def compute_metrics(t_s, v_v, q_var, u_v, lv_v, v_ref_v, n_v_per_var, event_times_s: Sequence[float] = (),
                    weights: RewardWeights | dict | None = None, act_time_fleet_s=None,
                    cycle_time_per_inverter_s=None, solver_time_per_inverter_s=None,
                    dt_s: float | None = None, loading=None) -> dict[str, float | list]:
    """Every metric of one episode in a flat JSON-serialisable dict; keys and units in METRIC_UNITS
    (``max_loading`` and ``time_over_rating_s`` only when ``loading`` (T, n_inv) is given).

    Arrays as in the module docstring; the three timing arguments are per-step durations in s
    as in :func:`timing_metrics` (None: NaN columns); ``dt_s`` the control period in s (None:
    inferred from ``t_s``, which then needs >= 2 samples). ``weights`` sets the cost and the band (``band_frac``). Settling and time
    outside the band use the full record (non-finite counts as outside, so a failure gives
    ``inf``); the other metrics use the finite prefix (the rows before the first non-finite value
    of v_v, q_var, u_v or lv_v; ``failed`` is True if there is one) and are NaN if it is empty.
    """
    v = check_2d("v_v", v_v)
    q, u, lv = check_like("q_var", q_var, v), check_like("u_v", u_v, v), check_like("lv_v", lv_v, v)
    t, ref = check_times(t_s, v.shape[0]), v_ref_per_inverter(v_ref_v, v.shape[1])
    gains = check_per_inverter("n_v_per_var", n_v_per_var, v.shape[1], allow_scalar=False)
    w = RewardWeights.from_any(weights)
    dt = control_period_s(t) if dt_s is None else float(dt_s)
    bad = ~np.all(np.isfinite(v) & np.isfinite(q) & np.isfinite(u) & np.isfinite(lv), axis=1)
    n = int(np.argmax(bad)) if bad.any() else v.shape[0]
    settling = settling_times_s(t, v, ref, event_times_s)
    q_err_v, q_err_rel = q_sharing_error(q[:n], gains)
    effort = control_effort(u[:n], dt)
    return {
        "failed": bool(bad.any()),
        "n_steps": int(v.shape[0]),
        "n_steps_finite": n,
        "v_rms_dev_pct": float(voltage_rms_deviation_pct(v[:n], ref)),
        "v_max_dev_pct": float(voltage_max_deviation_pct(v[:n], ref)),
        "settling_time_s": [float(s) for s in settling],
        "settling_time_max_s": float(np.max(settling)) if settling.size else math.nan,
        "time_outside_band_s": time_outside_band_s(t, v, ref, w.band_frac, dt),
        "q_sharing_err_v": q_err_v,
        "q_sharing_err_rel": q_err_rel,
        "consensus_err_rms_v": float(consensus_error_v(lv[:n])),
        "control_effort_v2s": effort.total_v2s if n else math.nan,
        "du_rms_v": effort.du_rms_v,
        "episode_cost": episode_cost(v[:n], u[:n], lv[:n], ref, w) if n else math.nan,
        **({} if loading is None else loading_metrics(t, check_like("loading", loading, v), dt)),
        **timing_metrics(act_time_fleet_s, cycle_time_per_inverter_s, solver_time_per_inverter_s),
    }

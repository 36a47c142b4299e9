"""Each metric on a signal whose answer is known by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mg_envs.evaluation import metrics
from mg_envs.sim.reward import RewardWeights

V_REF = 100.0
DT = 0.1


def grid(n: int) -> np.ndarray:
    """Sample times of n control steps: t_s[k] is the end of step k (0.1, 0.2, ...)."""
    return np.round(np.arange(1, n + 1) * DT, 10)


# --- voltage deviation ------------------------------------------------------------------------

def test_constant_offset_gives_rms_and_max_equal_to_the_offset():
    v = np.full((20, 3), 1.01 * V_REF)
    assert metrics.voltage_rms_deviation_pct(v, V_REF) == pytest.approx(1.0)
    assert metrics.voltage_max_deviation_pct(v, V_REF) == pytest.approx(1.0)


def test_per_inverter_axis_and_per_inverter_reference():
    v_ref = np.array([100.0, 200.0])
    v = np.tile([101.0, 196.0], (10, 1))  # +1 % and -2 %
    np.testing.assert_allclose(metrics.voltage_rms_deviation_pct(v, v_ref, axis=0), [1.0, 2.0])
    np.testing.assert_allclose(metrics.voltage_max_deviation_pct(v, v_ref, axis=0), [1.0, 2.0])
    assert metrics.voltage_rms_deviation_pct(v, v_ref) == pytest.approx(math.sqrt(2.5))
    assert metrics.voltage_max_deviation_pct(v, v_ref) == pytest.approx(2.0)


def test_sine_of_amplitude_a_has_rms_a_over_sqrt2():
    a_pct = 3.0
    t = np.arange(400) / 100.0  # four whole periods of 1 s, 100 samples each
    v = (V_REF * (1 + a_pct / 100 * np.sin(2 * np.pi * t)))[:, None]
    assert metrics.voltage_rms_deviation_pct(v, V_REF) == pytest.approx(a_pct / math.sqrt(2))
    assert metrics.voltage_max_deviation_pct(v, V_REF) == pytest.approx(a_pct)


# --- settling time ----------------------------------------------------------------------------

def step_response(t, t_event, tau):
    return np.where(t >= t_event - 1e-9, V_REF * (1 - 0.02 * np.exp(-(t - t_event) / tau)), V_REF)


def test_first_order_step_response_settles_at_tau_ln4_rounded_up_to_the_grid():
    t = grid(100)
    v = np.stack([step_response(t, 5.0, 1.0), step_response(t, 5.0, 0.5)], axis=1)
    # 0.02 e^{-s/tau} <= 0.005  <=>  s >= tau ln 4: 1.386 -> 1.4 s and 0.693 -> 0.7 s on the grid;
    # the sample at t = 5 s itself (deviation 2 %) counts and is outside.
    per_inverter = metrics.settling_times_per_inverter_s(t, v, V_REF, [5.0])
    np.testing.assert_allclose(per_inverter, [[1.4, 0.7]], atol=1e-9)
    np.testing.assert_allclose(metrics.settling_times_s(t, v, V_REF, [5.0]), [1.4], atol=1e-9)


def test_never_settles_is_inf_and_never_leaves_is_zero():
    t = grid(50)
    v = np.full((50, 2), V_REF)
    assert metrics.settling_times_s(t, v, V_REF, [2.0]).tolist() == [0.0]
    v[25:, 1] = 1.01 * V_REF  # one inverter off by 1 % until the end
    assert metrics.settling_times_s(t, v, V_REF, [2.0]).tolist() == [math.inf]
    assert metrics.settling_times_per_inverter_s(t, v, V_REF, [2.0]).tolist() == [[0.0, math.inf]]


def test_a_sample_exactly_at_the_tolerance_counts_as_inside():
    t = grid(10)
    v = np.full((10, 1), 1000.0)
    v[3:5] = 1010.0  # 1 %: outside
    v[5:] = 1005.0  # exactly 0.5 % of 1000 V: inside (|V - V_ref| <= tol * V_ref)
    np.testing.assert_allclose(metrics.settling_times_s(t, v, 1000.0, [0.2]), [0.4], atol=1e-9)


def test_two_events_use_separate_windows():
    t = grid(100)
    v = np.full((100, 1), V_REF)
    v[(t >= 2.0 - 1e-9) & (t < 2.5 - 1e-9)] = 1.02 * V_REF  # 5 samples out after event 1
    v[(t >= 6.0 - 1e-9) & (t < 6.3 - 1e-9)] = 0.99 * V_REF  # 3 samples out after event 2
    np.testing.assert_allclose(metrics.settling_times_s(t, v, V_REF, [2.0, 6.0]), [0.5, 0.3], atol=1e-9)
    # Not back before the next event: inf for the first, the second still measured on its own.
    v[(t >= 2.0 - 1e-9) & (t < 6.0 - 1e-9)] = 1.02 * V_REF
    np.testing.assert_allclose(metrics.settling_times_s(t, v, V_REF, [2.0, 6.0]), [np.inf, 0.3], atol=1e-9)


def test_window_end_and_non_finite_samples():
    t = grid(100)
    v = np.full((100, 1), V_REF)
    v[(t >= 2.0 - 1e-9) & (t < 2.2 - 1e-9)] = 1.02 * V_REF
    v[t > 8.0] = 1.02 * V_REF
    assert metrics.settling_times_s(t, v, V_REF, [2.0]).tolist() == [math.inf]
    np.testing.assert_allclose(metrics.settling_times_s(t, v, V_REF, [2.0], window_end_s=8.0), [0.2], atol=1e-9)
    v[90:] = np.nan  # a collapsed state counts as outside
    assert metrics.settling_times_s(t, v, V_REF, [2.0], window_end_s=9.5).tolist() == [math.inf]
    assert np.isnan(metrics.settling_times_s(t, v, V_REF, [20.0])).all()  # event after the record


# --- time outside the band --------------------------------------------------------------------

def test_time_outside_band_counts_samples_times_the_control_period():
    t = grid(40)
    v = np.full((40, 2), V_REF)
    v[10:17, 0] = 1.06 * V_REF  # 7 samples
    v[14:19, 1] = 0.94 * V_REF  # 5 samples, overlapping 3
    assert metrics.time_outside_band_s(t, v, V_REF) == pytest.approx(0.9)
    np.testing.assert_allclose(metrics.time_outside_band_s(t, v, V_REF, per_inverter=True), [0.7, 0.5])
    assert metrics.time_outside_band_s(t, v[:, :1], V_REF) == pytest.approx(0.7)
    assert metrics.time_outside_band_s(t, v[:, :1], V_REF, dt_s=0.2) == pytest.approx(1.4)
    assert metrics.time_outside_band_s(t, v[:, :1], V_REF, band_frac=0.07) == 0.0


def test_time_outside_an_absolute_box_counts_past_the_tolerance_only():
    t = grid(40)
    v = np.full((40, 2), 170.5)
    v[5:9, 0] = 169.995        # 4 samples 5 mV below 170 V: inside the default 10 mV tolerance
    v[10:16, 0] = 169.9        # 6 samples below the box
    v[14:20, 1] = 171.2        # 6 samples above it, overlapping 2
    assert metrics.time_outside_box_s(t, v, 170.0, 171.0) == pytest.approx(1.0)
    np.testing.assert_allclose(metrics.time_outside_box_s(t, v, 170.0, 171.0, per_inverter=True), [0.6, 0.6])
    assert metrics.time_outside_box_s(t, v, 170.0, 171.0, tol_v=0.0) == pytest.approx(1.4)
    assert metrics.time_outside_box_s(t, v, [169.0, 170.0], [171.0, 172.0]) == 0.0  # per-inverter boxes
    v[30, 1] = np.nan
    assert metrics.time_outside_box_s(t, v, 170.0, 171.0, dt_s=0.2) == pytest.approx(2.2)
    with pytest.raises(ValueError, match=r"expected a box with finite v_min_v <= v_max_v but found v_min_v=\[171.0, 171.0\]"):
        metrics.time_outside_box_s(t, v, 171.0, 170.0)
    with pytest.raises(ValueError, match=r"tol_v=-1.0: expected a finite tolerance >= 0 V"):
        metrics.time_outside_box_s(t, v, 170.0, 171.0, tol_v=-1.0)
    with pytest.raises(ValueError, match=r"expected v_max_v scalar or shape \(2,\) but found \(3,\)"):
        metrics.time_outside_box_s(t, v, 170.0, [171.0] * 3)


# --- reactive-power sharing, consensus, effort --------------------------------------------------

def test_q_sharing_error_zero_for_proportional_sharing_and_known_spread():
    gains = np.array([1e-3, 2e-3, 4e-3])
    q = np.tile([400.0, 200.0, 100.0], (6, 1))  # n_i Q_i = 0.4 V for all
    err_v, err_rel = metrics.q_sharing_error(q, gains)
    assert err_v == pytest.approx(0.0, abs=1e-12) and err_rel == pytest.approx(0.0, abs=1e-12)
    x = np.array([[1.0, 3.0], [3.0, 9.0]])  # spreads (population std) 1 and 3 V
    err_v, err_rel = metrics.q_sharing_error(x, [1.0, 1.0])
    assert err_v == pytest.approx(math.sqrt(5.0))
    assert err_rel == pytest.approx(math.sqrt(5.0) / 4.0)
    assert metrics.q_sharing_error(np.zeros((3, 2)), [1.0, 1.0]) == (0.0, 0.0)


def test_q_sharing_error_over_communication_edges():
    path = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    err_v, _ = metrics.q_sharing_error(np.array([[0.0, 1.0, 3.0]]), [1.0, 1.0, 1.0], adjacency=path)
    assert err_v == pytest.approx(math.sqrt((1.0 + 4.0) / 2))


def test_consensus_error_and_control_effort():
    lv = np.tile([2.0, -2.0], (5, 1))
    assert metrics.consensus_error_v(lv) == pytest.approx(2.0)
    u = np.zeros((10, 2))
    u[:, 0] = 3.0
    effort = metrics.control_effort(u, DT)
    np.testing.assert_allclose(effort.per_inverter_v2s, [9.0, 0.0])  # 10 steps * 9 V^2 * 0.1 s
    assert effort.total_v2s == pytest.approx(9.0)
    assert effort.du_rms_v == pytest.approx(math.sqrt(9.0 / 20))  # one 3 V step among 20 increments
    assert metrics.control_effort(u, DT, u_initial_v=[3.0, 0.0]).du_rms_v == 0.0


# --- episode cost -----------------------------------------------------------------------------

TOY_V = np.array([[101.0, 99.0], [100.4, 100.0], [100.0, 100.0]])
TOY_U = np.array([[1.0, 0.0], [2.0, -1.0], [2.0, 0.0]])
TOY_LV = np.array([[1.0, -1.0], [0.5, -0.5], [0.0, 0.0]])


def test_episode_cost_equals_hand_computation():
    w = RewardWeights(q=1.0, r=5.0, s=0.2, input_term="delta_u")
    # Q: 1 + 1 + 0.16 = 2.16; delta_u = [1,0], [1,-1], [0,1] -> R * 4 = 20; S * 2.5 = 0.5
    assert metrics.episode_cost(TOY_V, TOY_U, TOY_LV, V_REF, w) == pytest.approx(22.66)
    # u_initial = [1, 0] removes the first step's increment: R * 3 = 15
    assert metrics.episode_cost(TOY_V, TOY_U, TOY_LV, V_REF, w, u_initial_v=[1.0, 0.0]) == pytest.approx(17.66)
    # the paper's input term: sum u^2 = 10 -> R * 10 = 50
    paper = {"q": 1.0, "r": 5.0, "s": 0.2, "input_term": "u"}
    assert metrics.episode_cost(TOY_V, TOY_U, TOY_LV, V_REF, paper) == pytest.approx(52.66)


# --- timing -----------------------------------------------------------------------------------

def test_timing_stats_of_1_to_100_ms_and_empty():
    stats = metrics.timing_stats(np.arange(1, 101) * 1e-3)
    assert stats["median_s"] == pytest.approx(50.5e-3)
    assert stats["p99_s"] == pytest.approx(99.01e-3)  # linear: 1 + 0.99 * 99 ms
    assert stats["mean_s"] == pytest.approx(50.5e-3) and stats["max_s"] == pytest.approx(0.1)
    assert all(math.isnan(x) for x in metrics.timing_stats([]).values())
    assert all(math.isnan(x) for x in metrics.timing_stats(None).values())


# --- compute_metrics and the table -------------------------------------------------------------

def test_compute_metrics_collects_every_metric_and_is_json_serialisable():
    t = grid(3)
    out = metrics.compute_metrics(t, TOY_V, np.ones((3, 2)), TOY_U, TOY_LV, V_REF, [1.0, 1.0],
                                  event_times_s=[0.1], act_time_fleet_s=[4e-6, 8e-6, 6e-6],
                                  cycle_time_per_inverter_s=[[1e-6, 2e-6], [3e-6, np.nan], [2e-6, 2e-6]],
                                  solver_time_per_inverter_s=[[1e-6, 3e-6], [np.nan, np.nan], [np.nan, np.nan]],
                                  loading=[[0.5, 0.9], [1.1, 0.2], [0.3, 1.0]])
    assert list(out) == list(metrics.METRIC_UNITS)
    assert out["max_loading"] == pytest.approx(1.1) and out["time_over_rating_s"] == pytest.approx(0.1)
    assert out["episode_cost"] == pytest.approx(22.66)
    assert out["v_max_dev_pct"] == pytest.approx(1.0)
    assert out["settling_time_s"] == pytest.approx([0.1])  # sample 0.1 s is out (1 %), 0.2 s in (0.4 %)
    assert out["time_outside_band_s"] == 0.0 and out["q_sharing_err_v"] == 0.0
    assert out["act_time_fleet_us_median"] == pytest.approx(6.0)
    assert out["act_time_fleet_us_p99"] == pytest.approx(7.96)  # linear: 6 + 0.98 * 2 us
    assert out["cycle_time_per_inverter_us_median"] == pytest.approx(2.0)  # of the 5 finite samples
    assert out["cycle_time_per_inverter_us_p99"] == pytest.approx(2.96)  # linear: 2 + 0.96 * 1 us
    assert out["solver_time_per_inverter_us_median"] == pytest.approx(2.0)
    assert out["failed"] is False and out["n_steps_finite"] == 3
    json.dumps(out)


def test_compute_metrics_on_a_failed_episode_uses_the_finite_prefix_and_flags_it():
    t = grid(10)
    v = np.full((10, 2), 1.01 * V_REF)
    v[6:] = np.nan
    zeros = np.zeros((10, 2))
    out = metrics.compute_metrics(t, v, zeros, zeros, zeros, V_REF, [1.0, 1.0], event_times_s=[0.1])
    assert out["failed"] is True and out["n_steps_finite"] == 6
    assert out["v_rms_dev_pct"] == pytest.approx(1.0) and out["v_max_dev_pct"] == pytest.approx(1.0)
    assert out["episode_cost"] == pytest.approx(6 * 2 * 1.0)  # Q (1 V)^2 per inverter and step
    assert out["settling_time_max_s"] == math.inf
    assert out["time_outside_band_s"] == pytest.approx(0.4)  # the 4 non-finite samples


def test_timing_columns_are_nan_where_they_do_not_apply():
    out = metrics.timing_metrics(act_time_fleet_s=[1e-5, 3e-5])
    assert list(out) == list(metrics.TIMING_UNITS)
    assert out["act_time_fleet_us_median"] == pytest.approx(20.0)
    assert all(math.isnan(out[k]) for k in out if not k.startswith("act_time_fleet"))
    all_nan = metrics.timing_metrics(np.full(4, np.nan), np.full((4, 5), np.nan), None)
    assert all(math.isnan(x) for x in all_nan.values())
    assert set(metrics.TIMING_UNITS) <= set(metrics.METRIC_UNITS)


def test_format_table_puts_policies_side_by_side():
    good = {"v_rms_dev_pct": 0.5, "settling_time_max_s": 1.4, "solver_time_per_inverter_us_p99": math.nan}
    bad = {"v_rms_dev_pct": 2.0, "settling_time_max_s": math.inf, "solver_time_per_inverter_us_p99": 12.5}
    lines = metrics.format_table({"dmpc": good, "ppo": bad}).splitlines()
    assert lines[0].split() == ["metric", "unit", "dmpc", "ppo"]
    row = next(line for line in lines if line.startswith("settling_time_max_s"))
    assert row.split()[-2:] == ["1.4", "never"]
    row = next(line for line in lines if line.startswith("solver_time_per_inverter_us_p99"))
    assert row.split()[-2:] == ["-", "12.5"]


# --- input validation -------------------------------------------------------------------------

def test_bad_shapes_and_inputs_raise_with_expected_and_found():
    t = grid(3)
    with pytest.raises(ValueError, match=r"expected v_v with 2 dims \(T, n_inv\) but found 1"):
        metrics.voltage_rms_deviation_pct(np.ones(3), V_REF)
    with pytest.raises(ValueError, match=r"expected u_v with shape \(3, 2\) \(T, n_inv\) like v_v but found \(3, 1\)"):
        metrics.episode_cost(TOY_V, TOY_U[:, :1], TOY_LV, V_REF)
    with pytest.raises(ValueError, match=r"expected v_ref_v scalar or shape \(2,\) but found \(3,\)"):
        metrics.voltage_max_deviation_pct(TOY_V, [100.0, 100.0, 100.0])
    with pytest.raises(ValueError, match=r"expected t_s with shape \(3,\)"):
        metrics.time_outside_band_s(grid(4), TOY_V, V_REF)
    with pytest.raises(ValueError, match=r"expected n_v_per_var shape \(2,\) but found a scalar"):
        metrics.q_sharing_error(TOY_V, 1.0)
    with pytest.raises(ValueError, match="uniform control period"):
        metrics.time_outside_band_s([0.1, 0.2, 0.4], TOY_V, V_REF)
    with pytest.raises(ValueError, match="non-decreasing event_times_s"):
        metrics.settling_times_s(t, TOY_V, V_REF, [0.3, 0.1])
    with pytest.raises(ValueError, match="pass dt_s"):
        metrics.time_outside_band_s([0.1], TOY_V[:1], V_REF)


def test_loading_metrics_count_the_time_any_inverter_is_over_its_rating():
    t = grid(4)
    out = metrics.loading_metrics(t, [[0.5, 1.2], [1.01, 1.3], [0.9, 0.99], [np.nan, 0.5]])
    assert out["max_loading"] == pytest.approx(1.3)
    assert out["time_over_rating_s"] == pytest.approx(0.3)   # two steps over, and the non-finite one
    assert "max_loading" not in metrics.compute_metrics(t, np.full((4, 2), 1.0), np.zeros((4, 2)), np.zeros((4, 2)),
                                                        np.zeros((4, 2)), 1.0, [1.0, 1.0])

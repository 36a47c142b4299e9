"""The consensus secondary control held to what its theory promises (module docstring of
baselines/consensus.py), while no input saturates.

Measured when these tests were written (k_v = 2 1/s): with k_q = 0 the worst |V - V_ref| is
6e-7 V at t = 10 s on load_step (paper) but still 2.2e-3 V on the stressed preset, whose slow
mode takes longer (3e-5 V at 15 s, 5e-7 V at 20 s); with k_q = 0.5 the mean deviation is below
1e-7 V after 30 s while single voltages sit up to 3 V off, and the sharing error drops from
2.93 V to 2.36 V (stressed) and from 0.0742 V to 0.0729 V (paper). The largest input stays below
10 V (u_max = 17 V).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from baselines.consensus import ConsensusVoltageController, consensus_policy
from mg_envs.evaluation.metrics import q_sharing_error
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.sim.observation import OBS_FIELDS
from mg_envs.policy import make_context, rollout
from mg_envs.scenarios import load_scenario

_runs: dict[tuple, object] = {}


def run(k_q: float, preset: str, duration_s: float = 10.0, name: str = "load_step"):
    key = (k_q, preset, duration_s, name)
    if key not in _runs:
        scenario = load_scenario(name)
        if duration_s != scenario.duration_s:
            scenario = replace(scenario, name=f"{name}_{duration_s:g}s", duration_s=duration_s)
        _runs[key] = rollout(consensus_policy(k_v=2.0, k_q=k_q), scenario=scenario, preset=preset)
    return _runs[key]


def assert_never_saturated(tr):
    u_max = 0.1 * tr.v_ref_v
    assert np.all(np.abs(tr.u) < 0.99 * u_max), f"an input saturated: max |u| = {np.abs(tr.u).max():.2f} V"


@pytest.mark.parametrize("preset, duration_s", [("paper", 10.0), ("stressed", 20.0)])
def test_voltage_integral_alone_restores_every_voltage_to_v_ref(preset, duration_s):
    tr = run(0.0, preset, duration_s)
    assert tr.failure is None
    assert_never_saturated(tr)
    assert np.abs(tr.v[-1] - tr.v_ref_v).max() < 1e-3


@pytest.mark.parametrize("name", ["line_switch", "comm_change"])
def test_voltage_integral_alone_restores_v_ref_after_line_switching_and_graph_changes(name):
    """The same promise on the paper's other two scenarios (paper preset): an integrator with no
    sharing term has V_i = V_ref as its only equilibrium, whatever the lines or the graph."""
    tr = run(0.0, "paper", 10.0, name)
    assert tr.failure is None
    assert_never_saturated(tr)
    assert np.abs(tr.v[-1] - tr.v_ref_v).max() < 1e-3


@pytest.mark.parametrize("name", ["line_switch", "comm_change"])
def test_with_sharing_the_mean_voltage_is_v_ref_after_line_switching_and_graph_changes(name):
    tr = run(0.5, "paper", 30.0, name)
    assert_never_saturated(tr)
    assert abs(np.mean(tr.v[-1] - tr.v_ref_v)) < 1e-3


def test_on_the_stressed_preset_the_voltage_integral_is_still_converging_5_s_after_the_step():
    # Same episode as above, first 10 s: it needs more than 5 s, then it keeps converging.
    tr = run(0.0, "stressed", 20.0)
    err = np.abs(tr.v - tr.v_ref_v).max(axis=1)
    at = {t: err[np.argmin(np.abs(tr.t_s - t))] for t in (10.0, 15.0, 20.0)}
    assert at[10.0] < 0.01 and at[15.0] < at[10.0] / 10 and at[20.0] < at[15.0]


@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_with_sharing_the_mean_voltage_equals_the_mean_reference(preset):
    tr = run(0.5, preset, 30.0)
    assert tr.failure is None
    assert_never_saturated(tr)
    assert abs(np.mean(tr.v[-1] - tr.v_ref_v)) < 1e-3
    # ... while single voltages trade regulation for sharing (k_v dV_i = -k_q (L n Q)_i)
    assert np.abs(tr.v[-1] - tr.v_ref_v).max() > 10 * abs(np.mean(tr.v[-1] - tr.v_ref_v))


@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_the_sharing_term_reduces_the_reactive_power_sharing_error(preset):
    shared, unshared = run(0.5, preset, 30.0), run(0.0, preset, 30.0)
    assert_never_saturated(unshared)
    last = shared.t_s >= 25.0  # steady state, after the step at 5 s
    err_shared, _ = q_sharing_error(shared.q[last], shared.n_v_per_var)
    err_unshared, _ = q_sharing_error(unshared.q[last], unshared.n_v_per_var)
    assert err_shared < err_unshared
    if preset == "stressed":
        assert err_shared < 0.9 * err_unshared  # measured 2.36 V against 2.93 V


def test_one_step_is_the_documented_integral_law_with_anti_windup():
    env = parallel_env(scenario="load_step", preset="paper")
    env.reset(seed=0)
    context = make_context(env)
    spec = context.obs_spec
    ctrl = ConsensusVoltageController(k_v=2.0, k_q=0.5)
    ctrl.reset(context, 1)
    scale = spec.scales()[1]
    obs = np.zeros(len(OBS_FIELDS), dtype=np.float32)
    obs[OBS_FIELDS.index("alive")] = 1.0
    obs[OBS_FIELDS.index("v_dev")] = -0.5 / scale[0]  # V = V_ref - 0.5 V
    obs[OBS_FIELDS.index("q_share_err")] = 0.2 / scale[7]  # (L n Q)_i = 0.2 V
    a = ctrl.act(obs)
    u_expected = 0.1 * (-2.0 * -0.5 - 0.5 * 0.2)  # T_s (-k_v dV - k_q e_q) = 0.09 V
    assert ctrl.u_v == pytest.approx(u_expected, rel=1e-6)
    assert a == pytest.approx(u_expected / context.u_max_v[1], rel=1e-6)
    obs[OBS_FIELDS.index("v_dev")] = -1e3 / scale[0]  # a huge error saturates at u_max ...
    ctrl.act(obs)
    assert ctrl.u_v == context.u_max_v[1]
    obs[:] = 0.0
    obs[OBS_FIELDS.index("v_dev")] = 1.0 / scale[0]  # ... without winding up: the next step leaves it
    ctrl.act(obs)
    assert ctrl.u_v == pytest.approx(context.u_max_v[1] - 0.2, rel=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    ({"k_v": 0.0}, r"k_v=0.0: expected a positive integral gain"),
    ({"k_v": -1.0}, r"k_v=-1.0: expected a positive integral gain"),
    ({"k_v": float("nan")}, r"k_v=nan: expected a positive integral gain"),
    ({"k_v": float("inf")}, r"k_v=inf: expected a positive integral gain"),
    ({"k_q": -0.1}, r"k_q=-0.1: expected a gain >= 0"),
    ({"k_q": float("nan")}, r"k_q=nan: expected a gain >= 0"),
])
def test_invalid_gains_are_rejected_up_front(kwargs, match):
    with pytest.raises(ValueError, match=match):
        consensus_policy(**kwargs)
    with pytest.raises(ValueError, match=match):
        ConsensusVoltageController(**kwargs)

"""Nonlinear MPC: its model against the plant, exact gradients, settings, failures, closed loop."""

from __future__ import annotations

import numpy as np
import pytest

import baselines.nmpc as nmpc_module
from baselines.droop import droop_policy
from baselines.nmpc import NmpcController, NmpcPolicy, nmpc_policy, predict_voltages
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import Policy, make_context, rollout


def env_and_context(scenario="nmpc_compare", physics="paper"):
    env = parallel_env(scenario=scenario, preset="paper", physics=physics)
    obs, infos = env.reset(seed=0)
    return env, obs, infos, make_context(env, with_model=True)


def controllers(ctx, **kw):
    out = [NmpcController(**kw) for _ in ctx.agents]
    for i, c in enumerate(out):
        c.reset(ctx, i)
    return out


@pytest.fixture(scope="module")
def compare_runs():
    """NMPC on nmpc_compare (the paper's table: T_s = 0.01 s, H = 10, Q = R = 1, box 170-171 V)."""
    policy = nmpc_policy()
    traj = rollout(policy, scenario="nmpc_compare", preset="paper", seed=0)
    return policy, traj


# ----------------------------------------------------------------- the prediction model
def test_one_step_prediction_equals_the_plant():
    """physics="paper" with the nominal configuration: the model is the plant.

    With every voltage and input known, one RK4 step at T_s = 0.01 s matches the env's two 5 ms
    substeps to 1e-6 V. The controller's own prediction holds the other voltages at their value
    at step k; its error is then bounded by how far they move in the step:
    |err_i| <= T_s / tau n_i V_i sum_{j != i} |B_ij| max_j |dV_j|.
    """
    env, obs, infos, ctx = env_and_context()
    assert np.array_equal(ctx.model.g, env.core.g[0]) and np.array_equal(ctx.model.b, env.core.b[0])
    local = controllers(ctx)
    p = ctx.model.params
    off = np.abs(ctx.model.b) * (1.0 - np.eye(ctx.n_agents))
    rng = np.random.default_rng(1)
    agents = ctx.agents
    for _ in range(30):  # the flat-start transient, with inputs up to +-3.4 V
        v = np.array([infos[a]["v"] for a in agents])
        action = rng.uniform(-0.2, 0.2, len(agents))
        obs, _, _, _, infos = env.step({a: np.array([action[i]], np.float32) for i, a in enumerate(agents)})
        v_next = np.array([infos[a]["v"] for a in agents])
        u = np.array([infos[a]["u"] for a in agents])
        full = predict_voltages(ctx.model, v[None], u[None, None], ctx.control_period_s)[0, 0]
        np.testing.assert_allclose(full, v_next, rtol=0, atol=1e-6)
        own = np.array([c.predict(v, [u[i]])[0] for i, c in enumerate(local)])
        bound = ctx.control_period_s / p.tau_s * p.n_v_per_var * v * (off @ np.full(len(v), np.abs(v_next - v).max()))
        assert np.all(np.abs(own - v_next) <= bound), (own - v_next, bound)
        assert np.abs(own - v_next).max() < 2e-3


def test_gradient_is_exact_and_both_methods_find_the_same_optimum():
    env, obs, infos, ctx = env_and_context()
    c = controllers(ctx)[0]
    v_all, vbar, degree = c.voltages_now(obs[ctx.agents[0]])
    u = np.linspace(-2.0, 1.0, c.horizon)
    cost, grad, _ = c._stage_cost(u, v_all, vbar, degree)
    h = 1e-6
    fd = np.array([(c._stage_cost(u + h * e, v_all, vbar, degree)[0] - c._stage_cost(u - h * e, v_all, vbar, degree)[0])
                   / (2 * h) for e in np.eye(c.horizon)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)
    v_pred, jac = c._rollout(u, v_all)
    np.testing.assert_allclose(v_pred, c.predict(v_all, u), rtol=0, atol=1e-12)
    assert np.allclose(np.triu(jac, 1), 0.0) and np.all(np.diag(jac) > 0)  # causal, and u raises V
    lbfgs = controllers(ctx, method="L-BFGS-B")[0]
    u_sqp = c.solve(v_all, vbar, degree, np.zeros(c.horizon))
    u_lbfgs = lbfgs.solve(v_all, vbar, degree, np.zeros(c.horizon))
    np.testing.assert_allclose(u_sqp, u_lbfgs, atol=2e-3)
    v_opt = c.predict(v_all, u_sqp)  # from the flat start at 169.71 V, one step up to the box edge
    assert u_sqp[0] > 1.0 and np.all(v_opt >= 170.0 - 0.01) and v_opt[1] == pytest.approx(170.0, abs=0.01)


# ----------------------------------------------------------------- settings and errors
def test_settings_precedence_explicit_then_scenario_then_default():
    _, _, _, ctx = env_and_context("nmpc_compare")
    s = NmpcController().settings(ctx)
    assert (s["horizon"], s["q_weight"], s["r_weight"], s["v_min_v"], s["v_max_v"]) == (10, 1.0, 1.0, 170.0, 171.0)
    s = NmpcController(3, v_min_v=165.0, r_weight=5.0).settings(ctx)
    assert (s["horizon"], s["r_weight"], s["v_min_v"], s["v_max_v"]) == (3, 5.0, 165.0, 171.0)
    _, _, _, ctx = env_and_context("load_step")
    s = NmpcController().settings(ctx)
    v_ref = ctx.v_ref_v[0]
    assert (s["horizon"], s["s_weight"]) == (10, 0.0)
    assert (s["v_min_v"], s["v_max_v"]) == pytest.approx((0.95 * v_ref, 1.05 * v_ref))


@pytest.mark.parametrize("kwargs, match", [
    (dict(horizon=0), r"horizon=0; expected an integer >= 1"),
    (dict(horizon=2.5), r"horizon=2.5; expected an integer >= 1"),
    (dict(q_weight=-1.0), r"q_weight=-1.0; expected a finite weight >= 0"),
    (dict(r_weight=-0.5), r"r_weight=-0.5; expected a finite weight >= 0"),
    (dict(s_weight=float("nan")), r"s_weight=nan; expected a finite weight >= 0"),
    (dict(v_min_v=171.0, v_max_v=170.0), r"v_min_v=171.0 >= v_max_v=170.0"),
    (dict(others="hod"), r"others='hod' \(did you mean 'hold'\?\)"),
    (dict(method="slsqp"), r"method='slsqp'.*expected one of \('SLSQP', 'L-BFGS-B'\)"),
    (dict(integrator="rk5"), r"integrator='rk5' \(did you mean 'rk4'\?\)"),
    (dict(box_weight=0.0), r"box_weight=0.0; expected a positive penalty weight"),
])
def test_bad_arguments_raise_clear_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        nmpc_policy(**kwargs)


def test_bad_setting_in_the_scenario_block_is_named():
    from dataclasses import replace

    _, _, _, ctx = env_and_context()
    ctx = replace(ctx, scenario=replace(ctx.scenario, controller={"horizon": 0}))
    with pytest.raises(ValueError, match=r"settings from scenario 'nmpc_compare'.*horizon=0"):
        NmpcController().reset(ctx, 0)


def test_policy_protocol_and_model_only_through_needs_model():
    policy = nmpc_policy()
    assert isinstance(policy, Policy) and isinstance(policy, NmpcPolicy)
    assert policy.name == "nmpc" and policy.needs_model is True
    seen = []
    droop = droop_policy()
    reset = droop.reset
    droop.reset = lambda context: (seen.append(context.model), reset(context))
    rollout(droop, scenario="nmpc_compare", preset="paper", max_cycles=1)
    assert seen == [None]  # a policy without needs_model gets no model
    policy.needs_model = False  # the instance no longer asks: rollout withholds the model
    with pytest.raises(ValueError, match="nmpc needs the nominal network model"):
        rollout(policy, scenario="nmpc_compare", preset="paper", max_cycles=1)


def test_solver_failure_holds_the_last_input_and_is_counted(monkeypatch):
    env, obs, _, ctx = env_and_context()
    c = controllers(ctx)[0]
    a0 = c.act(obs[ctx.agents[0]])
    assert c.n_failures == 0 and a0 > 0  # from the flat start at 169.71 V it pushes up to the box

    class NotConverged:
        success, x, nfev = False, np.full(2 * c.horizon, np.nan), 1

    monkeypatch.setattr(nmpc_module, "minimize", lambda *a, **k: NotConverged())
    assert c.act(obs[ctx.agents[0]]) == a0 and c.n_failures == 1

    def broken(*a, **k):
        raise ValueError("failure inside the solver")

    monkeypatch.setattr(nmpc_module, "minimize", broken)
    assert c.act(obs[ctx.agents[0]]) == a0 and c.n_failures == 2
    assert np.isfinite(c.last_solver_time_s)


# ----------------------------------------------------------------- closed loop
def test_closed_loop_nmpc_compare_rides_the_lower_edge_of_the_box(compare_runs):
    """The 170-171 V box lies above V_ref = 169.71 V: the controller holds V at its lower edge.

    Droop alone settles at about 170.2 V here (Q_ref = 5 kvar exceeds the load); the NMPC pulls
    the voltages down to 170 V, as close to V_ref as the box allows.
    """
    policy, traj = compare_runs
    assert traj.v.shape == (301, 5) and traj.failure is None
    assert policy.n_failures == 0
    v_end = traj.v[-1]
    assert np.all(v_end >= 170.0 - 0.05) and np.all(v_end <= 170.05), v_end
    assert np.all(traj.v[100:] >= 170.0 - 0.05)  # after the first second, never below the edge
    assert np.all(traj.u[-1] < 0)  # negative input: the edge lies below the droop equilibrium
    assert np.all(np.isfinite(traj.solver_time_s)) and np.all(traj.cycle_time_s >= traj.solver_time_s)


def test_closed_loop_load_step_leaves_a_smaller_offset_than_droop():
    nmpc = nmpc_policy()
    traj = rollout(nmpc, scenario="load_step", preset="paper", seed=0)
    ref = rollout(droop_policy(), scenario="load_step", preset="paper", seed=0)
    v_ref = traj.v_ref_v
    assert nmpc.n_failures == 0 and traj.failure is None
    ratio = traj.v[1:] / v_ref
    assert np.all((ratio > 0.95) & (ratio < 1.05))
    dev_nmpc = np.abs(traj.v[-1] / v_ref - 1).max()
    dev_droop = np.abs(ref.v[-1] / v_ref - 1).max()
    assert dev_nmpc < 0.6 * dev_droop, (dev_nmpc, dev_droop)
    assert dev_nmpc > 5e-4  # R u^2 in the cost: an offset remains (about 0.14 % against droop's 0.28 %)

"""NMPC: Koopman-DMPC's problem exactly, its model against the plant, settings, failures, closed loop.

Closed-loop figures last measured (seed 0, default ``nmpc`` = CasADi SQP, H_p = 3): worst
|V - V_ref| 5 s after the last event 0.032 / 0.002 / 0.002 % (paper: load_step / line_switch /
comm_change) and 0.118 / 0.118 / 0.116 % (stressed); at most 0.15 % (paper) and 2.5 % (stressed)
over the episode; ``nmpc-paper`` leaves 4.0 % on the stressed load step, like ``koopman-dmpc-paper``.
"""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

import baselines.nmpc as nmpc_module
import baselines.nmpc_slsqp as slsqp_module
from baselines.droop import droop_policy
from baselines.koopman import load_bundle
from baselines.koopman_dmpc import KoopmanMpcController
from baselines.nmpc import DEFAULTS, NmpcController, NmpcPolicy, nmpc_policy, resolve_solver
from baselines.nmpc_slsqp import predict_voltages
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import Policy, make_context, rollout

SCENARIOS = ("load_step", "line_switch", "comm_change")
#: Worst |V - V_ref| / V_ref allowed 5 s after each event, per preset (Koopman-DMPC's criteria).
SETTLED_FRAC = {"paper": 0.001, "stressed": 0.005}


def env_and_context(scenario="nmpc_compare", physics="paper", preset="paper"):
    env = parallel_env(scenario=scenario, preset=preset, physics=physics)
    obs, infos = env.reset(seed=0)
    return env, obs, infos, make_context(env, with_model=True)


def controllers(ctx, solver="slsqp", **kw):
    out = [NmpcController(solver, **kw) for _ in ctx.agents]
    for i, c in enumerate(out):
        c.reset(ctx, i)
    return out


def settled_deviations(tr) -> list[tuple[float, float]]:
    """(event time, worst |V - V_ref| / V_ref 5 s later, or at the end) for every event, t = 0 included."""
    dev = np.abs(tr.v / tr.v_ref_v - 1.0)
    out = []
    for t_event in sorted({t for t, _ in tr.events}):
        k = min(int(np.argmin(np.abs(tr.t_s - (t_event + 5.0)))), len(tr.t_s) - 1)
        out.append((t_event, float(dev[k].max())))
    return out


def assert_meets_the_criteria(tr, policy, preset):
    assert tr.failure is None and policy.n_failures == 0
    dev = np.abs(tr.v[1:] / tr.v_ref_v - 1.0)
    assert dev.max() < 0.05, f"left the 0.95-1.05 V_ref band: {100 * dev.max():.2f} %"
    settled = settled_deviations(tr)
    assert settled and all(d < SETTLED_FRAC[preset] for _, d in settled), settled


# ----------------------------------------------------------------- like for like
# (the costs of matched pairs are compared value for value in tests/test_mpc_settings.py)
@pytest.mark.parametrize("formulation, dmpc_formulation, input_term",
                         [("offset-free", "offset_free", "delta_u"), ("paper", "paper", "u")])
def test_the_problem_has_koopman_dmpcs_input_bounds_slack_weights_and_input_term(formulation, dmpc_formulation,
                                                                                 input_term):
    _, _, _, ctx = env_and_context("nmpc_compare")
    for i, model in enumerate(load_bundle("paper").models):  # only the QP's data are compared, not the model
        ctrl = KoopmanMpcController(model, formulation=dmpc_formulation)
        ctrl.reset(ctx, i)
        qp = ctrl.qp
        p = NmpcController("slsqp", formulation).problem(ctx, i)
        assert p.u_max_v == qp.u_max and -p.u_max_v == qp.u_min
        assert (p.slack_weight, p.slack_linear_weight) == (qp.slack_weight, qp.slack_linear_weight)
        assert p.input_term == qp.input_term == input_term
        assert ctrl.gain == NmpcController("slsqp", formulation).gain


def test_settings_precedence_explicit_then_controller_block_then_dmpc_default():
    _, _, _, ctx = env_and_context("nmpc_compare")
    s = NmpcController("slsqp", horizon=3, v_min_v=165.0, r_weight=5.0).resolve_settings(ctx)
    assert (s.horizon, s.r_weight, s.q_weight, s.v_min_v, s.v_max_v) == (3, 5.0, 1.0, 165.0, 171.0)
    assert s.s_weight == DEFAULTS["s_weight"] == 0.2  # not in nmpc_compare's block


# ----------------------------------------------------------------- the prediction model
def test_one_step_prediction_equals_the_plant():
    """physics="paper" on nmpc_compare (base load everywhere, all lines closed = the nominal network).

    With every voltage and input known, one RK4 step at T_s = 0.01 s matches the env's substeps
    to 1e-6 V. The controller's own prediction holds the other voltages at their value at step
    k; its error is then bounded by how far they move in the step:
    |err_i| <= T_s / tau n_i V_i sum_{j != i} |B_ij| max_j |dV_j|.
    """
    env, obs, infos, ctx = env_and_context()
    np.testing.assert_allclose(ctx.model.g, env.core.g[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ctx.model.b, env.core.b[0], rtol=0, atol=1e-12)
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
        # each controller's model: its own voltage evolves under its own input, the others held
        own = np.array([predict_voltages(ctx.model, v[None], np.where(np.arange(len(v)) == i, u, 0.0)[None, None],
                                         ctx.control_period_s, evolve=np.arange(len(v)) == i)[0, 0, i]
                        for i in range(len(v))])
        # ... which is what the controller's solver back end predicts with the others at one value
        assert local[0].predict(v[0], v[1], [u[0]])[0] == pytest.approx(predict_voltages(
            ctx.model, np.r_[v[0], np.full(len(v) - 1, v[1])][None], np.r_[u[0], np.zeros(len(v) - 1)][None, None],
            ctx.control_period_s, evolve=np.arange(len(v)) == 0)[0, 0, 0], abs=1e-12)
        bound = ctx.control_period_s / p.tau_s * p.n_v_per_var * v * (off @ np.full(len(v), np.abs(v_next - v).max()))
        assert np.all(np.abs(own - v_next) <= bound), (own - v_next, bound)


def test_complex_step_gradient_is_exact():
    _, obs, _, ctx = env_and_context("load_step")
    nlp = controllers(ctx)[0].nlp
    params = np.array([169.0, 169.5, 2.0, 0.7, 0.3, -0.2])  # V_i, Vbar_i, degree, u_prev, d_v, d_n
    u = np.array([-2.0, 1.0, 0.5])
    _, grad, _ = nlp.stage_cost(u, params)
    h = 1e-6
    fd = np.array([(nlp.stage_cost(u + h * e, params)[0] - nlp.stage_cost(u - h * e, params)[0]) / (2 * h)
                   for e in np.eye(len(u))])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)
    v, jac = nlp._rollout(u, nlp._initial(169.0, 169.5))
    np.testing.assert_allclose(v, nlp.predict(169.0, 169.5, u), rtol=0, atol=1e-12)
    assert np.allclose(np.triu(jac, 1), 0.0) and np.all(np.diag(jac) > 0)  # causal, and u raises V


# ----------------------------------------------------------------- the offset-free mechanism
@pytest.mark.parametrize("solver", ["slsqp", "sqp"])
def test_the_disturbance_estimate_is_the_last_one_step_prediction_error(solver):
    if solver == "sqp":
        pytest.importorskip("casadi")
    env, obs, infos, ctx = env_and_context("load_step", physics="phasor", preset="stressed")
    policy = nmpc_policy(solver=solver)
    policy.reset(ctx)
    c = policy.locals[1]
    for _ in range(3):
        v, vbar, _ = c.measure(obs[ctx.agents[1]])
        act = policy.act(obs)
        predicted = c.predict(v, vbar, [c.u_v])[0]
        obs, *_ = env.step(act)
        v_next, vbar_next, _ = c.measure(obs[ctx.agents[1]])
        policy.act(obs)
        np.testing.assert_allclose(c.offset, [v_next - predicted, vbar_next - vbar], rtol=0, atol=1e-7)
    assert abs(c.offset[0]) > 0.01  # the stressed grid's real load is not the nominal one
    paper = nmpc_policy(solver=solver, formulation="paper")
    paper.reset(ctx)
    paper.act(obs)
    paper.act(obs)
    assert np.all(paper.locals[1].offset == 0.0)


# ----------------------------------------------------------------- arguments and errors
@pytest.mark.parametrize("kwargs, match", [
    (dict(solver="sqpmethod"), r"solver='sqpmethod'.*expected one of \('auto', 'sqp', 'ipopt', 'slsqp'\)"),
    (dict(formulation="offset_free"), r"formulation='offset_free' \(did you mean 'offset-free'\?\); "
                                      r"expected one of \('offset-free', 'paper'\)"),
    (dict(horizon=0), r"horizon=0; expected an integer >= 1"),
    (dict(horizon=2.5), r"horizon=2.5; expected an integer >= 1"),
    (dict(q_weight=-1.0), r"q_weight=-1.0; expected a finite weight >= 0"),
    (dict(s_weight=float("nan")), r"s_weight=nan; expected a finite weight >= 0"),
    (dict(v_min_v=171.0, v_max_v=170.0), r"v_min_v=171.0 >= v_max_v=170.0"),
    (dict(integrator="rk5"), r"integrator='rk5' \(did you mean 'rk4'\?\)"),
    (dict(qp_solver="qpoases"), r"qp_solver='qpoases'.*expected one of \('qrqp', 'osqp'\)"),
    (dict(disturbance_gain=0.0), r"disturbance_gain=0.0; expected a value in \(0, 1\]"),
    (dict(substeps=0), r"substeps=0; expected an integer >= 1"),
    (dict(max_iter=0), r"max_iter=0; expected an integer >= 1"),
    (dict(time_limit_s=-1.0), r"time_limit_s=-1.0; expected a positive time"),
])
def test_bad_arguments_raise_clear_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        nmpc_policy(**kwargs)


def test_an_unknown_setting_is_a_type_error_with_a_suggestion():
    with pytest.raises(TypeError, match=r"unknown setting 'horizn' \(did you mean 'horizon'\?\)"):
        nmpc_policy(horizn=3)


def test_a_bad_setting_in_the_controller_block_is_named():
    _, _, _, ctx = env_and_context()
    ctx = replace(ctx, controller={"horizon": 0})
    with pytest.raises(ValueError, match=r"settings from the scenario's controller block\): horizon=0"):
        NmpcController("slsqp").reset(ctx, 0)


def test_auto_falls_back_to_slsqp_without_casadi_and_sqp_names_the_extra(monkeypatch):
    monkeypatch.setattr(nmpc_module, "casadi_available", lambda: False)
    assert resolve_solver("auto") == "slsqp"
    policy = nmpc_policy()
    assert (policy.name, policy.solver) == ("nmpc", "slsqp")
    monkeypatch.setitem(sys.modules, "casadi", None)  # makes `import casadi` fail
    with pytest.raises(ImportError, match=r"need casadi: pip install 'mg-envs\[nmpc\]', or use solver='slsqp'"):
        nmpc_policy(solver="sqp")


def test_policy_names_protocol_and_model_only_through_needs_model():
    names = {(s, f): nmpc_policy(solver=s, formulation=f).name
             for s in ("auto", "slsqp") for f in ("offset-free", "paper")}
    assert names == {("auto", "offset-free"): "nmpc", ("auto", "paper"): "nmpc-paper",
                     ("slsqp", "offset-free"): "nmpc-slsqp", ("slsqp", "paper"): "nmpc-paper-slsqp"}
    policy = nmpc_policy(solver="slsqp")
    assert isinstance(policy, Policy) and isinstance(policy, NmpcPolicy) and policy.needs_model is True
    seen = []
    droop = droop_policy()
    reset = droop.reset
    droop.reset = lambda context: (seen.append(context.model), reset(context))
    rollout(droop, scenario="nmpc_compare", preset="paper", max_cycles=1)
    assert seen == [None]  # a policy without needs_model gets no model
    policy.needs_model = False  # the instance no longer asks: rollout withholds the model
    with pytest.raises(ValueError, match="nmpc needs the nominal network model"):
        rollout(policy, scenario="nmpc_compare", preset="paper", max_cycles=1)


def test_slsqp_failure_holds_the_last_input_and_is_counted(monkeypatch):
    env, obs, _, ctx = env_and_context()
    c = controllers(ctx)[0]
    a0 = c.act(obs[ctx.agents[0]])
    assert c.n_failures == 0 and a0 > 0  # from the flat start at 169.71 V it pushes up to the 170 V box edge

    class NotConverged:
        success, x, nfev = False, np.full(2 * c.horizon, np.nan), 1

    monkeypatch.setattr(slsqp_module, "minimize", lambda *a, **k: NotConverged())
    assert c.act(obs[ctx.agents[0]]) == a0 and c.n_failures == 1

    def broken(*a, **k):
        raise ValueError("failure inside the solver")

    monkeypatch.setattr(slsqp_module, "minimize", broken)
    assert c.act(obs[ctx.agents[0]]) == a0 and c.n_failures == 2
    assert np.isfinite(c.last_solver_time_s)


def test_a_solve_slower_than_the_time_limit_is_dropped():
    env, obs, _, ctx = env_and_context()
    late = controllers(ctx, time_limit_s=1e-9)[0]
    assert [late.act(obs[ctx.agents[0]]) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert late.n_failures == 3 and late.last_solver_time_s > 1e-9


def test_a_non_finite_observation_holds_and_counts():
    _, obs, _, ctx = env_and_context()
    c = controllers(ctx)[0]
    a0 = c.act(obs[ctx.agents[0]])
    bad = obs[ctx.agents[0]].copy()
    bad[0] = np.nan
    assert c.act(bad) == a0 and c.n_failures == 1


# ----------------------------------------------------------------- closed loop
_runs: dict = {}


def run(scenario, preset, **kw):
    key = (scenario, preset, tuple(sorted(kw.items())))
    if key not in _runs:
        policy = nmpc_policy(**kw)
        _runs[key] = policy, rollout(policy, scenario=scenario, preset=preset, seed=0)
    return _runs[key]


@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_nmpc_restores_every_voltage_within_5_s_of_each_event_and_stays_in_the_band(scenario, preset):
    """The default ``nmpc`` (CasADi SQP when casadi is installed), Koopman-DMPC's criteria."""
    policy, tr = run(scenario, preset)
    assert tr.t_s[-1] == pytest.approx(10.0)
    assert_meets_the_criteria(tr, policy, preset)


def test_the_slsqp_fallback_meets_the_same_criteria_with_the_same_answer():
    policy, tr = run("load_step", "stressed", solver="slsqp")
    assert policy.solver == "slsqp"
    assert_meets_the_criteria(tr, policy, "stressed")
    _, default = run("load_step", "stressed")
    np.testing.assert_allclose(tr.v, default.v, rtol=0, atol=0.02)  # two solvers, one optimum


def test_the_paper_formulation_leaves_the_offset_of_koopman_dmpc_paper_on_the_stressed_grid():
    _, paper = run("load_step", "stressed", formulation="paper")
    _, offset_free = run("load_step", "stressed")
    end = [np.abs(tr.v[-1] / tr.v_ref_v - 1.0).max() for tr in (paper, offset_free)]
    assert end[0] > 0.02 and end[0] > 10 * end[1], end  # measured 4.0 % against 0.12 %


def test_nmpc_compare_rides_the_lower_edge_of_the_box():
    """The 170-171 V box lies above V_ref = 169.71 V: the controller holds V at its lower edge.

    Droop alone settles at about 170.2 V here (Q_ref = 5 kvar exceeds the load); the NMPC pulls
    the voltages down to 170 V, as close to V_ref as the box allows.
    """
    policy, tr = run("nmpc_compare", "paper")
    assert tr.v.shape == (301, 5) and tr.failure is None and policy.n_failures == 0
    assert np.all(np.abs(tr.v[-1] - 170.0) < 0.01), tr.v[-1]
    assert np.all(tr.v[100:] >= 170.0 - 0.05)  # after the first second, never below the edge
    assert np.all(tr.u[-1] < 0)  # negative input: the edge lies below the droop equilibrium
    assert np.all(np.isfinite(tr.solver_time_s)) and np.all(tr.cycle_time_s >= tr.solver_time_s)


def test_the_command_line_names_build_the_matching_policies():
    from mg_envs.evaluation.policies import RunSpec, resolve_policy
    from mg_envs.scenarios import load_scenario

    run_spec = RunSpec(load_scenario("load_step"), "paper", 0)
    want = {"nmpc": ("auto", "offset-free"), "nmpc-paper": ("auto", "paper"), "nmpc-sqp": ("sqp", "offset-free"),
            "nmpc-ipopt": ("ipopt", "offset-free"), "nmpc-slsqp": ("slsqp", "offset-free")}
    for name, (solver, formulation) in want.items():
        if solver in ("sqp", "ipopt") and not nmpc_module.casadi_available():
            continue
        policy = resolve_policy(name).make(run_spec)
        assert policy.name == name and policy.formulation == formulation
        assert policy.solver == resolve_solver(solver)

"""The NMPC on CasADi: the simulator's physics in its model, the solvers' agreement, warm start, failures."""

from __future__ import annotations

import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from baselines.nmpc import NmpcController, nmpc_policy  # noqa: E402
from baselines.nmpc_casadi import own_voltage_step  # noqa: E402
from mg_envs.microgrid_v0 import parallel_env  # noqa: E402
from mg_envs.sim.physics import droop_rhs, voltage_only_rate  # noqa: E402
from mg_envs.policy import make_context  # noqa: E402


def context(scenario="load_step", preset="paper"):
    env = parallel_env(scenario=scenario, preset=preset)
    obs, _ = env.reset(seed=0)
    return env, obs, make_context(env, with_model=True)


def reference_rk4(model, v0, u, h, index, n_steps):
    """V_index after n_steps RK4 steps of droop_rhs(phasor=False), only inverter ``index`` evolving."""
    n = len(v0)
    ones, zeros = np.ones((1, n)), np.zeros((1, n))
    mask = (np.arange(n) == index).astype(float)

    def rate(x):
        return mask * droop_rhs(ones, zeros, zeros, x[None], u[None], model.g[None], model.b[None], model.params,
                                phasor=False)[3][0]

    x = np.array(v0, dtype=float)
    for _ in range(n_steps):
        k1 = rate(x)
        k2 = rate(x + 0.5 * h * k1)
        k3 = rate(x + 0.5 * h * k2)
        k4 = rate(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x[index]


@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_casadi_model_evaluates_droop_rhs(preset, seed):
    """voltage_only_rate on CasADi symbols, and the NLP's one-period step, equal the simulator's
    droop_rhs(phasor=False) to 1e-10 at random voltages and inputs."""
    _, _, ctx = context(preset=preset)
    m = ctx.model
    n = ctx.n_agents
    rng = np.random.default_rng(seed)
    v_sym, u_sym = ca.SX.sym("v", n), ca.SX.sym("u", n)
    rate = ca.Function("rate", [v_sym, u_sym], [voltage_only_rate(v_sym, u_sym, m.g, m.b, m.params)])
    for _ in range(20):
        v = ctx.v_ref_v * rng.uniform(0.9, 1.1, n)
        u = ctx.u_max_v * rng.uniform(-1.0, 1.0, n)
        ref = droop_rhs(np.ones((1, n)), np.zeros((1, n)), np.zeros((1, n)), v[None], u[None], m.g[None], m.b[None],
                        m.params, phasor=False)[3][0]
        np.testing.assert_allclose(np.asarray(rate(v, u)).ravel(), ref, rtol=0, atol=1e-10)
        assert np.abs(ref).max() > 1.0  # a real test: the rates are volts per second, not zero
    policy = nmpc_policy(solver="sqp", substeps=2)
    policy.reset(ctx)
    for i, c in enumerate(policy.locals):
        v_own, v_other = (ctx.v_ref_v[i] * rng.uniform(0.95, 1.05, 2)).tolist()
        u_own = float(ctx.u_max_v[i] * rng.uniform(-1, 1))
        v0 = np.full(n, v_other)
        v0[i] = v_own
        u = np.where(np.arange(n) == i, u_own, 0.0)
        want = reference_rk4(m, v0, u, ctx.control_period_s / 2, i, 2)
        assert c.nlp.predict_next(v_own, v_other, u_own) == pytest.approx(want, abs=1e-10)
        x, xo, uo = ca.SX.sym("x"), ca.SX.sym("xo"), ca.SX.sym("uo")
        step = ca.Function("s", [x, xo, uo], [own_voltage_step(ca, c.prob, x, xo, uo)])
        assert float(step(v_own, v_other, u_own)) == pytest.approx(want, abs=1e-10)


def test_sqp_ipopt_and_slsqp_find_the_same_optimum():
    env, obs, ctx = context("load_step", "stressed")
    params = [165.0, 166.0, 2.0, 1.0, 0.5, 0.1]  # V_i, Vbar_i, degree, u_prev, d_v, d_n: far below V_ref
    sols = {}
    for solver in ("sqp", "ipopt", "slsqp"):
        c = NmpcController(solver)
        c.reset(ctx, 0)
        z = c.nlp.solve(params)
        assert z is not None, solver
        sols[solver] = np.asarray(z)
    H = c.horizon
    np.testing.assert_allclose(sols["ipopt"][:H], sols["sqp"][:H], rtol=0, atol=1e-5)
    np.testing.assert_allclose(sols["slsqp"][:H], sols["sqp"][:H], rtol=0, atol=1e-3)
    # a minimum of the numpy cost too (the voltages stay inside the box, so the slacks are zero)
    u_opt = sols["sqp"][:H]
    assert np.all(sols["sqp"][H:] < 1e-8)
    cost = c.nlp.stage_cost(u_opt, params)[0]
    for e in np.eye(H):
        assert min(c.nlp.stage_cost(u_opt + 0.01 * e, params)[0], c.nlp.stage_cost(u_opt - 0.01 * e, params)[0]) > cost
    c = NmpcController("sqp", qp_solver="osqp")
    c.reset(ctx, 0)
    np.testing.assert_allclose(c.nlp.solve(params)[:H], sols["sqp"][:H], rtol=0, atol=1e-4)


def test_the_nlp_is_built_once_per_inverter_and_warm_started():
    env, obs, ctx = context()
    policy = nmpc_policy(solver="sqp")
    policy.reset(ctx)
    nlps = [c.nlp for c in policy.locals]
    assert len({id(n) for n in nlps}) == ctx.n_agents  # one per inverter
    for _ in range(5):
        obs, *_ = env.step(policy.act(obs))
    assert [c.nlp for c in policy.locals] == nlps  # never rebuilt while the episode runs
    policy.reset(ctx)
    assert [c.nlp for c in policy.locals] == nlps  # nor on a reset with the same problem
    nlp = policy.locals[0].nlp
    assert np.all(nlp._warm[0] == 0.0)  # the reset forgot the warm start
    params = [166.0, 167.0, 2.0, 0.0, 0.0, 0.0]
    z_cold = nlp.solve(params)
    iters_cold = nlp.stats()["iter_count"]
    np.testing.assert_array_equal(nlp._warm[0], z_cold)  # the next solve starts from this one, shifted
    z_warm = nlp.solve(params)
    np.testing.assert_allclose(z_warm, z_cold, rtol=0, atol=1e-6)
    # the problem is nearly quadratic: SQP takes its step and its check from either start
    assert nlp.stats()["iter_count"] <= iters_cold <= 3
    nlp.hold(2.5)
    assert list(nlp._warm[0]) == [2.5] * 3 + [0.0] * 3 and not nlp._warm[1].any() and not nlp._warm[2].any()


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_a_failed_casadi_solve_holds_the_last_input_and_is_counted(solver):
    env, obs, ctx = context("load_step", "stressed")
    good = NmpcController(solver)
    good.reset(ctx, 0)
    a0 = good.act(obs[ctx.agents[0]])
    assert good.n_failures == 0 and np.isfinite(good.last_solver_time_s) and good.last_solver_time_s > 0
    starved = NmpcController(solver, max_iter=1)  # one iteration cannot reach the tolerance
    starved.reset(ctx, 0)
    assert starved.act(obs[ctx.agents[0]]) == 0.0 and starved.n_failures == 1
    assert np.isfinite(starved.last_solver_time_s)
    starved.u_v = a0 * starved.u_max
    assert starved.act(obs[ctx.agents[0]]) == pytest.approx(a0) and starved.n_failures == 2

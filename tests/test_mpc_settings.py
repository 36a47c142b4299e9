"""One place resolves the MPCs' settings, and matched controllers minimise the same cost.

Each pair is built through the plain Python API (``koopman_dmpc_policy(bundle)``,
``nmpc_policy()``, ``central_mpc_policy(bundle)``, no settings given) and reset by ``rollout`` on
``nmpc_compare`` (a controller block: H_p = 10, Q = R = 1, box 170-171 V) and on ``load_step``
(none: the paper's defaults). Then each controller's own cost function is evaluated on the
same random trajectories (predicted voltages, neighbour means, inputs, last input): the values
must be equal. A setting resolved differently (a horizon, a weight, the box) changes them, as
the control case shows. Each cost function is also checked to be the objective its solver is
handed (the QP's 1/2 z'Pz + q'z up to a constant, the NLP's f).
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines.central_mpc import central_mpc_policy
from baselines.koopman import identify
from baselines.koopman_dmpc import koopman_dmpc_policy
from baselines.mpc_settings import DEFAULTS, MpcSettings, resolve_settings
from baselines.nmpc import nmpc_policy
from baselines.nmpc_casadi import casadi_available
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import make_context, rollout

SCENARIOS = ("nmpc_compare", "load_step")
NMPC_SOLVERS = ("slsqp", "sqp") if casadi_available() else ("slsqp",)
N_TRIALS = 20


@pytest.fixture(scope="module")
def bundles():
    """Koopman models at each scenario's control period (few windows: only the costs are compared)."""
    return {0.01: identify("paper", control_period_s=0.01, n_windows=3),
            0.1: identify("paper", control_period_s=0.1, n_windows=3)}


def _reset(policy, scenario: str):
    rollout(policy, scenario=scenario, preset="paper", seed=0, max_cycles=1)
    return policy


def _period(scenario: str) -> float:
    return 0.01 if scenario == "nmpc_compare" else 0.1


def _trajectories(rng, horizon: int, u_max: float, around: float):
    """Random V, Vbar (V) inside a box half the time, well outside both boxes the other half;
    inputs within +-u_max."""
    spread = rng.choice([0.4, 12.0])
    v = around + rng.uniform(-spread, spread, horizon)
    vbar = around + rng.uniform(-spread, spread, horizon)
    return v, vbar, rng.uniform(-u_max, u_max, horizon), float(rng.uniform(-u_max, u_max))


def _expected(scenario: str, v_ref: float) -> MpcSettings:
    if scenario == "nmpc_compare":
        return MpcSettings(10, 1.0, 1.0, 0.2, 170.0, 171.0)
    return MpcSettings(3, 1.0, 5.0, 0.2, 0.95 * v_ref, 1.05 * v_ref)


# ------------------------------------------------------------------ resolution
def test_an_explicit_argument_wins_over_the_block_which_wins_over_the_defaults():
    env = parallel_env(scenario="nmpc_compare")
    env.reset(seed=0)
    ctx = make_context(env)
    given = dict(horizon=4, v_min_v=165.0, r_weight=None)
    s = resolve_settings(ctx, 2, given, "test")
    assert s == MpcSettings(4, 1.0, 1.0, DEFAULTS["s_weight"], 165.0, 171.0)  # r from the block, s the default
    with pytest.raises(ValueError, match=r"test \(settings from the scenario's controller block\): "
                                         r"v_min_v=172.0 >= v_max_v=171.0"):
        resolve_settings(ctx, 0, {"v_min_v": 172.0}, "test")  # above the block's v_max_v
    env = parallel_env(scenario="load_step")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"test: inverter 1's box \[180.0, 178.19.*\] V is empty"):
        resolve_settings(make_context(env), 0, {"v_min_v": 180.0}, "test")  # above the default 1.05 V_ref
    with pytest.raises(ValueError, match=r"koopman-dmpc: horizon=0; expected an integer >= 1"):
        koopman_dmpc_policy(preset="paper", horizon=0)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_mpc_built_without_arguments_is_held_to_the_scenarios_settings(bundles, scenario):
    bundle = bundles[_period(scenario)]
    dmpc = _reset(koopman_dmpc_policy(bundle), scenario)
    central = _reset(central_mpc_policy(bundle), scenario)
    nmpc = _reset(nmpc_policy(solver="slsqp"), scenario)
    for i in range(5):
        want = _expected(scenario, float(dmpc.locals[i].v_ref))
        assert dmpc.locals[i].settings == nmpc.locals[i].settings == central.settings[i]
        assert dmpc.locals[i].settings.horizon == want.horizon
        assert dmpc.locals[i].settings == pytest.approx(want)
        assert dmpc.locals[i].qp.horizon == nmpc.locals[i].prob.horizon == central.horizon == want.horizon


# ------------------------------------------------------------------ equal costs
@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("formulation", ["offset_free", "paper"])
@pytest.mark.parametrize("solver", NMPC_SOLVERS)
def test_koopman_dmpc_and_its_nmpc_pair_have_equal_costs_on_the_same_trajectories(bundles, scenario, formulation,
                                                                                   solver):
    dmpc = _reset(koopman_dmpc_policy(bundles[_period(scenario)], formulation=formulation), scenario)
    nmpc = _reset(nmpc_policy(solver=solver, formulation=formulation.replace("_", "-")), scenario)
    rng = np.random.default_rng(7)
    for i in range(5):
        k, n = dmpc.locals[i], nmpc.locals[i]
        assert k.degree == n.degree > 0
        for _ in range(N_TRIALS):
            v, vbar, u, u_prev = _trajectories(rng, k.horizon, k.u_max, 170.5)
            cost = k.cost(v, vbar, u, u_prev)
            assert cost > 0
            assert n.cost(v, vbar, u, u_prev) == pytest.approx(cost, rel=1e-12)


def test_a_setting_resolved_differently_shows_in_the_cost(bundles):
    """The control case: the DMPC given R = 5 and the ±5 % box by hand (what it ran before the
    settings were resolved in one place) no longer matches the NMPC on nmpc_compare."""
    bundle = bundles[0.01]
    nmpc = _reset(nmpc_policy(solver="slsqp"), "nmpc_compare")
    rng = np.random.default_rng(1)
    for given in ({"r_weight": 5.0}, {"v_min_v": 161.2, "v_max_v": 178.2}, {"s_weight": 0.3}):
        dmpc = _reset(koopman_dmpc_policy(bundle, **given), "nmpc_compare")
        rel = []
        for _ in range(N_TRIALS):
            v, vbar, u, u_prev = _trajectories(rng, 10, dmpc.locals[0].u_max, 170.5)
            mine, theirs = dmpc.locals[0].cost(v, vbar, u, u_prev), nmpc.locals[0].cost(v, vbar, u, u_prev)
            rel.append(abs(mine - theirs) / theirs)
        assert max(rel) > 1e-6, given  # (the box shows where a trajectory leaves one box and not the other)
    dmpc = _reset(koopman_dmpc_policy(bundle, horizon=3), "nmpc_compare")
    v, vbar, u, u_prev = _trajectories(rng, 10, dmpc.locals[0].u_max, 170.0)
    with pytest.raises(ValueError, match=r"expected v, vbar and u of shape \(3,\)"):
        dmpc.locals[0].cost(v, vbar, u, u_prev)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_central_mpcs_cost_is_the_dmpcs_summed_with_the_neighbours_mean_as_vbar(bundles, scenario):
    bundle = bundles[_period(scenario)]
    dmpc = _reset(koopman_dmpc_policy(bundle), scenario)
    central = _reset(central_mpc_policy(bundle), scenario)
    env = parallel_env(scenario=scenario)
    env.reset(seed=0)
    adjacency = make_context(env).adjacency
    degree = adjacency.sum(axis=1)
    rng = np.random.default_rng(3)
    h, u_max = central.horizon, central.u_max
    for _ in range(N_TRIALS):
        v = 170.0 + rng.uniform(-12.0, 12.0, (5, h))
        u = rng.uniform(-1.0, 1.0, (5, h)) * u_max[:, None]
        u_prev = rng.uniform(-1.0, 1.0, 5) * u_max
        vbar = adjacency @ v / degree[:, None]
        summed = sum(dmpc.locals[i].cost(v[i], vbar[i], u[i], u_prev[i]) for i in range(5))
        assert central.cost(v, u, u_prev) == pytest.approx(summed, rel=1e-12)


# ------------------------------------------------------------------ the costs are what the solvers minimise
def _qp_objective(qp, z_u, psi, v_ref, u_prev, off, off_n):
    """1/2 z'Pz + q'z of the condensed QP at inputs z_u and the slacks at the box violation."""
    grad, v_free = qp._linear_term(psi, v_ref, u_prev, off, off_n, 0.0)
    v = v_free + qp.gamma_v @ z_u
    slack = np.maximum(0.0, np.maximum(qp.v_min - v, v - qp.v_max))
    return (0.5 * z_u @ qp._p_uu @ z_u + grad @ z_u + qp.slack_weight * slack @ slack
            + qp.slack_linear_weight * slack.sum())


@pytest.mark.parametrize("formulation", ["offset_free", "paper"])
def test_the_dmpc_cost_is_the_objective_of_its_qp_up_to_a_constant(bundles, formulation):
    dmpc = _reset(koopman_dmpc_policy(bundles[0.01], formulation=formulation), "nmpc_compare")
    rng = np.random.default_rng(5)
    for ctrl in dmpc.locals:
        qp = ctrl.qp
        psi = ctrl._lift(170.3, 170.1)
        off, off_n, u_prev = 0.2, -0.1, 1.5
        diffs = []
        for _ in range(N_TRIALS):
            u = rng.uniform(-ctrl.u_max, ctrl.u_max, qp.horizon)
            v = qp.predict_voltage(psi, u, off)
            vbar = qp.phi_n @ np.array(psi) + qp.gamma_n @ u + off_n
            diffs.append(ctrl.cost(v, vbar, u, u_prev) - _qp_objective(qp, u, psi, ctrl.v_ref, u_prev, off, off_n))
        np.testing.assert_allclose(diffs, diffs[0], rtol=0, atol=1e-7 * abs(diffs[0]) + 1e-6)


def test_the_nmpc_costs_are_the_objectives_their_solvers_are_given(bundles):
    rng = np.random.default_rng(9)
    for solver in NMPC_SOLVERS:
        nmpc = _reset(nmpc_policy(solver=solver), "nmpc_compare")
        for ctrl in nmpc.locals:
            p, nlp = ctrl.prob, ctrl.nlp
            for _ in range(5):
                v_own, vbar = 170.0 + rng.uniform(-3, 3, 2)
                params = [v_own, vbar, ctrl.degree, 0.7, 0.05, -0.03]
                u = rng.uniform(-p.u_max_v, p.u_max_v, p.horizon)
                v = nlp.predict(v_own, vbar, u) + params[4]
                slack = np.maximum(0.0, np.maximum(p.v_min_v - v, v - p.v_max_v))
                cost = ctrl.cost(v, np.full(p.horizon, vbar + params[5]), u, params[3])
                if solver == "slsqp":
                    given = nlp.stage_cost(u, params)[0] + p.slack_weight * slack @ slack
                else:
                    given = float(nlp.nlp_objective(np.concatenate([u, slack]), params))
                assert given == pytest.approx(cost, rel=1e-9), solver


def test_the_central_cost_is_the_objective_of_its_qp_up_to_a_constant(bundles):
    central = _reset(central_mpc_policy(bundles[0.1]), "load_step")
    n, h = central.n, central.horizon
    rng = np.random.default_rng(11)
    v0 = 169.0 + rng.uniform(-1, 1, n)
    psi = central._lift(v0, v0 + 0.2)
    off = rng.uniform(-0.1, 0.1, n)
    v_free = central._phi @ psi.ravel() + np.repeat(off, h)
    grad = central._grad_free @ v_free - central._grad_ref
    grad[central._first] -= 2.0 * central.r * central.u_v
    diffs = []
    for _ in range(N_TRIALS):
        u = rng.uniform(-1, 1, (n, h)) * central.u_max[:, None]
        v = (v_free + central._gamma @ u.ravel()).reshape(n, h)
        z = np.concatenate([u.ravel(), np.zeros(n * h)])
        slack = np.maximum(0.0, np.maximum(central._v_min_i[:, None] - v, v - central._v_max_i[:, None]))
        objective = 0.5 * z @ (central._p_full @ z) + grad @ u.ravel() + central.slack_weight * (slack**2).sum()
        diffs.append(central.cost(v, u, central.u_v) - objective)
    np.testing.assert_allclose(diffs, diffs[0], rtol=0, atol=1e-7 * abs(diffs[0]) + 1e-6)

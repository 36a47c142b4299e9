"""The batched Koopman-DMPC: its QP solver against closed forms, OSQP and the KKT conditions, and
its actions against the per-inverter OSQP controllers, step by step along the same trajectory.

Measured (max |action difference| against the per-inverter KoopmanMpcController at its OSQP
settings, eps 1e-7, no polishing): at most 6e-8 (one float32 step of the action) on load_step,
line_switch and comm_change, both presets, H_p = 3 and 10, and on random_test; 4e-7 on
nmpc_compare, where the voltage box binds at nearly every step; 0 against OSQP at eps 1e-10 with
polishing there.
"""

from __future__ import annotations

import numba
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from scipy.optimize import nnls

from baselines.batched_dmpc import (
    OFF,
    BatchedKoopmanDmpc,
    batched_koopman_dmpc_policy,
    condensed_qp_terms,
    koopman_dmpc_batched,
)
from baselines.batched_qp import BatchedDenseQp, compile_notice
from baselines.droop import droop_policy
from baselines.koopman import load_bundle
from baselines.koopman_dmpc import koopman_dmpc_policy
from baselines.policies import koopman_dmpc
from baselines.qp import CondensedMpcQp
from mg_envs.evaluation import PolicyRequest
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import make_context, rollout
from mg_envs.scenarios import load_scenario
from mg_envs.envs.vector_env import MicrogridVectorEnv
from mg_envs.sim.observation import OBS_DIM, OBS_FIELDS

ACTION_ATOL = 1e-5


# --- the solver -------------------------------------------------------------------------------

def osqp_tight(P, q, A, l, u) -> np.ndarray:
    prob = osqp.OSQP()
    prob.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A), np.maximum(l, -1e30), np.minimum(u, 1e30),
               verbose=False, eps_abs=1e-11, eps_rel=1e-11, polishing=True, max_iter=200000)
    res = prob.solve(raise_error=False)
    assert res.info.status == "solved", res.info.status
    return res.x


def kkt_residual(P, q, A, l, u, x, active_tol=1e-7) -> tuple[float, float, int]:
    """(stationarity residual with multipliers >= 0 on the active sides, worst violation, n active)."""
    ax = A @ x
    lower = np.flatnonzero(np.isfinite(l) & (ax - l <= active_tol))
    upper = np.flatnonzero(np.isfinite(u) & (u - ax <= active_tol))
    normals = np.vstack([A[lower], -A[upper]]).T
    grad = P @ x + q
    if normals.shape[1] == 0:
        stat = float(np.abs(grad).max())
    else:
        lam, _ = nnls(normals, grad)
        stat = float(np.abs(normals @ lam - grad).max())
    violation = float(max(np.max(np.where(np.isfinite(l), l - ax, -np.inf)),
                          np.max(np.where(np.isfinite(u), ax - u, -np.inf)), 0.0))
    return stat, violation, len(lower) + len(upper)


def random_feasible_qps(rng, n=5, m=8, n_kinds=3, n_qp=60):
    solver = BatchedDenseQp(n, m)
    P, A = [], []
    for _ in range(n_kinds):
        M = rng.normal(size=(n, n))
        P.append(M @ M.T + 0.5 * np.eye(n))
        A.append(rng.normal(size=(m, n)))
        solver.add_kind(P[-1], A[-1])
    kinds = rng.integers(0, n_kinds, n_qp)
    x0 = rng.normal(size=(n_qp, n))
    ax0 = np.einsum("kmn,kn->km", np.array(A)[kinds], x0)
    l = ax0 - rng.uniform(0.0, 1.0, (n_qp, m))
    u = ax0 + rng.uniform(0.0, 1.0, (n_qp, m))
    l[rng.random((n_qp, m)) < 0.3] = -np.inf
    u[rng.random((n_qp, m)) < 0.3] = np.inf
    q = rng.normal(scale=20.0, size=(n_qp, n))  # large: pushes the optimum onto the bounds
    return solver, P, A, kinds, q, l, u


def test_without_active_bounds_the_solution_is_the_closed_form():
    rng = np.random.default_rng(0)
    n, m = 6, 4
    M = rng.normal(size=(n, n))
    P = M @ M.T + np.eye(n)
    solver = BatchedDenseQp(n, m)
    solver.add_kind(P, rng.normal(size=(m, n)))
    q = rng.normal(size=(10, n))
    sol = solver.solve(np.zeros(10, int), q, np.full((10, m), -1e6), np.full((10, m), 1e6))
    assert sol.ok.all() and (sol.iterations == 0).all()
    np.testing.assert_allclose(sol.x, -np.linalg.solve(P, q.T).T, rtol=0, atol=1e-12)


def test_the_dmpc_qp_without_active_bounds_equals_its_closed_form():
    """The condensed QP exactly as koopman_dmpc builds it (slacks included), read through
    condensed_qp_terms: the inputs equal CondensedMpcQp.closed_form, the slacks are zero."""
    A = np.array([[0.7, 0.2, 17.0], [0.1, 0.8, 17.0], [0.0, 0.0, 1.0]])
    B, C = np.array([0.3, 0.05, 0.0]), np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    psi = np.array([168.0, 169.0, 1.0])
    qp = CondensedMpcQp(A, B, C, 4, u_min=-1e3, u_max=1e3, v_min=0.0, v_max=1e3, degree=2.0)
    t = condensed_qp_terms(qp)
    h = qp.horizon
    d = np.concatenate([psi, [0.3, -0.2, 170.0, 0.5, 0.0, 1.0]])
    q = np.concatenate([t.map_q @ d, np.full(h, t.q_slack)])
    lower = np.concatenate([np.full(h, t.u_min), t.map_l @ d, np.full(h, -np.inf), np.zeros(h)])
    upper = np.concatenate([np.full(h, t.u_max), np.full(h, np.inf), t.map_u @ d, np.full(h, np.inf)])
    solver = BatchedDenseQp(2 * h, 4 * h)
    solver.add_kind(t.p, t.a)
    sol = solver.solve([0], q[None], lower[None], upper[None])
    assert sol.status_names() == ["solved"]
    expected = qp.closed_form(psi, 170.0, 0.5, offset=0.3, offset_n=-0.2)
    np.testing.assert_allclose(sol.x[0, :h], expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sol.x[0, h:], 0.0)


def test_random_qps_with_active_bounds_equal_tight_osqp_and_satisfy_kkt():
    rng = np.random.default_rng(1)
    solver, P, A, kinds, q, l, u = random_feasible_qps(rng)
    sol = solver.solve(kinds, q, l, u)
    assert sol.ok.all()
    n_active = []
    for k in range(len(kinds)):
        Pk, Ak = P[kinds[k]], A[kinds[k]]
        stat, violation, active = kkt_residual(Pk, q[k], Ak, l[k], u[k], sol.x[k])
        assert stat < 1e-8 and violation < 1e-9, (k, stat, violation)
        np.testing.assert_allclose(sol.x[k], osqp_tight(Pk, q[k], Ak, l[k], u[k]), rtol=0, atol=1e-6)
        n_active.append(active)
    assert min(n_active) >= 1 and max(n_active) >= 3  # the bounds did bind
    assert sol.iterations.max() >= 3


def test_a_warm_start_from_the_last_active_sets_gives_the_cold_answers():
    """The last active sets are only a guess, checked before they are taken: on new data the
    answers equal a cold solver's; on the same data again no iteration is needed."""
    rng = np.random.default_rng(4)
    warm, P, A, kinds, q, l, u = random_feasible_qps(rng)
    cold = BatchedDenseQp(5, 8, warm_start=False)
    for Pk, Ak in zip(P, A):
        cold.add_kind(Pk, Ak)
    first = warm.solve(kinds, q, l, u)
    assert first.n_active.max() >= 3
    q2 = q + rng.normal(scale=2.0, size=q.shape)
    second, reference = warm.solve(kinds, q2, l, u), cold.solve(kinds, q2, l, u)
    assert second.ok.all() and reference.ok.all()
    np.testing.assert_allclose(second.x, reference.x, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(second.n_active, reference.n_active)
    again = warm.solve(kinds, q2, l, u)
    assert (again.iterations == 0).all() and reference.iterations.max() >= 3
    np.testing.assert_allclose(again.x, reference.x, rtol=0, atol=1e-10)


def test_the_parallel_path_gives_the_serial_answers():
    rng = np.random.default_rng(2)
    solver, _, _, kinds, q, l, u = random_feasible_qps(rng, n_qp=600)
    whole = solver.solve(kinds, q, l, u)  # 600 >= PARALLEL_MIN: split over threads
    parts = [solver.solve(kinds[i : i + 100], q[i : i + 100], l[i : i + 100], u[i : i + 100]) for i in range(0, 600, 100)]
    np.testing.assert_array_equal(whole.x, np.concatenate([p.x for p in parts]))
    np.testing.assert_array_equal(whole.status, np.concatenate([p.status for p in parts]))


def test_infeasible_non_finite_and_degenerate_problems_are_reported_not_raised():
    solver = BatchedDenseQp(2, 3)
    solver.add_kind(np.eye(2), np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    solver.add_kind(np.array([[1.0, 0.0], [0.0, 0.0]]), np.eye(3, 2))  # singular Hessian
    inf = np.inf
    cases = [  # (kind, q, l, u, expected status, expected x or None)
        (0, [0.0, 0.0], [2.0, 2.0, -inf], [inf, inf, 1.0], "infeasible", None),  # x1, x2 >= 2 but x1 + x2 <= 1
        (0, [0.0, 0.0], [1.0, -inf, -inf], [0.0, inf, inf], "infeasible", None),  # 1 <= x1 <= 0
        (0, [np.nan, 0.0], [-inf] * 3, [inf] * 3, "non-finite problem data", None),
        (0, [0.0, 0.0], [np.nan, -inf, -inf], [inf] * 3, "non-finite problem data", None),
        (1, [1.0, 1.0], [-inf] * 3, [inf] * 3, "hessian not positive definite", None),
        # degenerate but solvable: an equality (l = u) and the same bound twice over
        (0, [-4.0, -4.0], [1.0, -inf, 1.0], [1.0, inf, 1.0], "solved", [1.0, 0.0]),
        (0, [-4.0, -4.0], [-inf, -inf, -inf], [1.0, 1.0, 2.0], "solved", [1.0, 1.0]),
        # the same pair of bounds as the first case, but feasible: min |x|^2 / 2 at x1 >= 2, x1 + x2 <= 1
        (0, [0.0, 0.0], [2.0, -inf, -inf], [3.0, inf, 1.0], "solved", [2.0, -1.0]),
    ]
    sol = solver.solve([c[0] for c in cases], [c[1] for c in cases], [c[2] for c in cases], [c[3] for c in cases])
    assert sol.status_names() == [c[4] for c in cases]
    for k, case in enumerate(cases):
        if case[5] is None:
            assert np.isnan(sol.x[k]).all()
        else:
            np.testing.assert_allclose(sol.x[k], case[5], atol=1e-12)


def test_the_iteration_cap_is_a_reported_failure():
    rng = np.random.default_rng(3)
    _, P, A, kinds, q, l, u = random_feasible_qps(rng, n_kinds=1, n_qp=20)
    capped = BatchedDenseQp(5, 8, max_iter=1)
    capped.add_kind(P[0], A[0])
    sol = capped.solve(kinds, q, l, u)
    names = set(sol.status_names())
    assert "maximum iterations reached" in names and names <= {"solved", "maximum iterations reached"}


@pytest.mark.parametrize("call, message", [
    (lambda: BatchedDenseQp(0, 3), r"expected n_vars as an integer >= 1 but found 0"),
    (lambda: BatchedDenseQp(2, 3, tol=-1.0), r"expected tol as a finite number > 0 but found -1.0"),
    (lambda: BatchedDenseQp(2, 3).add_kind(np.eye(3), np.eye(3, 2)), r"expected P of shape \(2, 2\) but found \(3, 3\)"),
    (lambda: BatchedDenseQp(2, 3).add_kind(np.eye(2), np.eye(2)), r"expected A of shape \(3, 2\) but found \(2, 2\)"),
    (lambda: BatchedDenseQp(2, 1).solve([0], [[0.0, 0.0]], [[0.0]], [[1.0]]), r"expected kinds in \[0, 0\) \(add_kind first\)"),
    (lambda: _one_kind().solve([0], [[0.0]], [[0.0]], [[1.0]]), r"expected q of shape \(1, 2\)"),
])
def test_bad_solver_arguments_name_what_is_wrong(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def _one_kind() -> BatchedDenseQp:
    s = BatchedDenseQp(2, 1)
    s.add_kind(np.eye(2), np.ones((1, 2)))
    return s


def test_compiling_is_said_once_on_stderr(capsys):
    @numba.njit
    def first(x):
        return x + 1.0

    @numba.njit
    def second(x):
        return x * 2.0

    with compile_notice("test kernels"):
        first(1.0)
    with compile_notice("test kernels"):
        second(1.0)
    with compile_notice("test kernels"):
        first(2.0)  # compiled already
    err = capsys.readouterr().err
    assert err.count("numba is compiling the test kernels") == 1


# --- the policy against the per-inverter OSQP controllers ---------------------------------------

def compare_along_osqp_trajectory(scenario, preset, reference, batched, n_steps_expected, **env_kw) -> float:
    """Drive the env with the OSQP policy's actions; the batched policy acts on the same
    observations at every step. Returns the worst |action difference|."""
    env = parallel_env(scenario=scenario, preset=preset, **env_kw)
    obs, _ = env.reset(seed=0)
    context = make_context(env)
    reference.reset(context)
    batched.reset(context)
    worst, steps, moved = 0.0, 0, 0.0
    while env.agents:
        a, b = reference.act(obs), batched.act(obs)
        worst = max(worst, max(abs(float(a[k][0]) - float(b[k][0])) for k in a))
        moved = max(moved, max(abs(float(a[k][0])) for k in a))
        obs, *_ = env.step(a)
        steps += 1
    assert steps == n_steps_expected and moved > 1e-3  # a whole episode, and the controller acted
    assert batched.total_failures == reference.n_failures == 0
    return worst


@pytest.mark.parametrize("formulation", ["offset_free", "paper"])
@pytest.mark.parametrize("horizon", [3, 10])
@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("scenario", ["load_step", "line_switch", "comm_change"])
def test_actions_equal_the_osqp_controllers_on_the_paper_scenarios(scenario, preset, horizon, formulation):
    kw = dict(preset=preset, horizon=horizon, formulation=formulation)
    worst = compare_along_osqp_trajectory(scenario, preset, koopman_dmpc_policy(**kw),
                                          batched_koopman_dmpc_policy(**kw), 100)
    assert worst <= ACTION_ATOL


@pytest.fixture(scope="module")
def nmpc_compare_requests():
    """mg-eval requests for nmpc_compare (T_s = 0.01 s: models fitted once per preset, shared)."""
    sc = load_scenario("nmpc_compare")
    shared: dict = {}
    return {preset: PolicyRequest(name="koopman-dmpc", preset=preset, control_period_s=sc.control_period_s,
                                  controller=dict(sc.controller), shared=shared)
            for preset in ("paper", "stressed")}


@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_actions_equal_the_osqp_controllers_on_nmpc_compare_with_the_box_active(preset, nmpc_compare_requests):
    """The scenario's controller block (H_p = 10, Q = R = 1, box 170-171 V above V_ref) through
    both mg-eval factories: the box binds, so nearly every step runs the active-set solver."""
    request = nmpc_compare_requests[preset]
    reference, batched = koopman_dmpc(request), koopman_dmpc_batched(request)
    env = parallel_env(scenario="nmpc_compare", preset=preset)
    obs, _ = env.reset(seed=0)
    reference.reset(make_context(env))
    batched.reset(make_context(env))
    # the horizon resolved at reset from the scenario's controller block, as the OSQP path does
    assert batched.name == "koopman-dmpc-batched" and batched.horizon == 10
    worst, active = 0.0, []
    while env.agents:
        a, b = reference.act(obs), batched.act(obs)
        worst = max(worst, max(abs(float(a[k][0]) - float(b[k][0])) for k in a))
        active.append(batched.last_n_active.max())
        obs, *_ = env.step(a)
    assert len(active) == 300 and np.mean(np.array(active) >= 1) > 0.9 and max(active) >= 5
    assert worst <= ACTION_ATOL and batched.total_failures == 0


@pytest.mark.parametrize("seed", [0, 10, 20])
def test_actions_equal_the_osqp_controllers_row_by_row_on_random_test(seed):
    """Rows of one batch are independent episodes (random loads, events and graphs): each is
    driven by its own OSQP policy, the batched policy acts on all rows at once."""
    n_rows = 4
    envs = [parallel_env(scenario="random_test", preset="paper") for _ in range(n_rows)]
    obs = [env.reset(seed=seed + r)[0] for r, env in enumerate(envs)]
    refs = [koopman_dmpc_policy(horizon=3) for _ in envs]
    for ref, env in zip(refs, envs):
        ref.reset(make_context(env))
    batched = batched_koopman_dmpc_policy(horizon=3)
    batched.reset(make_context(envs[0]), n_envs=n_rows)
    agents = batched.agents
    worst, steps, degrees = 0.0, 0, set()
    while all(env.agents for env in envs):
        acts = [ref.act(o) for ref, o in zip(refs, obs)]
        got = batched.act_batch(np.stack([[o[a] for a in agents] for o in obs]))
        want = np.array([[act[a][0] for a in agents] for act in acts])
        worst = max(worst, float(np.abs(got - want).max()))
        degrees.update(batched.degree.ravel().tolist())
        obs = [env.step(act)[0] for env, act in zip(envs, acts)]
        steps += 1
    assert steps == 100 and not any(env.agents for env in envs)
    assert len(degrees) >= 2  # the rows' graphs differ (and some change)
    assert worst <= ACTION_ATOL
    assert batched.total_failures == sum(r.n_failures for r in refs) == 0


@pytest.mark.parametrize("scenario", ["faults/trip", "faults/noise", "faults/link_loss"])
def test_fault_scenarios_through_rollout_act_like_the_osqp_controllers(scenario):
    """Closed loop (each policy drives its own episode): a tripped inverter is not computed and
    acts 0 while it is off (faults/trip: inverter 2 from t = 3 s to 7 s), noise and lost links
    reach both policies alike."""
    osqp_run = rollout(koopman_dmpc_policy(), scenario=scenario)
    batched_run = rollout(batched_koopman_dmpc_policy(), scenario=scenario)
    assert batched_run.failure is None and np.abs(osqp_run.actions).max() > 1e-2
    np.testing.assert_allclose(batched_run.actions, osqp_run.actions, rtol=0, atol=ACTION_ATOL)
    if scenario == "faults/trip":
        off = batched_run.actions[31:70, 1]
        assert np.all(off == 0.0) and np.all(osqp_run.actions[31:70, 1] == 0.0)
        assert np.abs(batched_run.actions[75:, 1]).max() > 1e-3  # back on after t = 7 s


def test_an_action_does_not_depend_on_a_non_neighbours_observation():
    env = parallel_env(scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    context = make_context(env)
    honest, fooled = batched_koopman_dmpc_policy(), batched_koopman_dmpc_policy()
    honest.reset(context)
    fooled.reset(context)
    strangers = [j for j in range(5) if context.adjacency[0, j] == 0 and j != 0]
    rng = np.random.default_rng(0)
    while env.agents:
        forged = dict(obs)
        for j in strangers:
            fake = obs[context.agents[j]].copy()
            fake[:8] += rng.uniform(-0.05, 0.05, 8).astype(np.float32)
            forged[context.agents[j]] = fake
        a, b = honest.act(obs), fooled.act(forged)
        assert a[context.agents[0]][0] == b[context.agents[0]][0]
        obs, *_ = env.step(a)
    assert np.any(honest.u_v[0, strangers] != fooled.u_v[0, strangers])


# --- failures, resets, the vector env -----------------------------------------------------------

def test_a_non_finite_observation_is_counted_for_its_row_and_inverter_and_holds_the_input():
    env = MicrogridVectorEnv(num_envs=3, scenario="load_step", preset="stressed")
    obs, _ = env.reset(seed=0)
    policy = batched_koopman_dmpc_policy(preset="stressed")
    policy.reset(make_context(env), n_envs=3)
    for _ in range(20):
        last = policy.act_batch(obs)
        obs, *_ = env.step(last)
    bad = obs.reshape(3, 5, OBS_DIM).copy()
    bad[1, 2, 0] = np.nan
    held = policy.act_batch(bad)
    assert held[1, 2] == last[1, 2] and abs(last[1, 2]) > 0.01
    expected = np.zeros((3, 5), dtype=np.int64)
    expected[1, 2] = 1
    np.testing.assert_array_equal(policy.n_failures, expected)
    assert policy.status_names()[1, 2] == "non-finite problem data" and policy.status_names()[0, 0] == "solved"
    obs, *_ = env.step(held)
    policy.act_batch(obs)
    assert policy.total_failures == 1 and policy.last_status[1, 2] == 0


def test_failed_solves_hold_the_last_input_and_are_counted_per_row_and_inverter():
    """A voltage box above V_ref binds at every step; with the solver capped at zero active-set
    changes (and no warm start to take the last active set from) every solve then fails: the
    inputs stay where they were, every failure counted."""
    box = dict(v_min_v=170.0, v_max_v=171.0)
    env = MicrogridVectorEnv(num_envs=2, scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    policy = batched_koopman_dmpc_policy(**box)
    policy.reset(make_context(env), n_envs=2)
    for _ in range(10):
        last = policy.act_batch(obs)
        obs, *_ = env.step(last)
    assert policy.total_failures == 0 and (policy.last_n_active >= 1).all()
    policy.max_iter, policy.warm_start = 0, False
    for k in range(15):
        act = policy.act_batch(obs)
        np.testing.assert_array_equal(act, last)
        obs, *_ = env.step(act)
    np.testing.assert_array_equal(policy.n_failures, np.full((2, 5), 15))
    assert policy.total_failures == 150 and set(policy.status_names().ravel()) == {"maximum iterations reached"}


def test_a_hessian_that_is_not_positive_definite_fails_every_solve_and_leaves_droop():
    """Q = R = S = 0: nothing to minimise over the inputs; each solve fails, the input stays 0."""
    zero = dict(q_weight=0.0, r_weight=0.0, s_weight=0.0)
    policy = batched_koopman_dmpc_policy(preset="stressed", **zero)
    tr = rollout(policy, scenario="load_step", preset="stressed")
    assert policy.total_failures == 5 * 100
    assert set(policy.status_names().ravel()) == {"hessian not positive definite"}
    assert np.all(tr.u == 0.0)
    np.testing.assert_array_equal(tr.v, rollout(droop_policy(), scenario="load_step", preset="stressed").v)


def test_reset_rows_starts_a_new_episode_in_those_rows_under_autoreset():
    """load_step is the same episode every time: after the vector env's autoreset, the rows
    reset through reset_rows repeat their first episode's actions exactly; a row left with its
    old disturbance estimate and input does not."""
    env = MicrogridVectorEnv(num_envs=2, scenario="load_step", preset="stressed", max_cycles=20)
    obs, _ = env.reset(seed=0)
    policy = batched_koopman_dmpc_policy(preset="stressed")
    policy.reset(make_context(env), n_envs=2)
    actions, ended = [], np.zeros(2, dtype=bool)
    for _ in range(42):
        a = policy.act_batch(obs)
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        policy.reset_rows(ended & np.array([True, False]))  # autoreset by this step; row 1 is never reset
        ended = term | trunc
    first, second = np.array(actions[:20]), np.array(actions[21:41])
    np.testing.assert_array_equal(second[:, 0], first[:, 0])
    assert np.abs(second[:, 1] - first[:, 1]).max() > 1e-4


def test_tripped_inverters_are_not_computed_and_act_zero():
    env = MicrogridVectorEnv(num_envs=1, scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    policy = batched_koopman_dmpc_policy()
    policy.reset(make_context(env))
    o = obs.reshape(1, 5, OBS_DIM).copy()
    o[0, 3] = 0.0
    o[0, 3, OBS_FIELDS.index("degree")] = -1.0
    act = policy.act_batch(o)
    assert act[0, 3] == 0.0 and policy.last_status[0, 3] == OFF and policy.n_failures.sum() == 0
    assert policy.status_names()[0, 3] == "off"


def test_bad_arguments_name_what_is_wrong():
    env = parallel_env(scenario="load_step")
    env.reset(seed=0)
    policy = batched_koopman_dmpc_policy()
    with pytest.raises(RuntimeError, match=r"call reset\(context, n_envs\) before act_batch"):
        policy.act_batch(np.zeros((1, 5 * OBS_DIM), np.float32))
    with pytest.raises(ValueError, match=r"expected n_envs as an integer >= 1 but found 0"):
        policy.reset(make_context(env), n_envs=0)
    policy.reset(make_context(env), n_envs=2)
    with pytest.raises(ValueError, match=rf"expected observations of shape \(2, 5, {OBS_DIM}\) or \(2, {5 * OBS_DIM}\) but found \(3, {5 * OBS_DIM}\)"):
        policy.act_batch(np.zeros((3, 5 * OBS_DIM), np.float32))
    with pytest.raises(ValueError, match=r"act\(\) on an observation dict needs reset\(context, n_envs=1\)"):
        policy.act({})
    with pytest.raises(ValueError, match=r"formulation='ofset_free'.*did you mean 'offset_free'"):
        batched_koopman_dmpc_policy(formulation="ofset_free")
    with pytest.raises(ValueError, match=r"horizon=0: expected an integer >= 1"):
        batched_koopman_dmpc_policy(horizon=0)
    with pytest.raises(ValueError, match=r"tol=0: expected a finite number > 0"):
        batched_koopman_dmpc_policy(tol=0)
    with pytest.raises(ValueError, match=r"max_iter=-1: expected an integer >= 0 or None"):
        batched_koopman_dmpc_policy(max_iter=-1)
    bundle = load_bundle("paper")
    short = type(bundle)(**{**bundle.__dict__, "models": bundle.models[:4]})
    with pytest.raises(ValueError, match="the Koopman bundle has 4 models but the env has 5 inverters"):
        BatchedKoopmanDmpc(short).reset(make_context(env))


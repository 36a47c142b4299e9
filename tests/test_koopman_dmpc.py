"""Koopman-DMPC held to its closed-loop behaviour, its locality, its failure path and its model files.

Closed-loop figures last measured (H_p = 3, offset_free, worst |V - V_ref| at t = 10 s): paper
preset 0.019 / 0.038 / 0.036 % (load_step / line_switch / comm_change), stressed 0.207 / 0.207 /
0.225 %; at t = 5 s of line_switch (5 s after the t = 0 opening of B4 and B17) 0.037 % and
0.257 %; the paper formulation leaves 0.23-0.25 % and about 4 %; droop alone 0.29 % above V_ref
(paper) and 1.2-4.8 % below it (stressed).
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest

from baselines.droop import droop_policy
from baselines.edmd import ModelFormatError
from baselines.koopman import bundle_filename, load_bundle
from baselines.koopman_dmpc import KoopmanMpcController, koopman_dmpc_policy, scalar_lift
from baselines.observables import get_observables
from baselines.qp import CondensedMpcQp, QpResult
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import DistributedPolicy, make_context, rollout
from mg_envs.sim.observation import OBS_DIM

SCENARIOS = ("load_step", "line_switch", "comm_change")
#: Worst |V - V_ref| / V_ref allowed 5 s after the event (t = 10 s).
SETTLED_FRAC = {"paper": 0.001, "stressed": 0.005}

_runs: dict[tuple, object] = {}


def run(policy_name: str, scenario: str, preset: str, formulation: str = "offset_free"):
    """One rollout per (policy, scenario, preset, formulation), shared by the tests below."""
    key = (policy_name, scenario, preset, formulation)
    if key not in _runs:
        if policy_name == "droop":
            policy = droop_policy()
        else:
            policy = koopman_dmpc_policy(preset=preset, horizon=3, formulation=formulation)
        _runs[key] = rollout(policy, scenario=scenario, preset=preset)
    return _runs[key]


def deviation_frac(tr) -> np.ndarray:
    return (tr.v - tr.v_ref_v) / tr.v_ref_v


# --- closed loop ------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_restores_every_voltage_within_5_s_of_the_event_and_stays_in_the_band(scenario, preset):
    tr = run("kdmpc", scenario, preset)
    assert tr.failure is None
    assert tr.event_times_s == [pytest.approx(5.0)]
    dev = np.abs(deviation_frac(tr))
    assert tr.t_s[-1] == pytest.approx(10.0)
    assert dev[-1].max() < SETTLED_FRAC[preset], f"worst deviation at t = 10 s: {100 * dev[-1].max():.3f} %"
    assert dev.max() < 0.05, f"left the 0.95-1.05 V_ref band: {100 * dev.max():.2f} %"


@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_line_switch_settles_after_the_opening_at_t_0_too(preset):
    """line_switch opens B4 and B17 at t = 0 (with the flat start): 5 s later, just before they
    close again, every voltage is back within the same bound."""
    tr = run("kdmpc", "line_switch", preset)
    assert tr.events[0][0] == 0.0 and "opened" in tr.events[0][1]
    k = int(np.argmin(np.abs(tr.t_s - 5.0)))
    assert tr.t_s[k] == pytest.approx(5.0)
    dev = np.abs(deviation_frac(tr))[k]
    assert dev.max() < SETTLED_FRAC[preset], f"worst deviation at t = 5 s: {100 * dev.max():.3f} %"


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_droop_alone_stays_about_0_3_percent_off_on_the_paper_preset(scenario):
    dev = np.abs(deviation_frac(run("droop", scenario, "paper")))
    assert 0.001 < dev.max() < 0.005


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_droop_alone_sits_1_to_5_percent_below_v_ref_on_the_stressed_preset(scenario):
    # At t = 10 s every scenario has all loads on and all lines closed.
    # (With B4 and B17 open, line_switch's first 5 s take inverter 4 to 5.3 % below V_ref.)
    dev = deviation_frac(run("droop", scenario, "stressed"))[-1]
    assert np.all((-0.05 < dev) & (dev < -0.01)), dev


def test_the_controller_beats_droop_alone_on_the_stressed_preset():
    for scenario in SCENARIOS:
        kd = np.abs(deviation_frac(run("kdmpc", scenario, "stressed"))[-1]).max()
        droop = np.abs(deviation_frac(run("droop", scenario, "stressed"))[-1]).max()
        assert kd < droop / 10


@pytest.mark.parametrize("scenario", ["load_step", "comm_change"])
def test_the_paper_formulation_leaves_a_larger_steady_offset_on_the_stressed_preset(scenario):
    paper = np.abs(deviation_frac(run("kdmpc", scenario, "stressed", "paper"))[-1]).max()
    offset_free = np.abs(deviation_frac(run("kdmpc", scenario, "stressed", "offset_free"))[-1]).max()
    assert paper > 5 * offset_free  # measured 4.04-4.17 % against 0.21-0.23 % (docs/baselines.md)
    assert paper > 0.01


# --- locality ---------------------------------------------------------------------------------

def test_an_action_does_not_depend_on_a_non_neighbours_observation():
    env = parallel_env(scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    context = make_context(env)
    honest, fooled = koopman_dmpc_policy(horizon=3), koopman_dmpc_policy(horizon=3)
    honest.reset(context)
    fooled.reset(context)
    agents = context.agents
    i = 0
    strangers = [j for j in range(len(agents)) if j != i and context.adjacency[i, j] == 0]
    assert strangers, "inverter_1 needs a non-neighbour in graph L1"
    rng = np.random.default_rng(0)
    n_steps = 0
    while env.agents:
        forged = dict(obs)
        for j in strangers:
            fake = obs[agents[j]].copy()  # a plausible state: every field but the degree moved
            fake[:8] += rng.uniform(-0.05, 0.05, 8).astype(np.float32)
            forged[agents[j]] = fake
        a_honest, a_fooled = honest.act(obs), fooled.act(forged)
        for j, agent in enumerate(agents):
            if j not in strangers:
                assert a_honest[agent][0] == a_fooled[agent][0], (agent, n_steps)
        obs, *_ = env.step(a_honest)
        n_steps += 1
    assert n_steps == 100
    assert any(fooled.locals[j].u_v != honest.locals[j].u_v for j in strangers)  # the forgery mattered


def test_each_local_controller_receives_only_its_own_observation():
    env = parallel_env(scenario="comm_change", preset="paper")
    obs, _ = env.reset(seed=0)
    policy = koopman_dmpc_policy(horizon=3)
    policy.reset(make_context(env))
    received: list[list[np.ndarray]] = [[] for _ in policy.agents]
    for i, ctrl in enumerate(policy.locals):
        inner = ctrl.act
        ctrl.act = lambda o, i=i, inner=inner: (received[i].append(np.array(o)), inner(o))[1]
    sent = []
    for _ in range(10):
        sent.append({a: np.array(o) for a, o in obs.items()})
        obs, *_ = env.step(policy.act(obs))
    for i, agent in enumerate(policy.agents):
        assert len(received[i]) == 10
        for step, o in enumerate(received[i]):
            assert np.array_equal(o, sent[step][agent])
            assert o.shape == (OBS_DIM,)


# --- the lean cycle against a plain reference -----------------------------------------------------

class PlainKoopmanMpc:
    """One inverter's Koopman MPC written the plain way, as the reference for the lean controller.

    Decodes with ``ObservationSpec.decode``, lifts with the model's ``Observables``, builds the
    predictions by stepping ``A`` forward (``V_k = C_0 A^k psi + sum_j C_0 A^(k-1-j) B u_j``),
    assembles ``P``, ``q``, ``l``, ``u`` densely from the cost each step and hands them to osqp's
    public ``update`` / ``solve`` with the controller's settings (Q = 1, R = 5, S = 0.2, slack
    weight 1e4, box 0.95-1.05 V_ref, tolerances 1e-7, warm start, no polishing). Offset-free:
    the input term is u_k - u_{k-1} and the [V, Vbar] error of the last one-step prediction is
    added to every prediction; paper: the input term is u_k and there is no estimate.
    """

    Q, R, S, W_SLACK = 1.0, 5.0, 0.2, 1e4

    def __init__(self, model, horizon: int, formulation: str):
        self.model, self.h, self.offset_free = model, horizon, formulation == "offset_free"

    def reset(self, context, index: int) -> None:
        import osqp
        import scipy.sparse as sp

        m, h = self.model, self.h
        self.spec, self.i = context.obs_spec, index
        self.v_ref, self.u_max = float(context.v_ref_v[index]), float(context.u_max_v[index])
        self.degree = float(context.adjacency[index].sum())
        a, b, c = m.A_, m.B_[:, 0], m.C_[:2]
        powers = [np.linalg.matrix_power(a, k) for k in range(h + 1)]
        self.phi = np.array([c @ powers[k + 1] for k in range(h)])  # (h, 2, n): [V, Vbar]_(k+1) from psi
        self.gamma = np.zeros((h, 2, h))  # [V, Vbar]_(k+1) from u_j, j <= k
        for k in range(h):
            for j in range(k + 1):
                self.gamma[k, :, j] = c @ powers[k - j] @ b
        self.e = np.eye(h) - (np.eye(h, k=-1) if self.offset_free else 0.0)
        gv = self.gamma[:, 0]
        eye, zero = np.eye(h), np.zeros((h, h))
        a_con = np.block([[eye, zero], [gv, eye], [gv, -eye], [zero, eye]])
        self.v_lo, self.v_hi = 0.95 * self.v_ref, 1.05 * self.v_ref
        self.prob = osqp.OSQP()
        self.prob.setup(sp.triu(sp.csc_matrix(self.hessian()), format="csc"), np.zeros(2 * h),
                        sp.csc_matrix(a_con), *self.bounds(np.full(h, self.v_ref)), verbose=False,
                        warm_starting=True, polishing=False, eps_abs=1e-7, eps_rel=1e-7)
        self.u, self.off, self.predicted, self.psi = 0.0, np.zeros(2), None, None

    def hessian(self) -> np.ndarray:
        gv, gd = self.gamma[:, 0], self.gamma[:, 0] - self.gamma[:, 1]
        p_uu = 2 * (self.Q * gv.T @ gv + self.R * self.e.T @ self.e + self.S * self.degree**2 * gd.T @ gd)
        h = self.h
        return np.block([[p_uu, np.zeros((h, h))], [np.zeros((h, h)), 2 * self.W_SLACK * np.eye(h)]])

    def bounds(self, v_free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, inf = self.h, np.full(self.h, np.inf)
        lower = np.concatenate([np.full(h, -self.u_max), self.v_lo - v_free, -inf, np.zeros(h)])
        upper = np.concatenate([np.full(h, self.u_max), inf, self.v_hi - v_free, inf])
        return lower, upper

    def solve(self, offset_n: np.ndarray) -> float:
        """Solve at the current psi with per-step neighbour offsets (h,); apply u_0; return the action."""
        h, gv, gn = self.h, self.gamma[:, 0], self.gamma[:, 1]
        v_free = self.phi[:, 0] @ self.psi + self.off[0]
        vbar_free = self.phi[:, 1] @ self.psi + offset_n
        e0 = np.zeros(h)
        e0[0] = self.u_before if self.offset_free else 0.0
        q_u = 2 * (self.Q * gv.T @ (v_free - self.v_ref) - self.R * self.e.T @ e0
                   + self.S * self.degree**2 * (gv - gn).T @ (v_free - vbar_free))
        self.prob.update(q=np.concatenate([q_u, np.zeros(h)]), l=self.bounds(v_free)[0], u=self.bounds(v_free)[1])
        res = self.prob.solve(raise_error=False)
        assert res.info.status == "solved", res.info.status
        self.plan_u = res.x[:h].copy()
        self.u = min(max(res.x[0], -self.u_max), self.u_max)
        c = self.model.C_[:2]
        self.predicted = c @ (self.model.A_ @ self.psi + self.model.B_[:, 0] * self.u)
        return self.u / self.u_max

    def act(self, observation) -> float:
        x = self.spec.decode(observation, self.i)
        if x["degree"] != self.degree:
            self.degree = float(x["degree"])
            self.prob.update(Px=sp_triu_data(self.hessian()))
        state = np.array([x["v"], x["v_nbr"]])
        self.psi = self.model.observables(state)
        if self.offset_free and self.predicted is not None:
            self.off = state - self.predicted
        self.u_before = self.u
        return self.solve(np.full(self.h, self.off[1]))

    def plan(self) -> np.ndarray:
        return self.phi[:, 0] @ self.psi + self.gamma[:, 0] @ self.plan_u + self.off[0]

    def refine(self, neighbour_plans) -> float:
        if not neighbour_plans:
            return self.u / self.u_max
        model_nbr = self.phi[:, 1] @ self.psi + self.gamma[:, 1] @ self.plan_u
        return self.solve(np.mean(neighbour_plans, axis=0) - model_nbr)


def sp_triu_data(p: np.ndarray) -> np.ndarray:
    import scipy.sparse as sp

    return sp.triu(sp.csc_matrix(p), format="csc").data


def plain_policy(preset: str, horizon: int, formulation: str, exchange_rounds: int) -> DistributedPolicy:
    models = iter(load_bundle(preset).models)
    return DistributedPolicy("plain", lambda: PlainKoopmanMpc(next(models), horizon, formulation),
                             exchange_rounds=exchange_rounds)


@pytest.mark.parametrize("horizon, exchange_rounds, formulation",
                         [(3, 0, "offset_free"), (10, 0, "offset_free"), (3, 1, "offset_free"),
                          (10, 1, "offset_free"), (3, 0, "paper")])
@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_lean_cycle_acts_like_the_plain_formulation(scenario, preset, horizon, exchange_rounds, formulation):
    """The controller's precomputed affine maps, scalar lift and osqp's low-level calls change
    nothing but rounding: every action of the episode equals the plain reference's to 1e-6 of
    u_max (measured: at most one float32 step, 6e-8, in the normalised action)."""
    lean = rollout(koopman_dmpc_policy(preset=preset, horizon=horizon, formulation=formulation,
                                       exchange_rounds=exchange_rounds), scenario=scenario, preset=preset)
    plain = rollout(plain_policy(preset, horizon, formulation, exchange_rounds), scenario=scenario, preset=preset)
    assert lean.actions.shape == (100, 5)
    assert np.abs(lean.actions).max() > 1e-3  # the controller did act (the paper formulation least: 4e-3)
    np.testing.assert_allclose(lean.actions, plain.actions, rtol=0, atol=1e-6)


@pytest.mark.parametrize("exchange_rounds", [0, 1])
def test_the_plain_path_option_gives_the_same_episode(exchange_rounds):
    """fast_path=False (the checked solve through osqp's public wrapper, which the benchmark
    times against the lean cycle) acts like the default."""
    kw = dict(preset="stressed", horizon=10, exchange_rounds=exchange_rounds)
    lean = rollout(koopman_dmpc_policy(**kw), scenario="comm_change", preset="stressed")
    plain_policy_ = koopman_dmpc_policy(fast_path=False, **kw)
    plain = rollout(plain_policy_, scenario="comm_change", preset="stressed")
    assert not plain_policy_.locals[0].fast_path and plain_policy_.n_failures == 0
    np.testing.assert_allclose(lean.actions, plain.actions, rtol=0, atol=1e-6)


def test_solve_fast_equals_the_checked_solve_on_a_closed_loop_sequence():
    """The two entry points of the QP, each on its own (equally warm-started) problem, on a
    closed-loop sequence of states (V_1 and V_2 of a stressed load step as V_i and Vbar) with
    changing disturbance estimates: the same iterations and inputs to 1e-9 V."""
    tr = run("kdmpc", "load_step", "stressed")
    ctrl = KoopmanMpcController(load_bundle("stressed").models[0], 10)
    env = parallel_env(scenario="load_step", preset="stressed")
    env.reset(seed=0)
    ctrl.reset(make_context(env), 0)
    checked = ctrl.qp
    ctrl.reset(make_context(env), 0)
    fast = ctrl.qp
    worst, u_prev = 0.0, 0.0
    for k in range(1, 101):
        psi = ctrl.model.observables(np.array([tr.v[k, 0], tr.v[k, 1]]))
        offset, offset_n = 0.3 * np.sin(k / 7), -0.2 * np.cos(k / 5)
        a = checked.solve(psi, ctrl.v_ref, u_prev, offset=offset, offset_n=offset_n)
        b = fast.solve_fast(psi.tolist(), ctrl.v_ref, u_prev, offset, offset_n)
        assert a.ok and b.ok and a.iterations == b.iterations
        worst = max(worst, float(np.abs(a.u - b.u).max()))
        u_prev = float(a.u[0])
    assert worst < 1e-9


# --- solver failures --------------------------------------------------------------------------

def _failing_solve(self, psi0, v_ref, u_prev, offset=0.0, u_target=0.0, offset_n=0.0):
    return QpResult(np.full(self.horizon, np.nan), "maximum iterations reached", False, 0.0, 4000)


def _failing_solve_fast(self, psi0, v_ref, u_prev, offset=0.0, offset_n=0.0, u_target=0.0):
    return _failing_solve(self, psi0, v_ref, u_prev)


def fail_every_solve(monkeypatch) -> None:
    monkeypatch.setattr(CondensedMpcQp, "solve", _failing_solve)
    monkeypatch.setattr(CondensedMpcQp, "solve_fast", _failing_solve_fast)


def test_a_solver_that_always_fails_holds_zero_input_and_equals_droop(monkeypatch):
    fail_every_solve(monkeypatch)
    policy = koopman_dmpc_policy(horizon=3)
    tr = rollout(policy, scenario="load_step", preset="stressed")
    assert policy.n_failures == 5 * 100
    assert np.all(tr.u == 0.0)
    np.testing.assert_array_equal(tr.v, run("droop", "load_step", "stressed").v)


def test_a_failed_solve_holds_the_last_input_and_is_counted(monkeypatch):
    env = parallel_env(scenario="load_step", preset="stressed")
    obs, _ = env.reset(seed=0)
    policy = koopman_dmpc_policy(preset="stressed", horizon=3)
    policy.reset(make_context(env))
    for _ in range(30):
        last = policy.act(obs)
        obs, *_ = env.step(last)
    assert policy.n_failures == 0
    assert any(abs(a[0]) > 0.01 for a in last.values())
    fail_every_solve(monkeypatch)
    n = 0
    while env.agents:
        act = policy.act(obs)
        assert act == last
        obs, *_ = env.step(act)
        n += 1
    assert policy.n_failures == 5 * n == 5 * 70
    assert [c.n_failures for c in policy.locals] == [70] * 5


def test_non_finite_observation_is_a_counted_failure_not_a_crash():
    env = parallel_env(scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    policy = koopman_dmpc_policy(horizon=3)
    policy.reset(make_context(env))
    first = policy.act(obs)
    bad = dict(obs, inverter_2=np.full(OBS_DIM, np.nan, dtype=np.float32))
    second = policy.act(bad)
    assert second["inverter_2"] == first["inverter_2"]
    assert policy.locals[1].n_failures == 1 and policy.n_failures == 1


# --- the fast lift and the arguments ------------------------------------------------------------

@pytest.mark.parametrize("name", ["paper", "paper+const", "rich"])
def test_the_scalar_lift_equals_the_observables(name):
    obs = get_observables(name)
    lift = scalar_lift(obs)
    for v, vbar in [(169.71, 168.2), (0.5, 120.0), (171.3, 171.3)]:
        np.testing.assert_array_equal(lift(v, vbar), obs(np.array([v, vbar])))


def test_bad_arguments_name_what_is_wrong():
    model = load_bundle("paper").models[0]
    with pytest.raises(ValueError, match=r"formulation='ofset_free'.*did you mean 'offset_free'"):
        KoopmanMpcController(model, formulation="ofset_free")
    with pytest.raises(ValueError, match=r"disturbance_gain=0: expected a value in \(0, 1\]"):
        koopman_dmpc_policy(disturbance_gain=0)
    with pytest.raises(TypeError, match="r_wieght"):
        koopman_dmpc_policy(r_wieght=1.0)
    with pytest.raises(ValueError, match=r"fast_path='no': expected True or False"):
        koopman_dmpc_policy(fast_path="no")


# --- bundle files -------------------------------------------------------------------------------

def shipped_bundle_dict(preset: str = "paper", observables: str = "paper+const") -> dict:
    path = resources.files("baselines") / "data" / bundle_filename(preset, observables)
    return json.loads(path.read_text())


def write(tmp_path, data: dict) -> str:
    path = tmp_path / "bundle.json"
    path.write_text(json.dumps(data))
    return str(path)


def test_the_shipped_bundle_round_trips_through_a_file(tmp_path):
    bundle = load_bundle(write(tmp_path, shipped_bundle_dict()))
    shipped = load_bundle("paper")
    for a, b in zip(bundle.models, shipped.models):
        np.testing.assert_array_equal(a.A_, b.A_)


def test_a_matrix_of_the_wrong_shape_is_rejected_on_load(tmp_path):
    data = shipped_bundle_dict()
    data["models"][2]["A"] = [row[:4] for row in data["models"][2]["A"][:4]]
    with pytest.raises(ModelFormatError,
                       match=r"models\[2\] \(inverter_3\).*expected A of shape \(5, 5\).*found \(4, 4\)"):
        load_bundle(write(tmp_path, data))


def test_a_nan_in_a_matrix_is_rejected_on_load(tmp_path):
    data = shipped_bundle_dict()
    data["models"][0]["B"][1][0] = float("nan")
    with pytest.raises(ModelFormatError, match=r"models\[0\] \(inverter_1\).*B contains non-finite values"):
        load_bundle(write(tmp_path, data))


def test_a_wrong_format_version_is_rejected_on_load(tmp_path):
    data = dict(shipped_bundle_dict(), format_version=99)
    with pytest.raises(ModelFormatError, match=r"format_version 99; this mg-envs reads 1.*python -m baselines.koopman"):
        load_bundle(write(tmp_path, data))


def test_a_file_that_is_not_json_is_rejected_on_load(tmp_path):
    path = tmp_path / "bundle.json"
    path.write_text("{not json")
    with pytest.raises(ModelFormatError, match="not valid JSON"):
        load_bundle(str(path))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_bundle(str(tmp_path / "missing.json"))


def test_a_bundle_with_too_few_models_for_the_env_is_rejected_at_reset(tmp_path):
    data = shipped_bundle_dict()
    data["models"] = data["models"][:4]
    policy = koopman_dmpc_policy(write(tmp_path, data))
    with pytest.raises(ValueError, match="the Koopman bundle has 4 models but the env has 5 inverters"):
        rollout(policy, scenario="load_step", preset="paper")


def test_a_bundle_identified_at_another_period_is_rejected_at_reset(tmp_path):
    data = dict(shipped_bundle_dict(), control_period_s=0.05)
    policy = koopman_dmpc_policy(write(tmp_path, data))
    with pytest.raises(ValueError, match=r"identified at T_s = 0.05 s but the scenario runs at 0.1 s"):
        rollout(policy, scenario="load_step", preset="paper")


def test_the_docs_carry_the_timing_table_of_the_results_file():
    """docs/performance.md and docs/baselines.md hold what bench_dmpc.py writes from
    benchmarks/results_dmpc.json (rerun ``bench_dmpc.py --docs-from`` after a new run)."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_dmpc", root / "benchmarks" / "bench_dmpc.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    results = json.loads((root / "benchmarks" / "results_dmpc.json").read_text())
    assert bench.write_docs(results, check=True) == []
    assert {r["horizon"] for r in results["results"]} >= {3, 10}

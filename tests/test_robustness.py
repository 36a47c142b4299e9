"""Bad input never hangs, crashes or corrupts; numerical safety; controllers fall back and count.

One regression test per class of failure found by probing the env as a careless user, a fuzzer
and a long training job would, plus property-based tests (hypothesis, fixed derandomized budget)
over the actions of every face.
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import mg_envs
import mg_envs.sim.core as core_module
import mg_envs.sim.rows as rows_module
import mg_envs.sim.row_substeps as row_substeps
from mg_envs import microgrid_v0
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ActionError, GridError, PresetError
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.validate import MAX_SUBSTEPS
from mg_envs.envs.vector_env import MicrogridVectorEnv

AGENTS = [f"inverter_{k}" for k in range(1, 6)]
DATA = Path(mg_envs.__file__).parent / "data"
BUDGET = settings(max_examples=120, derandomize=True, deadline=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def zeros(agents=AGENTS):
    return {a: np.zeros(1, np.float32) for a in agents}


def same_state(a: MicrogridCore, b: MicrogridCore) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True)
               for k in ("v", "omega", "p", "q", "zr", "zi", "u", "u_prev", "steps", "clip_total"))


# --------------------------------------------------------------------------- actions that are not numbers
NOT_NUMBERS = ["0.5", b"0.5", True, np.True_, 1 + 2j, np.complex64(1.0), datetime.datetime(2026, 1, 1),
               datetime.timedelta(seconds=1), object(), None, ["0.5"], [True], np.array(["x"]), {"a": 1}]


@pytest.mark.parametrize("bad", NOT_NUMBERS, ids=lambda v: type(v).__name__)
def test_parallel_refuses_a_non_number_naming_the_agent_and_changes_nothing(bad):
    env = microgrid_v0.parallel_env(scenario="load_step", preset="stressed")
    env.reset(seed=0)
    env.step(zeros())
    ref = microgrid_v0.parallel_env(scenario="load_step", preset="stressed")
    ref.reset(seed=0)
    ref.step(zeros())
    acts = zeros()
    acts["inverter_3"] = bad
    with pytest.raises(ActionError, match=r"action for agent 'inverter_3' is .*; expected a finite number in \[-1, 1\]"):
        env.step(acts)
    assert same_state(env.core, ref.core)
    obs, *_ = env.step(zeros())
    ref_obs, *_ = ref.step(zeros())
    assert all(np.array_equal(obs[a], ref_obs[a]) for a in AGENTS)


@pytest.mark.parametrize("bad", ["0.5", True, 1 + 2j, datetime.datetime(2026, 1, 1), object()],
                         ids=lambda v: type(v).__name__)
def test_gym_and_vector_refuse_a_non_number_naming_row_and_agent(bad):
    env = MicrogridEnv()
    env.reset(seed=0)
    joint = np.zeros(5, dtype=object)
    joint[3] = bad
    with pytest.raises(ActionError, match=r"action for agent 'inverter_4' is .*expected a finite number"):
        env.step(joint)
    with pytest.raises(ActionError, match=r"actions=.*: expected a real array of shape \(5,\)"):
        env.step(bad)
    vec = MicrogridVectorEnv(3)
    vec.reset(seed=0)
    before = copy.deepcopy(vec.core.v)
    a = np.zeros((3, 5), dtype=object)
    a[1, 4] = bad
    with pytest.raises(ActionError, match=r"action for row 1, agent 'inverter_5' is .*expected a finite number"):
        vec.step(a)
    assert np.array_equal(vec.core.v, before) and vec.core.steps.tolist() == [0, 0, 0]


def test_typed_arrays_of_strings_bools_and_complex_are_refused():
    env = MicrogridEnv()
    env.reset(seed=0)
    for arr in (np.array(["0.5"] * 5), np.ones(5, bool), np.ones(5, complex)):
        with pytest.raises(ActionError, match=r"action for agent 'inverter_1' is .*expected a finite number"):
            env.step(arr)
    core = MicrogridCore(2)
    core.reset_rows([0, 1], [0, 1])
    with pytest.raises(ActionError, match=r"action for row 0, agent 'inverter_1' is np.True_ \(a bool\)"):
        core.step(np.ones((2, 5), bool))
    assert core.steps.tolist() == [0, 0]


def test_integer_actions_are_numbers():
    env = microgrid_v0.parallel_env()
    env.reset(seed=0)
    ref = microgrid_v0.parallel_env()
    ref.reset(seed=0)
    acts = {a: (1 if a == "inverter_2" else np.int64(0)) for a in AGENTS}
    obs, *_ = env.step(acts)
    ref_acts = zeros()
    ref_acts["inverter_2"] = np.ones(1, np.float32)
    ref_obs, *_ = ref.step(ref_acts)
    assert all(np.array_equal(obs[a], ref_obs[a]) for a in AGENTS)


# --------------------------------------------------------------------------- property-based: any value as an action
ANY_VALUE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30), st.booleans(),
    st.text(max_size=4), st.complex_numbers(max_magnitude=10), st.none(),
    st.lists(st.floats(-3, 3), max_size=3), st.just(np.array([np.nan], np.float32)),
    st.floats(-5, 5).map(lambda x: np.array([x], np.float32)), st.floats(-5, 5).map(np.float64),
    # numpy counts timedelta64 as an integer; ints and longdoubles beyond the float64 range
    st.integers(-3, 3).map(np.timedelta64), st.integers(1000, 3000).map(lambda k: 2**k),
    st.sampled_from([np.longdouble("1e4000"), np.array([np.longdouble("-1e400")]), np.datetime64(1, "s")]),
)


def is_real(x) -> bool:
    """Whether ``x`` is a real number (or a list/array of them): what an env may accept as actions."""
    if isinstance(x, (bool, np.bool_, np.timedelta64, np.datetime64)):
        return False
    if isinstance(x, (int, float, np.integer, np.floating)):
        try:
            return math.isfinite(float(x))  # and within the float64 range
        except OverflowError:
            return False
    if isinstance(x, np.ndarray):
        return x.dtype.kind in "iuf" and all(is_real(y) for y in x.reshape(-1).tolist())
    return isinstance(x, list) and all(is_real(y) for y in x)


def shape(x):
    try:
        return np.shape(x)
    except ValueError:  # ragged
        return None


def valid_agent_action(x) -> bool:
    """What a PettingZoo agent's action must be accepted as: a finite real of shape () or (1,)."""
    return is_real(x) and shape(x) in ((), (1,))


@BUDGET
@given(value=ANY_VALUE, agent=st.sampled_from(AGENTS))
def test_any_action_is_simulated_finitely_or_refused_without_a_state_change(value, agent):
    env = microgrid_v0.parallel_env(scenario="load_step", preset="stressed")
    env.reset(seed=0)
    acts = zeros()
    acts[agent] = value
    before = env.core.v.copy(), env.core.steps.copy(), env.core.clip_total.copy()
    try:
        obs, rewards, term, trunc, infos = env.step(acts)
    except ActionError as exc:
        assert not valid_agent_action(value)  # refusing a valid action would fail here: not everything is refused
        assert f"agent {agent!r}" in str(exc)
        assert np.array_equal(env.core.v, before[0]) and np.array_equal(env.core.steps, before[1])
        assert np.array_equal(env.core.clip_total, before[2])
        return
    assert valid_agent_action(value)  # accepted: a real number, never "0.5", True or a complex number
    x = float(np.asarray(value, dtype=float).reshape(-1)[0])
    assert np.isfinite(x)
    assert all(np.isfinite(o).all() for o in obs.values())
    assert infos[agent]["u"] == float(np.clip(x, -1, 1)) * env.core.u_max[AGENTS.index(agent)]
    assert infos[agent]["clipped"] == (abs(x) > 1.0)


@settings(max_examples=60, derandomize=True, deadline=None)
@given(actions=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.text(max_size=2),
                                  st.integers(-3, 3)), min_size=10, max_size=10))
def test_any_vector_action_is_simulated_or_refused_naming_row_and_agent(actions):
    vec = MicrogridVectorEnv(2)
    vec.reset(seed=0)
    a = np.array(actions, dtype=object).reshape(2, 5)
    try:
        obs, *_ = vec.step(a)
    except ActionError as exc:
        assert not is_real(actions)  # ten finite reals must be taken
        assert re.search(r"action for row [01], agent 'inverter_[1-5]'", str(exc))
        assert vec.core.steps.tolist() == [0, 0] and vec.core.clip_total.sum() == 0
        return
    assert is_real(actions) and np.isfinite(actions).all()
    assert np.isfinite(obs).all() and vec.core.steps.tolist() == [1, 1]


@settings(max_examples=60, derandomize=True, deadline=None)
@given(value=st.one_of(ANY_VALUE, st.lists(ANY_VALUE, min_size=5, max_size=5)))
def test_any_gymnasium_action_is_simulated_or_refused_without_a_state_change(value):
    env = MicrogridEnv()
    env.reset(seed=0)
    try:
        obs, reward, terminated, truncated, info = env.step(value)
    except ActionError:
        assert not (is_real(value) and shape(value) == (5,))  # five finite reals must be taken
        assert env.core.steps.tolist() == [0] and env.core.clip_total.sum() == 0
        return
    assert is_real(value) and np.isfinite(obs).all() and np.isfinite(reward) and env.core.steps.tolist() == [1]


@settings(max_examples=40, derandomize=True, deadline=None)
@given(values=st.lists(ANY_VALUE, min_size=5, max_size=5))
def test_any_aec_action_is_taken_or_refused_at_its_own_step(values):
    aec = microgrid_v0.env(scenario="load_step")
    aec.reset(seed=0)
    for value in values:
        agent = aec.agent_selection
        try:
            aec.step(value)
        except ActionError as exc:
            assert not valid_agent_action(value)
            assert f"agent {agent!r}" in str(exc) and aec.agent_selection == agent
            aec.step(np.zeros(1, np.float32))  # the same agent acts again, validly
        else:
            assert valid_agent_action(value)
    assert aec.unwrapped.core.steps.tolist() == [1] and aec.agent_selection == "inverter_1"
    assert np.isfinite(aec.last()[0]).all()


# --------------------------------------------------------------------------- the AEC form
def test_aec_refuses_a_nan_at_the_step_that_gives_it_and_goes_on():
    aec = microgrid_v0.env(scenario="load_step")
    aec.reset(seed=0)
    assert aec.agent_selection == "inverter_1"
    aec.step(np.zeros(1, np.float32))
    assert aec.agent_selection == "inverter_2"
    with pytest.raises(ActionError, match=r"action for agent 'inverter_2' is np.float64\(nan\)"):
        aec.step(np.array([np.nan], np.float32))
    with pytest.raises(ActionError, match=r"action for agent 'inverter_2' is '0.5' \(a str\)"):
        aec.step("0.5")
    assert aec.agent_selection == "inverter_2"  # nothing stored, nobody moved on
    for _ in range(4):
        aec.step(np.zeros(1, np.float32))
    assert aec.agent_selection == "inverter_1"
    par = microgrid_v0.parallel_env(scenario="load_step")
    par.reset(seed=0)
    par_obs, *_ = par.step(zeros())
    obs, *_ = aec.last()
    assert np.array_equal(obs, par_obs["inverter_1"])
    assert aec.unwrapped.core.steps.tolist() == [1]


# --------------------------------------------------------------------------- seeds: all rows or none
def test_vector_reset_checks_every_seed_before_redrawing_any_row():
    vec = MicrogridVectorEnv(3, scenario="random_train")
    obs0, _ = vec.reset(seed=7)
    compiled = [id(c) for c in vec.core.compiled]
    rngs = [r.bit_generator.state for r in vec.core.rngs]
    for bad, row in (([20, 21, -1], 2), ([20, True, 3], 1), ([1.5, 2, 3], 0), (["3", 1, 2], 0)):
        with pytest.raises(ValueError, match=rf"reset\(seed=\[...\]\) for row {row}: seed=.*expected None or an integer >= 0"):
            vec.reset(seed=bad)
        assert [id(c) for c in vec.core.compiled] == compiled and [r.bit_generator.state for r in vec.core.rngs] == rngs
    for bad in (-1, 2.5, True, "0"):
        with pytest.raises(ValueError, match=r"reset\(seed=...\): seed=.*expected None or an integer >= 0"):
            vec.reset(seed=bad)
    with pytest.raises(ValueError, match=r"expected 3 seeds \(one per row\) but found 2"):
        vec.reset(seed=[1, 2])
    for _ in range(250):  # through the scenarios' events and autoresets: no KeyError
        obs, *_ = vec.step(np.zeros((3, 5)))
    ref = MicrogridVectorEnv(3, scenario="random_train")
    ref.reset(seed=7)
    for _ in range(250):
        ref_obs, *_ = ref.step(np.zeros((3, 5)))
    assert np.array_equal(obs, ref_obs)


def test_single_env_reset_refuses_a_bad_seed_by_name():
    env = microgrid_v0.parallel_env()
    with pytest.raises(ValueError, match=r"seed=-3; expected None or an integer >= 0"):
        env.reset(seed=-3)
    with pytest.raises(ValueError, match=r"seed=True; expected None or an integer >= 0"):
        env.reset(seed=True)


# --------------------------------------------------------------------------- a step that fails mid-way
def test_a_step_that_fails_mid_way_counts_no_clipped_action(monkeypatch):
    env = microgrid_v0.parallel_env(scenario="load_step")
    env.reset(seed=0)
    for _ in range(50):  # the load step fires at the start of the next step
        env.step(zeros())

    def broken(*args, **kwargs):
        raise RuntimeError("event failed")

    monkeypatch.setattr(rows_module, "apply_event", broken)  # the events fire in sim.rows
    acts = zeros()
    acts["inverter_1"] = np.array([5.0], np.float32)
    with pytest.raises(RuntimeError, match="event failed"):
        env.step(acts)
    assert env.core.clip_total.sum() == 0 and env.core.steps.tolist() == [50]


def test_a_nan_among_clipped_actions_counts_nothing():
    vec = MicrogridVectorEnv(2)
    vec.reset(seed=0)
    a = np.full((2, 5), 3.0)
    a[1, 2] = np.nan
    with pytest.raises(ActionError, match=r"row 1, agent 'inverter_3' is nan; expected a finite number"):
        vec.step(a)
    assert vec.core.clip_total.sum() == 0
    _, _, _, _, info = vec.step(np.full((2, 5), 3.0))
    assert info["clip_count"].tolist() == [[1] * 5] * 2


# --------------------------------------------------------------------------- refused at construction, not run
def test_a_preset_or_grid_that_needs_unbounded_substeps_is_refused_at_construction():
    with pytest.raises(PresetError, match=r"tau_s=1e-09; expected a number in \[1e-06, 1000\] s"):
        MicrogridCore(1, preset={"base": "stressed", "tau_s": 1e-9})
    with pytest.raises(ValueError, match=rf"too stiff to simulate.*at most {MAX_SUBSTEPS}.*tau_s"):
        MicrogridCore(1, preset={"base": "stressed", "tau_s": 1e-6})
    grid = json.loads((DATA / "grids" / "ieee14_paper.json").read_text())
    for line in grid["lines"]:
        line["l_mh"] = 1e-5
    with pytest.raises(ValueError, match=r"too stiff to simulate.*l_mh"):
        MicrogridCore(1, grid=grid, preset="stressed")
    for line in grid["lines"]:
        line["l_mh"] = 1e-9
    with pytest.raises(GridError, match=r"line B1 has l_mh=1e-09; expected an inductance in \[1e-06, 1e\+06\] mH"):
        MicrogridCore(1, grid=grid)
    with pytest.raises(ValueError, match=r"max_substep_s=1e-07: 1e\+06 RK4 substeps per control step"):
        MicrogridCore(1, max_substep_s=1e-7)


# --------------------------------------------------------------------------- the substep follows the network
def heavy_step(q_var: float, band: bool = False) -> dict:
    """load_step with a reactive load of ``q_var`` switched on at t = 5 s (optionally no failure band)."""
    sc = json.loads((DATA / "scenarios" / "load_step.json").read_text())
    sc["name"] = "heavy_step"
    sc["events"][0]["level"] = {"p_w": 0.0, "q_var": q_var}
    if not band:
        sc["initial"]["failure_band_frac"] = None
    return sc


def test_a_heavy_load_mid_episode_refines_the_substep_and_matches_a_fine_reference():
    sc = heavy_step(3e7)
    auto = MicrogridCore(1, scenario=sc, preset="stressed")
    fine = MicrogridCore(1, scenario=sc, preset="stressed", max_substep_s=2e-5)
    for c in (auto, fine):
        c.reset_row(0, 0)
    assert auto.n_sub == 35 and auto.row_sub.tolist() == [35]
    for k in range(100):
        a = np.full((1, 5), 0.3)
        _, term, _, _, _ = auto.step(a)
        fine.step(a)
        assert not term[0], auto.failure[0]
        if k == 50:  # the load came on at the start of step 50: the row is refined (h lambda as at construction)
            assert auto.row_sub[0] > 100 * auto.n_sub
        np.testing.assert_allclose(auto.v, fine.v, rtol=0, atol=1e-6)
    assert auto.n_sub == 35  # the base count of the env is unchanged


def test_refined_rows_give_the_same_numbers_alone_and_in_a_batch():
    sc = heavy_step(3e7)
    vec = MicrogridCore(3, scenario=sc, preset="stressed")
    vec.reset_rows([0, 1, 2], [0, 1, 2])
    single = MicrogridCore(1, scenario=sc, preset="stressed")
    single.reset_row(0, 1)
    rng = np.random.default_rng(0)
    for _ in range(60):
        a = rng.uniform(-1, 1, (3, 5))
        vec.step(a)
        single.step(a[1:2])
    assert vec.row_sub.tolist() == [single.row_sub[0]] * 3 and single.row_sub[0] > 35
    assert np.array_equal(vec.v[1], single.v[0]) and np.array_equal(vec.zr[1], single.zr[0])


def test_shipped_scenarios_keep_their_substeps_through_their_events():
    for name in ("load_step", "line_switch", "comm_change", "random_ood"):
        for preset in ("paper", "stressed"):
            core = MicrogridCore(2, scenario=name, preset=preset)
            core.reset_rows([0, 1], [0, 1])
            for _ in range(core.max_cycles):
                core.step(np.zeros((2, 5)))
                assert core.row_sub.tolist() == [core.n_sub] * 2, (name, preset)


def test_an_event_too_stiff_to_simulate_ends_the_episode_with_the_reason():
    env = microgrid_v0.parallel_env(scenario=heavy_step(1e8), preset="stressed")
    env.reset(seed=0)
    for _ in range(50):
        env.step(zeros())
    v_before = env.core.v.copy()
    obs, rewards, term, trunc, infos = env.step(zeros())
    assert all(term.values()) and not any(trunc.values()) and env.agents == []
    reason = env.failure_reason()
    assert re.search(rf"needs 1\.\d+e\+04 RK4 substeps per control step of 0\.1 s \(more than {MAX_SUBSTEPS}\)", reason)
    assert all(info["failed"] for info in infos.values())
    assert np.array_equal(env.core.v, v_before)  # not stepped: the state at the start of the step
    assert all(np.isfinite(o).all() for o in obs.values())
    assert all(np.isfinite([info[k] for k in ("v", "p", "q", "omega")]).all() for info in infos.values())


def test_a_diverging_state_ends_with_the_reason_and_finite_infos():
    sc = heavy_step(-1e5)  # a capacitive load at inverter 1's bus: the voltage grows without bound
    sc["events"][0]["buses"] = [1]
    env = MicrogridEnv(scenario=sc, preset="stressed", max_cycles=5000)
    env.reset(seed=0)
    for _ in range(5000):
        v_before = env.core.v.copy()
        obs, reward, terminated, truncated, info = env.step(np.zeros(5, np.float32))
        if terminated:
            break
    assert terminated and info["failed"] and not truncated
    assert env.failure_reason().startswith("non-finite state (the simulation diverged); the infos hold the state")
    assert np.array_equal(info["v"], v_before[0]) and np.isfinite(info["v"]).all()
    assert all(np.isfinite(info[k]).all() for k in ("p", "q", "omega", "u"))
    assert np.isfinite(obs).all() and reward == pytest.approx(-5e6)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_a_kernel_that_returns_nan_is_rolled_back_in_that_row_only(monkeypatch, backend):
    vec = MicrogridVectorEnv(3, scenario="load_step", backend=backend)
    vec.reset(seed=0)
    vec.step(np.zeros((3, 5)))
    before = vec.core.v.copy()
    if backend == "numpy":
        real = core_module.rk4_step

        def poisoned(*args, **kwargs):
            out = real(*args, **kwargs)
            out[3][1, 2] = np.nan
            return out

        monkeypatch.setattr(core_module, "rk4_step", poisoned)
    else:
        real = core_module.rk4_step_into

        def poisoned(zr, zi, omega, v, *args, **kwargs):
            real(zr, zi, omega, v, *args, **kwargs)
            v[1, 2] = np.nan

        monkeypatch.setattr(core_module, "rk4_step_into", poisoned)
    obs, reward, term, trunc, info = vec.step(np.zeros((3, 5)))
    assert term.tolist() == [False, True, False] and info["failed"].tolist() == [False, True, False]
    assert vec.failure_reason()[1].startswith("non-finite state (the simulation diverged)")
    assert np.array_equal(info["v"][1], before[1]) and np.isfinite(info["v"]).all() and np.isfinite(obs).all()
    assert not np.array_equal(info["v"][0], before[0])  # the other rows stepped


# --------------------------------------------------------------------------- controllers: a failed solve falls back and counts
def _env_and_context(preset="stressed", with_model=False):
    from mg_envs.policy import make_context

    env = microgrid_v0.parallel_env(scenario="load_step", preset=preset)
    obs, _ = env.reset(seed=0)
    return env, obs, make_context(env, with_model=with_model)


def _run(policy, env, obs, steps):
    last = None
    for _ in range(steps):
        last = policy.act(obs)
        obs, *_ = env.step(last)
    return obs, last


@pytest.mark.parametrize("mode", ["raise", "time limit"])
def test_koopman_dmpc_solver_error_or_time_limit_holds_and_counts(monkeypatch, mode):
    from baselines.koopman_dmpc import koopman_dmpc_policy
    from baselines.qp import CondensedMpcQp, QpResult

    env, obs, ctx = _env_and_context()
    policy = koopman_dmpc_policy(preset="stressed", horizon=3)
    policy.reset(ctx)
    obs, last = _run(policy, env, obs, 20)
    assert policy.n_failures == 0 and any(abs(a[0]) > 0.01 for a in last.values())

    def failing(self, *args, **kwargs):
        if mode == "raise":
            raise RuntimeError("osqp workspace error")
        return QpResult(np.full(self.horizon, np.nan), "run time limit reached", False, 1.0, 40)

    monkeypatch.setattr(CondensedMpcQp, "solve", failing)
    monkeypatch.setattr(CondensedMpcQp, "solve_fast", failing)
    for k in range(1, 4):
        act = policy.act(obs)
        assert act == last and policy.n_failures == 5 * k  # every inverter held its last input
        obs, *_ = env.step(act)


@pytest.mark.parametrize("mode", ["raise", "time limit", "nan answer"])
def test_central_mpc_solver_failure_holds_and_counts(monkeypatch, mode):
    from baselines.central_mpc import central_mpc_policy

    env, obs, ctx = _env_and_context()
    policy = central_mpc_policy(preset="stressed")
    policy.reset(ctx)
    obs, last = _run(policy, env, obs, 20)
    assert policy.n_failures == 0

    class Info:
        status = "run time limit reached" if mode == "time limit" else "solved"
        solve_time = 1.0

    class Result:
        info = Info()
        x = np.full(10**4, np.nan)

    def failing(*args, **kwargs):
        if mode == "raise":
            raise ValueError("osqp: problem data not finite")
        return Result()

    monkeypatch.setattr(policy._prob, "solve", failing)
    for k in range(1, 4):
        act = policy.act(obs)
        assert all(np.array_equal(act[a], last[a]) for a in AGENTS) and policy.n_failures == k
        obs, *_ = env.step(act)


@pytest.mark.parametrize("solver", ["sqp", "ipopt", "slsqp"])
@pytest.mark.parametrize("mode", ["raise", "time limit"])
def test_nmpc_solver_error_or_time_limit_holds_and_counts(monkeypatch, solver, mode):
    if solver != "slsqp":
        pytest.importorskip("casadi")
    from baselines.nmpc import NmpcController

    env, obs, ctx = _env_and_context("paper", with_model=True)
    c = NmpcController(solver, time_limit_s=1e-12 if mode == "time limit" else None)
    c.reset(ctx, 0)
    first = obs[ctx.agents[0]]
    if mode == "raise":
        a0 = c.act(first)
        assert c.n_failures == 0 and a0 != 0.0

        def broken(*args, **kwargs):
            raise RuntimeError("solver crashed")

        monkeypatch.setattr(c.nlp, "solve", broken)
        assert c.act(first) == a0 and c.n_failures == 1
        assert c.act(first) == a0 and c.n_failures == 2
    else:  # every answer arrives after the time limit: dropped, the input (0) held
        assert [c.act(first) for _ in range(3)] == [0.0, 0.0, 0.0] and c.n_failures == 3


def test_consensus_holds_its_input_on_a_non_finite_observation():
    from baselines.consensus import consensus_policy

    env, obs, ctx = _env_and_context()
    policy = consensus_policy()
    policy.reset(ctx)
    obs, last = _run(policy, env, obs, 10)
    bad = dict(obs, inverter_2=np.full(obs["inverter_2"].shape, np.nan, np.float32))
    act = policy.act(bad)
    assert act["inverter_2"] == last["inverter_2"] and np.isfinite(act["inverter_2"]).all()
    assert [c.n_failures for c in policy.locals] == [0, 1, 0, 0, 0]
    env.step(act)  # a valid action: the env accepts it


# --------------------------------------------------------------------------- the soak benchmark's docs block
def test_the_performance_page_carries_the_soak_block_of_the_results_file():
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_soak", root / "benchmarks" / "bench_soak.py")
    bench_soak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_soak)
    res = json.loads((root / "benchmarks" / "results_soak.json").read_text())
    page = (root / "docs" / "performance.md").read_text()
    block = page.split("<!-- generated:soak -->\n", 1)[1].split("<!-- /generated -->", 1)[0]
    assert block == "\n".join(bench_soak.doc_lines(res, "benchmarks/results_soak.json")) + "\n"
    c = res["counts"]
    assert c["env_steps"] == c["vector_steps_per_env"] * 2 * res["settings"]["rows_per_env"]
    assert c["agent_steps"] == c["env_steps"] * res["settings"]["inverters"]


# --------------------------------------------------------------------------- the stiffness of a network change
def test_the_linear_stiffness_model_equals_finite_differences_and_its_bound_holds():
    from mg_envs.sim.substep import StiffnessModel, fastest_eigenvalues

    core = MicrogridCore(1, scenario="random_ood", preset="stressed")
    ref = core.networks.lookup(core.substeps.initial)
    model = StiffnessModel(core.n_inv, core.params, core.phasor, (ref[0], ref[1]))
    g, b = [], []
    for seed in range(12):
        core.reset_row(0, seed)
        for _ in range(60):
            core.step(np.zeros((1, 5)))
        hit = core.networks.lookup(core.config[0])
        g.append(hit[0])
        b.append(hit[1] * (1 + 0.3 * (seed % 3)))  # some much stiffer than any draw
    g, b = np.stack(g), np.stack(b)
    exact = fastest_eigenvalues(g, b, core.params, core.phasor, central=True)
    np.testing.assert_allclose(model(g, b), exact, rtol=1e-8)
    bounded = model(g, b, enough=1e9)  # every answer a Gershgorin bound: never below the truth
    assert np.all(bounded >= exact * (1 - 1e-9)) and np.all(bounded <= 2.0 * exact)


@pytest.mark.parametrize("grid", [None, "small6", "synthetic_ring_8"])
def test_the_stiffness_models_change_of_basis_is_the_three_operand_product_to_1e_12(grid):
    """The slopes in the eigenvector basis, W^-1 S_k W, as two batched products (O(n^5)) equal the
    three-operand einsum they replace (O(n^6), 20 s at 15 inverters) to 1e-12 of their size."""
    from mg_envs.sim.substep import StiffnessModel

    core = MicrogridCore(1, grid=grid, scenario="random_train", network="dense")
    ref = core.networks.lookup(core.substeps.initial)
    model = StiffnessModel(core.n_inv, core.params, core.phasor, (ref[0], ref[1]))
    n = core.n_inv
    _, w = np.linalg.eig(model._jac(model.y_ref[None])[0])
    slopes = model.slopes.reshape(-1, 3 * n, 3 * n)
    before = np.einsum("ij,kjl,lm->kim", np.linalg.inv(w), slopes, w).reshape(2 * n * n, -1)
    scale = np.abs(before).max()
    assert np.abs(model.slopes_w_re - before.real).max() <= 1e-12 * scale
    assert np.abs(model.slopes_w_im - before.imag).max() <= 1e-12 * scale


def test_a_trip_scenario_on_a_15_inverter_grid_keeps_its_trajectory_with_the_fast_stiffness_model():
    """cigre_mv with faults/random_train runs on the dense network (trips) and checks its network
    changes with the stiffness model (15 inverters); its trajectory hash was recorded with the
    three-operand einsum, before the change of basis became two batched products (and recorded
    again when cigre_mv's line charging entered its network and the substep rule became per unit)."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_trajectory_hashes import trajectory_hash

    assert trajectory_hash("cigre_mv", "faults/random_train", "default", "phasor", 2) == \
        "804a41877f7bf2b889b09a55e3716e7576d28b50fcfde628e48ee3b13007e0a4"


def load_grid_inverter_buses(name: str) -> list[int]:
    return list(json.loads((DATA / "grids" / f"{name}.json").read_text())["inverter_buses"])


def test_a_sparse_grid_refines_the_substep_at_a_heavy_event_alone_as_in_a_batch():
    sc = json.loads((DATA / "scenarios" / "cigre_lv" / "load_step.json").read_text())
    sc["name"] = "heavy_step"
    sc["events"][0]["level"] = {"p_w": 0.0, "q_var": 3e7}
    sc["events"][0]["buses"] = load_grid_inverter_buses("cigre_lv")[:3]  # at inverter buses: stiff
    sc["initial"]["failure_band_frac"] = None
    batch = MicrogridCore(2, scenario=sc, grid="cigre_lv", network="sparse")
    batch.reset_rows([0, 1], [0, 1])
    alone = MicrogridCore(1, scenario=sc, grid="cigre_lv", network="sparse")
    alone.reset_row(0, 1)
    rng = np.random.default_rng(1)
    for _ in range(60):
        a = rng.uniform(-1, 1, (2, batch.n_inv))
        batch.step(a)
        alone.step(a[1:2])
    assert alone.row_sub[0] > 10 * alone.n_sub and batch.row_sub.tolist() == [alone.row_sub[0]] * 2
    assert np.isfinite(batch.v).all() and np.array_equal(batch.v[1], alone.v[0])


def test_a_network_whose_stiffness_cannot_be_estimated_ends_the_episode(monkeypatch):
    env = microgrid_v0.parallel_env(grid="cigre_lv", scenario="cigre_lv/load_step", network="sparse")
    env.reset(seed=0)
    for _ in range(50):
        env.step({a: np.zeros(1, np.float32) for a in env.agents})

    def no_convergence(*args, **kwargs):
        raise RuntimeError("the stiffness estimate did not converge")

    monkeypatch.setattr(row_substeps, "fastest_eigenvalue_sparse", no_convergence)
    obs, _, term, _, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
    assert all(term.values()) and env.core.steps.tolist() == [51]
    assert re.search(r"stiffness that could not be estimated.*more than 10000\): it is too stiff to simulate",
                     env.failure_reason())
    assert all(np.isfinite(o).all() for o in obs.values()) and all(i["failed"] for i in infos.values())

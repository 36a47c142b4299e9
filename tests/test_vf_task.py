"""The secondary voltage-and-frequency task: physics, faces, reward, metrics and the DAPI baseline."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import mg_envs  # noqa: F401  (registers the ids)
from mg_envs.errors import ActionError, ScenarioError
from mg_envs.envs.pettingzoo_env import parallel_env
from mg_envs.grids.grid_io import shipped_grids
from mg_envs.policy import rollout
from mg_envs.policy.metrics import p_sharing_error
from mg_envs.policy.vf_metrics import frequency_nadir_rad_s, frequency_restoration_times_s, vf_episode_cost
from mg_envs.scenarios.reader import scenario_from_dict
from mg_envs.scenarios.shipped import load_scenario
from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.vf_task import VF_FIELDS, VF_OBS_DIM, VfWeights

VF = "voltage_frequency"


def _step_both(grid, n_envs, backend="auto", steps=30):
    a = MicrogridCore(n_envs, grid=grid, backend=backend)
    b = MicrogridCore(n_envs, grid=grid, backend=backend, task=VF)
    a.reset_rows(range(n_envs), list(range(n_envs)))
    b.reset_rows(range(n_envs), list(range(n_envs)))
    rng = np.random.default_rng(3)
    for _ in range(steps):
        act = rng.uniform(-1.2, 1.2, (n_envs, a.n_inv))
        a.step(act)
        b.step(np.stack([act, np.zeros_like(act)], axis=-1))
    return a, b


@pytest.mark.parametrize("grid, n_envs, backend", [
    (None, 1, "auto"), (None, 40, "auto"), (None, 2, "numpy"), ("cigre_mv", 2, "auto"),
])
def test_zero_frequency_input_gives_the_voltage_task_trajectory(grid, n_envs, backend):
    a, b = _step_both(grid, n_envs, backend)
    assert b.sparse == (grid == "cigre_mv") and a.sparse == b.sparse
    for name in ("zr", "zi", "omega", "v", "p", "q"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    obs_a, obs_b = a.observations(), b.observations()
    assert obs_b.shape == (n_envs, a.n_inv, VF_OBS_DIM)
    np.testing.assert_array_equal(obs_a, obs_b[..., :obs_a.shape[-1]])


def _settle(grid, a_omega, steps=400):
    core = MicrogridCore(1, grid=grid, scenario="comm_change", task=VF, max_cycles=steps)
    core.reset_row(0, 0)
    act = np.zeros((1, core.n_inv, 2))
    act[..., 1] = a_omega
    for _ in range(steps):
        core.step(act)
    return core


@pytest.mark.parametrize("a_omega", [0.0, 0.25])
def test_steady_frequency_is_what_the_droop_fixes(a_omega):
    """tau omega_dot = -omega - m (P - P_ref) + u_omega = 0 and theta_dot = omega equal for all:
    omega_ss = u_omega - m_i (P_i - P_ref,i) for every i, which on the lossless paper grid with one m
    for all is u_omega - m (sum P_i - sum P_ref) / N."""
    core = _settle(None, a_omega)
    par = core.params
    u_omega = a_omega * core.u_omega_max
    expected = u_omega - par.m_rad_s_per_w * (core.p[0] - par.p_ref_w)
    np.testing.assert_allclose(core.omega[0], expected, atol=1e-7)
    mean_form = u_omega - np.mean(par.m_rad_s_per_w) * (core.p[0].sum() - par.p_ref_w.sum()) / core.n_inv
    np.testing.assert_allclose(core.omega[0], mean_form, atol=1e-7)
    assert np.ptp(core.omega[0]) < 1e-9
    if a_omega:  # the frequency input moves the frequency by u_omega and changes no power
        base = _settle(None, 0.0)
        np.testing.assert_allclose(core.omega[0] - base.omega[0], u_omega, atol=1e-7)
        np.testing.assert_allclose(core.p[0], base.p[0], rtol=1e-9)


@pytest.mark.parametrize("grid", shipped_grids())
def test_dapi_restores_frequency_and_shares_active_power_after_the_load_step(grid):
    from baselines.dapi import dapi_policy

    grid = None if grid == "ieee14_paper" else grid
    tr = rollout(dapi_policy(), env=parallel_env(grid=grid, scenario="load_step", task=VF), seed=0)
    m = tr.vf_metrics()
    assert tr.event_times_s == [5.0] and not m["failed"]
    assert m["freq_restoration_time_s"][0] <= 5.0  # |omega_i| <= 1e-3 rad/s from then on
    assert m["freq_final_max_dev_rad_s"] <= 1e-3
    assert m["p_sharing_err_final_rel"] < 0.01
    v_pu = tr.v / tr.v_ref_v
    assert v_pu.min() >= 0.95 and v_pu.max() <= 1.05


def test_droop_alone_leaves_the_frequency_offset_and_shares_active_power_exactly():
    from baselines.droop import droop_policy

    tr = rollout(droop_policy(), env=parallel_env(scenario="load_step", task=VF), seed=0)
    m = tr.vf_metrics()
    assert m["freq_restoration_time_s"] == [float("inf")] and m["freq_final_max_dev_rad_s"] > 0.5
    assert m["p_sharing_err_final_rel"] < 1e-6
    assert np.all(tr.u_omega == 0.0)


def test_dapi_rides_through_an_inverter_trip_and_its_reconnection():
    from baselines.dapi import dapi_policy

    env = parallel_env(scenario="faults/trip", task=VF)
    tr = rollout(dapi_policy(), env=env, seed=0)
    assert tr.failure is None
    assert np.abs(tr.omega[-1]).max() < 0.02


def test_the_faces_pass_their_libraries_checks():
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    env = gym.make("mg_envs/MicrogridVF-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.shape == (10,) and env.observation_space.shape == (5 * VF_OBS_DIM,)
    pz = parallel_env(task=VF)
    parallel_api_test(pz, num_cycles=20)
    assert pz.action_space("inverter_1").shape == (2,)
    assert pz.observation_space("inverter_1").shape == (VF_OBS_DIM,)
    assert pz.obs_spec.fields[-len(VF_FIELDS):] == VF_FIELDS
    import pettingzoo

    assert pettingzoo.make("parallel", "mg_envs/MicrogridVF-v0").core.vf


def test_the_faces_agree_step_for_step():
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 5, 2))
    single = gym.make("mg_envs/MicrogridVF-v0").unwrapped
    vec = gym.make_vec("mg_envs/MicrogridVF-v0", num_envs=2, vectorization_mode="vector_entry_point")
    pz = parallel_env(task=VF)
    single.reset(seed=4)
    vec.reset(seed=[4, 9])
    pz.reset(seed=4)
    for a in actions:
        obs_g, rew_g, _, _, info = single.step(a.reshape(-1))
        obs_v, rew_v, _, _, info_v = vec.step(np.stack([a.reshape(-1), np.zeros(10)]))
        obs_p, rew_p, _, _, info_p = pz.step({f"inverter_{i + 1}": a[i] for i in range(5)})
        np.testing.assert_array_equal(obs_g, obs_v[0])
        np.testing.assert_array_equal(obs_g, np.concatenate([obs_p[f"inverter_{i + 1}"] for i in range(5)]))
        assert rew_g == rew_v[0] == pytest.approx(sum(rew_p.values()), rel=1e-12)
    np.testing.assert_allclose(info["u_omega"], actions[-1, :, 1] * 2.0)
    assert info_p["inverter_3"]["u_omega"] == pytest.approx(actions[-1, 2, 1] * 2.0)
    assert info_v["u_omega"].shape == (2, 5)


def test_reward_is_minus_the_metrics_cost():
    """One definition: the env's V+f reward summed over an episode (inside the band, a fixed graph)
    is minus vf_episode_cost of the recorded signals."""
    env = parallel_env(scenario="line_switch", task=VF)
    from baselines.dapi import dapi_policy

    tr = rollout(dapi_policy(), env=env, seed=0)
    core = env.core
    cost = vf_episode_cost(tr.v[1:], tr.p[1:], tr.q[1:], tr.omega[1:], tr.u[1:], tr.u_omega[1:], tr.v_ref_v,
                           tr.m_rad_s_per_w, tr.n_v_per_var, core.adjacency[0], core.u_max, core.u_omega_max)
    assert -tr.rewards.sum() == pytest.approx(cost, rel=1e-9)


def test_task_weights_are_scenario_data():
    data = json.loads(json.dumps({"format_version": 1, "name": "vf_step", "task": VF,
                                  "task_weights": {"w_freq": 0.0, "w_p_share": 0.0, "w_volt": 0.0,
                                                   "w_q_share": 0.0, "w_effort": 1.0}}))
    sc = scenario_from_dict(data)
    assert sc.task == VF and sc.task_weights == VfWeights(0.0, 0.0, 0.0, 0.0, 1.0)
    core = MicrogridCore(1, scenario=sc)
    assert core.vf  # the scenario names its task
    core.reset_row(0, 0)
    rew = core.step(np.full((1, 5, 2), 0.5))[0]
    # only the effort term: (0.5)^2 for each input
    np.testing.assert_allclose(rew, -(0.25 + 0.25))
    with pytest.raises(ScenarioError, match=r"task_weights: unknown key 'w_frq'.*did you mean 'w_freq'"):
        scenario_from_dict({**data, "task_weights": {"w_frq": 1.0}})
    with pytest.raises(ScenarioError, match=r"task='voltage_freq'.*did you mean 'voltage_frequency'"):
        scenario_from_dict({**data, "task": "voltage_freq"})
    with pytest.raises(ValueError, match=r"task_weights.w_volt"):
        scenario_from_dict({**data, "task_weights": {"w_volt": -1.0}})
    with pytest.raises(ValueError, match=r"task='voltage' but scenario 'vf_step' is written for task='voltage_frequency'"):
        MicrogridCore(1, scenario=sc, task="voltage")


def test_bad_keywords_and_actions_name_what_was_wrong():
    with pytest.raises(ValueError, match=r"task='voltage_freqency'.*did you mean 'voltage_frequency'"):
        parallel_env(task="voltage_freqency")
    with pytest.raises(ValueError, match=r"u_omega_max_rad_s=1.0 is the frequency input's scale"):
        MicrogridCore(1, u_omega_max_rad_s=1.0)
    with pytest.raises(ValueError, match=r"u_omega_max_rad_s=-1.0: expected a positive number"):
        MicrogridCore(1, task=VF, u_omega_max_rad_s=-1.0)
    pz = parallel_env(task=VF)
    pz.reset(seed=0)
    good = {a: np.zeros(2, np.float32) for a in pz.agents}
    with pytest.raises(ActionError, match=r"agent 'inverter_2' has shape \(1,\); expected shape \(2,\)"):
        pz.step({**good, "inverter_2": np.zeros(1, np.float32)})
    with pytest.raises(ActionError, match=r"agent 'inverter_4', component a_omega, is nan"):
        pz.step({**good, "inverter_4": np.array([0.0, np.nan])})
    with pytest.raises(ActionError, match=r"agent 'inverter_1', component a_V, is np.str_\('x'\)"):
        pz.step({**good, "inverter_1": ["x", 1.0]})
    g = gym.make("mg_envs/MicrogridVF-v0").unwrapped
    g.reset(seed=0)
    with pytest.raises(ActionError, match=r"expected an action of shape \(10,\)"):
        g.step(np.zeros(5))


def test_clipped_frequency_actions_are_counted():
    core = MicrogridCore(1, task=VF)
    core.reset_row(0, 0)
    act = np.zeros((1, 5, 2))
    act[0, 2, 1] = 3.0
    clipped = core.step(act)[4]
    assert clipped.tolist() == [[False, False, True, False, False]]
    assert core.u_omega[0, 2] == core.u_omega_max


def test_frequency_metrics_on_known_signals():
    t = np.arange(1, 101) * 0.1
    om = np.zeros((100, 2))
    om[49:, 0] = -0.2 * np.exp(-2.0 * (t[49:] - 5.0))  # an event at 5 s, then a decay
    restore = frequency_restoration_times_s(t, om, [5.0])
    # |0.2 exp(-2 (t - 5))| <= 1e-3 from t - 5 >= ln(200) / 2 = 2.649 s: the sample at 7.7 s on
    assert restore[0] == pytest.approx(2.7, abs=1e-9)
    assert frequency_restoration_times_s(t, om * 1000.0, [5.0])[0] == np.inf  # still outside at the end
    assert frequency_nadir_rad_s(t, om, [5.0])[0] == pytest.approx(-0.2)
    p = np.array([[1000.0, 2000.0]] * 3)
    err, rel = p_sharing_error(p, [2e-4, 1e-4])  # m_i P_i = 0.2, 0.2: shared exactly
    assert err == 0.0 and rel == 0.0
    err, rel = p_sharing_error(p, [1e-4, 1e-4])  # 0.1 against 0.2: std 0.05, mean 0.15
    assert err == pytest.approx(0.05) and rel == pytest.approx(1 / 3)


def test_every_shipped_scenario_runs_under_the_vf_task():
    for name in ("load_step", "line_switch", "comm_change", "random_train", "random_test", "random_ood",
                 "faults/trip", "faults/packet_drop"):
        sc = load_scenario(name)
        assert sc.task is None  # the voltage scenarios name no task: both tasks run them
        env = parallel_env(scenario=name, task=VF, max_cycles=5)
        obs, _ = env.reset(seed=1)
        for _ in range(5):
            obs, *_ = env.step({a: np.full(2, 0.1, np.float32) for a in env.agents})
        assert all(o.shape == (VF_OBS_DIM,) and np.all(np.isfinite(o)) for o in obs.values())


def test_mg_eval_runs_the_vf_task_and_reports_its_metrics(tmp_path, capsys):
    from mg_envs.evaluation.cli import main

    out = tmp_path / "res"
    assert main(["run", "dapi", "--scenario", "load_step", "--task", VF, "--out", str(out), "--quiet",
                 "--no-plots"]) == 0
    assert "freq_restoration_time_max_s" in capsys.readouterr().out
    record = json.loads((out / "dapi" / "load_step_paper_seed0.json").read_text())
    assert record["task"] == VF and record["metrics"]["freq_restoration_time_max_s"] <= 5.0
    assert record["metric_units"]["freq_nadir_rad_s"].startswith("rad/s")
    header = (out / "dapi" / "load_step_paper_seed0.csv").read_text().splitlines()[0].split(",")
    assert header[-5:] == [f"u_omega_inverter_{i}" for i in range(1, 6)]
    assert main(["run", "dapi", "--task", "frequency", "--out", str(out)]) == 2
    assert "invalid choice: 'frequency'" in capsys.readouterr().err


def test_the_aec_form_passes_its_check():
    from pettingzoo.test import api_test

    from mg_envs.envs.pettingzoo_env import env_vf

    aec = env_vf(max_cycles=10)
    api_test(aec, num_cycles=10)
    aec.reset(seed=0)
    with pytest.raises(ActionError, match=r"expected shape \(2,\)"):
        aec.step(np.zeros(1, np.float32))


def test_neighbour_sums_by_lists_equal_those_by_adjacency():
    from mg_envs.sim.vf_task import neighbour_sums

    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 6))
    a = (rng.random((3, 6, 6)) < 0.4).astype(float)
    a = np.maximum(a, a.transpose(0, 2, 1)) * (1.0 - np.eye(6))
    lists = -np.ones((3, 6, int(a.sum(axis=2).max())), dtype=np.int64)
    for r in range(3):
        for i in range(6):
            nb = np.flatnonzero(a[r, i])
            lists[r, i, :nb.size] = nb
    np.testing.assert_allclose(neighbour_sums(x, a, lists), np.einsum("bij,bj->bi", a, x), rtol=1e-14)


def test_the_vf_fields_on_the_sparse_network_match_the_dense_one():
    dense = MicrogridCore(2, grid="cigre_mv", task=VF, network="dense")
    sparse = MicrogridCore(2, grid="cigre_mv", task=VF, network="sparse")
    act = np.random.default_rng(2).uniform(-1, 1, (2, dense.n_inv, 2))
    for core in (dense, sparse):
        core.reset_rows([0, 1], [0, 1])
        for _ in range(5):
            core.step(act)
    np.testing.assert_allclose(sparse.observations()[..., -len(VF_FIELDS):], dense.observations()[..., -len(VF_FIELDS):],
                               atol=1e-4)

"""The three env faces: the libraries' own checkers, registration, events, seeding, agreement."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import (
    api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test, seed_test,
)

import mg_envs  # noqa: F401 - registers the envs
from mg_envs import microgrid_v0
from mg_envs.sim.core import MicrogridCore
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.grids.network import laplacian
from mg_envs.envs.vector_env import MicrogridVectorEnv
from mg_envs.sim.observation import OBS_DIM

ENV_ID = "mg_envs/Microgrid-v0"
REPO = Path(__file__).resolve().parents[1]
CONFIGS = [
    pytest.param({}, id="paper-phasor"),
    pytest.param({"preset": "stressed", "physics": "paper"}, id="stressed-paper"),
    pytest.param({"scenario": "random", "preset": "stressed"}, id="random-stressed"),
]


def zeros_for(env):
    return {a: np.zeros(1, np.float32) for a in env.agents}


def run_python(code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=str(REPO), timeout=120)


# --------------------------------------------------------------------------- library checkers
@pytest.mark.parametrize("kwargs", CONFIGS)
def test_pettingzoo_parallel_api(kwargs):
    parallel_api_test(microgrid_v0.parallel_env(**kwargs), num_cycles=120)


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_pettingzoo_aec_api(kwargs):
    api_test(microgrid_v0.env(**kwargs), num_cycles=60)


def test_pettingzoo_seed_tests():
    parallel_seed_test(functools.partial(microgrid_v0.parallel_env, scenario="random"), num_cycles=30)
    seed_test(functools.partial(microgrid_v0.env, scenario="random", preset="stressed"), num_cycles=30)


def test_pettingzoo_max_cycles():
    max_cycles_test(microgrid_v0)


def test_pettingzoo_render(capsys):
    render_test(microgrid_v0.env)
    assert "inverter_1" in capsys.readouterr().out  # human mode printed the table


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_gymnasium_check_env(kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(ENV_ID, **kwargs).unwrapped)
    assert [str(w.message) for w in caught if issubclass(w.category, UserWarning)] == []


def test_stable_baselines3_check_env():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    for kwargs in ({}, {"preset": "stressed", "physics": "paper"}):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sb3_checker.check_env(gym.make(ENV_ID, **kwargs).unwrapped)
        assert [str(w.message) for w in caught if issubclass(w.category, UserWarning)] == []


# --------------------------------------------------------------------------- registration
def test_gym_make_and_make_vec():
    env = gym.make(ENV_ID, preset="stressed")
    assert isinstance(env.unwrapped, MicrogridEnv)
    assert env.unwrapped.core.preset.name == "stressed"
    assert env.action_space.shape == (5,) and env.observation_space.shape == (5 * OBS_DIM,)
    vec = gym.make_vec(ENV_ID, num_envs=3, preset="stressed")
    assert type(vec) is MicrogridVectorEnv
    assert vec.num_envs == 3 and vec.core.preset.name == "stressed"
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (3, 5 * OBS_DIM)


@pytest.mark.skipif(not hasattr(pettingzoo, "make"), reason="PettingZoo < 1.27 has no registry (pettingzoo.make)")
def test_pettingzoo_make():
    par = pettingzoo.make("parallel", ENV_ID, preset="stressed")
    assert isinstance(par, microgrid_v0.raw_env) and par.core.preset.name == "stressed"
    aec = pettingzoo.make("aec", ENV_ID)
    assert isinstance(aec.unwrapped, microgrid_v0.raw_env)
    aec.reset(seed=0)
    assert aec.agent_selection == "inverter_1"


def test_module_colon_id_imports_the_package_in_a_fresh_interpreter():
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'mg_envs' not in sys.modules\n"
        f"env = gym.make('mg_envs:{ENV_ID}')\n"
        "assert 'mg_envs' in sys.modules\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, obs.shape)\n"
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["MicrogridEnv", f"({5 * OBS_DIM},)"]


def test_import_and_stepping_stays_light():
    code = (
        "import sys, numpy as np\n"
        "import mg_envs\n"
        "from mg_envs import microgrid_v0\n"
        "import gymnasium as gym\n"
        "p = microgrid_v0.parallel_env(render_mode='ansi'); p.reset(seed=0)\n"
        "p.step({a: np.zeros(1, np.float32) for a in p.agents}); p.render()\n"
        f"g = gym.make('{ENV_ID}'); g.reset(seed=0); g.step(np.zeros(5, np.float32))\n"
        f"v = gym.make_vec('{ENV_ID}', num_envs=2); v.reset(seed=0); v.step(np.zeros((2, 5)))\n"
        "heavy = [m for m in ('torch', 'stable_baselines3', 'matplotlib', 'baselines', 'agents')"
        " if m in sys.modules]\n"
        "print('heavy:', heavy)\n"
    )
    out = run_python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "heavy: []"


# --------------------------------------------------------------------------- events
def test_load_step_fires_at_the_step_that_starts_at_5_s():
    env = microgrid_v0.parallel_env(scenario="load_step")
    _, infos = env.reset(seed=0)
    assert not infos["inverter_1"]["event_fired"] and env.last_events() == []
    core = env.core
    b0 = core.b[0].copy()
    for k in range(50):
        _, _, _, _, infos = env.step(zeros_for(env))
        assert not infos["inverter_3"]["event_fired"] and env.last_events() == [], k
        assert np.array_equal(core.b[0], b0)
    assert infos["inverter_1"]["t"] == pytest.approx(5.0)
    _, _, _, _, infos = env.step(zeros_for(env))  # the 51st step: [5.0, 5.1)
    assert infos["inverter_1"]["t"] == pytest.approx(5.1)
    for agent in env.possible_agents:
        assert infos[agent]["event_fired"] and env.last_events() == ["load step at buses [3, 5, 6, 9, 14]"]
    assert np.abs(core.b[0] - b0).max() > 1e-3 * np.abs(b0).max()
    for bus in (3, 5, 6, 9, 14):
        assert (core.config[0].load_p_w[bus - 1], core.config[0].load_q_var[bus - 1]) == (1000.0, 1000.0)
    _, _, _, _, infos = env.step(zeros_for(env))
    assert not infos["inverter_1"]["event_fired"] and env.last_events() == []


def test_line_switch_opens_at_reset_and_closes_at_5_s():
    env = microgrid_v0.parallel_env(scenario="line_switch")
    _, infos = env.reset(seed=0)
    assert infos["inverter_2"]["event_fired"] and env.last_events() == ["lines ['B4', 'B17'] opened"]
    core = env.core
    closed = core.config[0].line_closed
    assert [ln.name for ln, c in zip(core.grid.lines, closed) if not c] == ["B4", "B17"]
    b0 = core.b[0].copy()
    for _ in range(50):
        _, _, _, _, infos = env.step(zeros_for(env))
        assert not infos["inverter_2"]["event_fired"] and env.last_events() == []
    _, _, _, _, infos = env.step(zeros_for(env))
    assert infos["inverter_2"]["event_fired"] and env.last_events() == ["lines ['B4', 'B17'] closed"]
    assert infos["inverter_2"]["t"] == pytest.approx(5.1)
    assert core.config[0].line_closed.all()
    assert np.abs(core.b[0] - b0).max() > 1e-3 * np.abs(b0).max()


L1 = np.array([[2, -1, 0, -1, 0], [-1, 2, -1, 0, 0], [0, -1, 3, -1, -1], [-1, 0, -1, 2, 0], [0, 0, -1, 0, 1]])
L2 = np.array([[4, -1, -1, -1, -1], [-1, 1, 0, 0, 0], [-1, 0, 1, 0, 0], [-1, 0, 0, 1, 0], [-1, 0, 0, 0, 1]])


def test_comm_change_switches_the_observation_at_that_step():
    env = microgrid_v0.parallel_env(scenario="comm_change")
    env.reset(seed=0)
    agents = env.possible_agents
    vs = 0.05 * env.core.v_ref
    degree = lambda obs: np.array([obs[a][8] for a in agents]) * 4  # noqa: E731 - scale N - 1
    consensus = lambda obs: np.array([obs[a][6] for a in agents])  # noqa: E731
    rng = np.random.default_rng(0)
    for k in range(51):
        acts = {a: rng.uniform(-0.5, 0.5, 1).astype(np.float32) for a in agents}  # voltages differ
        obs, _, _, _, infos = env.step(acts)
        v = np.array([infos[a]["v"] for a in agents])
        lap = L1 if k < 50 else L2
        np.testing.assert_allclose(degree(obs), np.diag(lap), atol=1e-6)
        np.testing.assert_allclose(consensus(obs), lap @ v / vs, rtol=1e-5, atol=1e-5)
        if k == 49:
            before = consensus(obs)
    assert infos["inverter_1"]["event_fired"] and env.last_events() == ["communication graph -> L2"]
    assert np.abs(consensus(obs) - before).max() > 1e-3
    assert np.abs((L1 - L2) @ v / vs).max() > 1e-3  # the two graphs really see different errors


# --------------------------------------------------------------------------- the faces agree
@pytest.mark.parametrize("scenario", ["random", "load_step"])
def test_three_faces_agree_bit_for_bit(scenario):
    seed, n_rows, steps = 17, 3, 100
    actions = np.random.default_rng(5).uniform(-1.2, 1.2, (steps, n_rows, 5)).astype(np.float32)
    vec = MicrogridVectorEnv(n_rows, scenario=scenario)
    v_obs, v_info = vec.reset(seed=seed)
    vec_log = []
    for k in range(steps):
        vec_log.append(vec.step(actions[k]))
    for row in range(n_rows):
        par = microgrid_v0.parallel_env(scenario=scenario)
        gen = MicrogridEnv(scenario=scenario)
        p_obs, p_info = par.reset(seed=seed + row)
        g_obs, g_info = gen.reset(seed=seed + row)
        agents = par.possible_agents
        assert np.array_equal(np.concatenate([p_obs[a] for a in agents]), g_obs)
        assert np.array_equal(g_obs, v_obs[row])
        assert np.array_equal(g_info["v"], v_info["v"][row])
        for k in range(steps):
            p_obs, p_rew, p_term, p_trunc, p_info = par.step(
                {a: actions[k, row, i:i + 1] for i, a in enumerate(agents)})
            g_obs, g_rew, g_term, g_trunc, g_info = gen.step(actions[k, row])
            o, r, te, tr, info = vec_log[k]
            assert np.array_equal(np.concatenate([p_obs[a] for a in agents]), g_obs), (row, k)
            assert np.array_equal(g_obs, o[row]), (row, k)
            assert g_rew == float(np.sum([p_rew[a] for a in agents])) == r[row], (row, k)
            assert np.array_equal([p_info[a]["v"] for a in agents], g_info["v"])
            assert np.array_equal(g_info["v"], info["v"][row])
            assert (g_term, g_trunc) == (bool(te[row]), bool(tr[row])) == (p_term["inverter_1"], p_trunc["inverter_1"])
        assert g_trunc  # the whole episode was compared
    if scenario == "random":  # the rows really are different draws
        assert not np.array_equal(vec_log[-1][0][0], vec_log[-1][0][1])


# --------------------------------------------------------------------------- seeding
def _trajectory(seed, scenario="random", steps=40):
    env = microgrid_v0.parallel_env(scenario=scenario)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(99)
    out = [np.stack([obs[a] for a in env.possible_agents])]
    for _ in range(steps):
        obs, *_ = env.step({a: rng.uniform(-1, 1, 1).astype(np.float32) for a in env.agents})
        out.append(np.stack([obs[a] for a in env.possible_agents]))
    return np.array(out), env.core.compiled[0].scenario


def test_same_seed_same_trajectory_different_seed_different_scenario():
    a, sc_a = _trajectory(3)
    b, sc_b = _trajectory(3)
    c, sc_c = _trajectory(4)
    assert np.array_equal(a, b) and sc_a == sc_b
    assert sc_a.bus_loads != sc_c.bus_loads
    assert not np.array_equal(a, c)


def test_reset_without_seed_continues_the_seeded_stream():
    env = microgrid_v0.parallel_env(scenario="random")
    env.reset(seed=8)
    first = env.core.compiled[0].scenario
    env.reset()
    second = env.core.compiled[0].scenario
    env.reset(seed=8)
    assert env.core.compiled[0].scenario == first
    env.reset()
    assert env.core.compiled[0].scenario == second != first


def test_identification_initial_voltages_are_drawn_from_the_seed():
    env = microgrid_v0.parallel_env(scenario="identification")
    v_ref = float(env.core.v_ref[0])
    draws = []
    for seed in (0, 0, 1, 2, 3):
        _, infos = env.reset(seed=seed)
        draws.append(np.array([infos[a]["v"] for a in env.possible_agents]))
    draws = np.array(draws)
    assert np.all(draws >= 0) and np.all(draws <= v_ref)
    assert np.array_equal(draws[0], draws[1])
    assert not np.array_equal(draws[0], draws[2])
    assert draws.min() < 0.5 * v_ref  # really spread over [0, V_ref], not a flat start
    assert len(np.unique(draws.round(6))) == draws.size - 5  # the two seed-0 draws repeat, nothing else


# --------------------------------------------------------------------------- vector autoreset
def test_vector_env_autoresets_one_row_without_touching_the_others():
    sc = {"name": "tight_band", "duration_s": 10.0,
          "initial": {"loads": {"default": "base"}, "failure_band_frac": [0.97, 1.03]}}
    m = 6
    vec = MicrogridVectorEnv(3, scenario=sc, max_cycles=m)
    obs0, _ = vec.reset(seed=0)
    push = np.zeros((3, 5))
    push[0] = 1.0  # +17 V on row 0: out of the 3 % band within the first step
    _, rew, term, trunc, info = vec.step(push)
    assert term.tolist() == [True, False, False] and not trunc.any()
    assert info["failed"].tolist() == [True, False, False]
    reasons = vec.failure_reason()
    assert reasons[0].startswith("voltage collapse: inverter_") and reasons[1:] == (None, None)
    # next step: row 0 comes back at its reset observation, reward 0, counter restarted
    obs, rew, term, trunc, info = vec.step(np.full((3, 5), 0.0))
    assert np.array_equal(obs[0], obs0[0])
    assert rew[0] == 0.0 and not term[0] and not trunc[0]
    assert info["t"][0] == 0.0 and info["t"][1] == pytest.approx(0.2)
    assert not info["failed"].any() and vec.failure_reason() == (None, None, None)
    # row 0 now runs like a fresh single env; rows 1 and 2 truncate at m steps
    single = MicrogridEnv(scenario=sc, max_cycles=m)
    single.reset(seed=0)
    for k in range(3, m + 2):
        obs, rew, term, trunc, info = vec.step(np.zeros((3, 5)))
        s_obs, s_rew, *_ = single.step(np.zeros(5))
        assert np.array_equal(obs[0], s_obs) and rew[0] == s_rew
        if k == m:
            assert trunc.tolist() == [False, True, True] and not term.any()
        if k == m + 1:  # rows 1, 2 reset; row 0 unaffected
            assert np.array_equal(obs[1:], obs0[1:]) and np.all(rew[1:] == 0.0)
            assert info["t"][1] == 0.0 and info["t"][0] == pytest.approx((m - 1) * 0.1)
            assert rew[0] != 0.0
    obs, rew, term, trunc, info = vec.step(np.zeros((3, 5)))  # row 0 reaches m steps
    assert trunc.tolist() == [True, False, False]


# --------------------------------------------------------------------------- rendering
def test_ansi_render_lists_every_agent_and_voltage():
    env = microgrid_v0.parallel_env(render_mode="ansi", preset="stressed")
    env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, infos = env.step(zeros_for(env))
    text = env.render()
    assert isinstance(text, str)
    for agent in env.possible_agents:
        line = next(ln for ln in text.splitlines() if ln.startswith(agent))
        assert f"{infos[agent]['v']:.3f}" in line
    gen = MicrogridEnv(render_mode="ansi")
    gen.reset(seed=0)
    assert all(a in gen.render() for a in gen.agents)
    vec = MicrogridVectorEnv(2, render_mode="ansi")
    vec.reset(seed=0)
    tables = vec.render()
    assert len(tables) == 2 and all("inverter_5" in t for t in tables)


def test_rgb_render_is_an_image():
    pytest.importorskip("matplotlib")
    env = microgrid_v0.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(zeros_for(env))
    img = env.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert img.std() > 0  # not a blank canvas
    gen = MicrogridEnv(render_mode="rgb_array")
    gen.reset(seed=0)
    assert gen.render().shape == img.shape


@pytest.mark.parametrize("factory", [microgrid_v0.parallel_env, MicrogridEnv,
                                     functools.partial(MicrogridVectorEnv, 2)])
def test_invalid_render_mode_is_an_error(factory):
    with pytest.raises(ValueError, match=r"render_mode='rgb' \(did you mean 'rgb_array'\?\)"):
        factory(render_mode="rgb")


def test_vector_env_refuses_rgb_rendering():
    with pytest.raises(ValueError, match="renders only render_mode='ansi'"):
        MicrogridVectorEnv(2, render_mode="rgb_array")


# --------------------------------------------------------------------------- another grid
SMALL6_SCENARIO = {
    "name": "small6_demo",
    "duration_s": 3.0,
    "initial": {"loads": {"default": "off", "buses": {"2": "base", "4": "base", "6": {"p_w": 2000, "q_var": 800}}}},
    "events": [
        {"t_s": 1.0, "kind": "load", "buses": [4], "level": "step"},
        {"t_s": 2.0, "kind": "comm", "graph": "ring"},
    ],
}


def test_small6_grid_passes_the_api_test_with_three_agents():
    env = microgrid_v0.parallel_env(grid="small6", scenario=SMALL6_SCENARIO)
    assert env.possible_agents == ["inverter_1", "inverter_2", "inverter_3"]
    parallel_api_test(env, num_cycles=40)  # (it sets env.max_cycles = 40)
    env = microgrid_v0.parallel_env(grid="small6", scenario=SMALL6_SCENARIO)
    env.reset(seed=0)
    fired = {}
    for k in range(30):
        obs, _, _, trunc, infos = env.step(zeros_for(env))
        if infos["inverter_1"]["event_fired"]:
            fired[k + 1] = env.last_events()
    assert fired == {11: ["load step at buses [4]"], 21: ["communication graph -> ring"]}
    assert all(trunc.values())
    np.testing.assert_allclose([obs[a][8] for a in env.possible_agents], [1, 1, 1])  # ring: degree 2 / 2


def test_small6_steady_state_satisfies_the_droop_equations():
    core = MicrogridCore(1, grid="small6", scenario=dict(SMALL6_SCENARIO, duration_s=30.0))
    core.reset_row(0)
    for _ in range(300):
        core.step(np.zeros((1, 3)))
    prm = core.params
    assert np.ptp(core.omega[0]) < 1e-9
    np.testing.assert_allclose(core.omega[0], -prm.m_rad_s_per_w * (core.p[0] - prm.p_ref_w), atol=1e-8)
    np.testing.assert_allclose(core.v[0], prm.v_ref_v - prm.n_v_per_var * (core.q[0] - prm.q_ref_var), atol=1e-6)
    # three loads of 1 kW (2, the step at 4) and 2 kW at bus 6: shared equally, times |V|^2 / V_ref^2
    assert core.p[0].sum() == pytest.approx(4000.0, rel=0.02)
    assert np.array_equal(laplacian(core.adjacency[0]), np.array([[2, -1, -1], [-1, 2, -1], [-1, -1, 2]]))

"""Infos every RL library can batch, the text behind them, state_space, render modes, episode length."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import render_test, state_test

import mg_envs  # noqa: F401 - registers the envs
from mg_envs import microgrid_v0
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.envs.vector_env import MicrogridVectorEnv
from mg_envs.sim.observation import OBS_DIM

ENV_ID = "mg_envs/Microgrid-v0"
REPO = Path(__file__).resolve().parents[1]
#: the paper's band check on a tight band: +17 V on every inverter leaves it within one step
TIGHT = {"name": "tight_band", "duration_s": 2.0,
         "initial": {"loads": {"default": "base"}, "failure_band_frac": [0.97, 1.03]}}
#: bus 14 cut off from the start, a load step at 0.5 s
ISLAND = {"name": "island14", "duration_s": 1.0,
          "initial": {"open_lines": ["B17", "B20"], "loads": {"default": "base"}},
          "events": [{"t_s": 0.5, "kind": "load", "buses": [3], "level": "step"}]}


def check_agent_info(info: dict) -> None:
    assert set(info) == set(microgrid_v0.INFO_KEYS)
    for key, kind in microgrid_v0.INFO_KEYS.items():
        assert type(info[key]) is kind, (key, type(info[key]))


def run_episode(env, action: float, seed: int = 0):
    """(infos of every reset and step, the env's text after each) of one PettingZoo episode."""
    _, infos = env.reset(seed=seed)
    seen = [(infos, env.last_events(), env.failure_reason(), env.dropped_buses())]
    while env.agents:
        _, _, _, _, infos = env.step({a: np.full(1, action, np.float32) for a in env.agents})
        seen.append((infos, env.last_events(), env.failure_reason(), env.dropped_buses()))
    return seen


@pytest.mark.parametrize("scenario,action", [("load_step", 0.0), ("random_train", 0.3), (TIGHT, 1.0), (ISLAND, 0.0)],
                         ids=["load_step", "random_train", "failure", "dropped_bus"])
def test_per_agent_infos_have_fixed_keys_and_types_on_every_step(scenario, action):
    env = microgrid_v0.parallel_env(scenario=scenario)
    for seed in (0, 1):
        for infos, labels, reason, dropped in run_episode(env, action, seed):
            assert list(infos) == env.possible_agents
            for info in infos.values():
                check_agent_info(info)
                assert info["event_fired"] == bool(labels)
                assert info["failed"] == (reason is not None)
                assert info["n_dropped_buses"] == len(dropped)
            assert all(isinstance(x, str) for x in labels) and all(isinstance(b, int) for b in dropped)


def test_failure_flag_and_reason():
    env = microgrid_v0.parallel_env(scenario=TIGHT)
    seen = run_episode(env, 1.0)
    assert len(seen) == 2  # reset, then one step that leaves the 3 % band
    infos, _, reason, _ = seen[-1]
    assert all(info["failed"] for info in infos.values())
    assert reason.startswith("voltage collapse: inverter_") and reason.endswith("outside 0.97-1.03 x V_ref")
    env.reset(seed=0)
    assert env.failure_reason() is None


def test_event_flag_and_labels_of_a_load_step_and_a_dropped_bus():
    seen = run_episode(microgrid_v0.parallel_env(scenario=ISLAND), 0.0)
    fired = {k: labels for k, (_, labels, _, _) in enumerate(seen) if labels}
    assert fired == {6: ["load step at buses [3]"]}  # the step that starts at 0.5 s
    assert all(dropped == [14] for _, _, _, dropped in seen)


def test_gymnasium_info_has_the_same_keys_as_arrays_over_inverters():
    env = MicrogridEnv(scenario=ISLAND)
    _, info = env.reset(seed=0)
    infos = [info]
    while True:
        _, _, term, trunc, info = env.step(np.zeros(5))
        infos.append(info)
        if term or trunc:
            break
    for k, info in enumerate(infos):
        assert set(info) == set(microgrid_v0.INFO_KEYS)
        for key in ("v", "p", "q", "omega", "u", "clipped", "clip_count"):
            assert info[key].shape == (5,), key
        assert type(info["t"]) is float and type(info["event_fired"]) is bool
        assert type(info["failed"]) is bool and type(info["n_dropped_buses"]) is int
        assert info["event_fired"] == (k == 6) and info["n_dropped_buses"] == 1
    assert env.last_events() == [] and env.dropped_buses() == [14] and env.failure_reason() is None


def test_vector_info_is_fixed_arrays_and_the_text_is_per_row():
    vec = MicrogridVectorEnv(3, scenario=TIGHT, max_cycles=5)
    _, info = vec.reset(seed=0)
    shapes = {"v": (3, 5), "clipped": (3, 5), "clip_count": (3, 5), "t": (3,), "event_fired": (3,),
              "failed": (3,), "n_dropped_buses": (3,)}
    push = np.zeros((3, 5))
    push[1] = 1.0
    for k in range(8):
        assert set(info) == set(microgrid_v0.INFO_KEYS)
        for key, shape in shapes.items():
            assert np.asarray(info[key]).shape == shape, key
        assert info["failed"].dtype == bool and info["n_dropped_buses"].dtype == np.int64
        if k == 1:  # row 1 left the band in the first step
            assert info["failed"].tolist() == [False, True, False]
            assert vec.failure_reason()[1].startswith("voltage collapse") and vec.failure_reason()[0] is None
        _, _, _, _, info = vec.step(push if k == 0 else np.zeros((3, 5)))
    assert vec.last_events() == ([], [], []) and vec.dropped_buses() == ([], [], [])


def test_sync_vector_env_reaches_the_text_through_call():
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", scenario=ISLAND)
    _, info = envs.reset(seed=0)
    assert info["event_fired"].tolist() == [False, False] and info["n_dropped_buses"].tolist() == [1, 1]
    for _ in range(6):
        _, _, _, _, info = envs.step(np.zeros((2, 5)))
    assert info["event_fired"].tolist() == [True, True]
    assert envs.call("last_events") == (["load step at buses [3]"],) * 2
    assert envs.call("dropped_buses") == ([14], [14]) and envs.call("failure_reason") == (None, None)
    envs.close()


# --------------------------------------------------------------------------- state_space
@pytest.mark.parametrize("kwargs", [{}, {"scenario": "random_train"}, {"grid": "small6", "scenario": "random_train"}])
def test_state_is_in_state_space_on_every_step(kwargs):
    env = microgrid_v0.parallel_env(**kwargs)
    n = len(env.possible_agents)
    assert env.state_space.shape == (OBS_DIM * n,) and env.state_space.dtype == np.float32
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    states = [env.state()]
    while env.agents:
        obs, *_ = env.step({a: rng.uniform(-1, 1, 1).astype(np.float32) for a in env.agents})
        states.append(env.state())
        assert np.array_equal(states[-1], np.concatenate([obs[a] for a in env.possible_agents]))
    assert all(env.state_space.contains(s) for s in states)
    aec = microgrid_v0.env(**kwargs)
    assert aec.state_space == env.state_space


def test_pettingzoo_state_test_passes():
    state_test(microgrid_v0.env(), microgrid_v0.parallel_env(), num_cycles=20)


# --------------------------------------------------------------------------- render modes
def test_render_modes_follow_matplotlib():
    pytest.importorskip("matplotlib")
    assert microgrid_v0.raw_env.metadata["render_modes"] == ["human", "ansi", "rgb_array"]
    assert MicrogridEnv.metadata["render_modes"] == ["human", "ansi", "rgb_array"]
    render_test(functools.partial(microgrid_v0.env, max_cycles=5))


def test_without_matplotlib_rgb_array_is_not_offered():
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "import functools\n"
        "from pettingzoo.test import render_test\n"
        "from mg_envs import microgrid_v0\n"
        "from mg_envs.envs.gym_env import MicrogridEnv\n"
        "print('modes:', microgrid_v0.raw_env.metadata['render_modes'], MicrogridEnv.metadata['render_modes'])\n"
        "render_test(functools.partial(microgrid_v0.env, max_cycles=5))\n"
        "try:\n"
        "    microgrid_v0.parallel_env(render_mode='rgb_array')\n"
        "except ValueError as exc:\n"
        "    print('error:', exc)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith(("modes:", "error:"))]
    assert lines == ["modes: ['human', 'ansi'] ['human', 'ansi']",
                     "error: render_mode='rgb_array' draws with matplotlib, which is not installed: "
                     "pip install 'mg-envs[plot]', or use render_mode='ansi'"]


# --------------------------------------------------------------------------- max_episode_steps
def episode_lengths(envs, n_steps: int) -> list[int]:
    """Steps of the first episode of row 0 (terminated or truncated), stepping zeros."""
    envs.reset(seed=0)
    zeros = np.zeros(envs.action_space.shape)
    for k in range(1, n_steps + 1):
        _, _, term, trunc, _ = envs.step(zeros)
        if term[0] or trunc[0]:
            return [k, bool(trunc[0]), bool(term[0])]
    return [n_steps + 1, False, False]


@pytest.mark.parametrize("mode", ["vector_entry_point", "sync", "async"])
@pytest.mark.parametrize("n", [30, 130])  # shorter and longer than the scenario's 100 steps
def test_make_vec_max_episode_steps_is_the_episode_length_in_every_mode(mode, n):
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, max_episode_steps=n)
    try:
        assert episode_lengths(envs, 200) == [n, True, False]
    finally:
        envs.close()


def test_gym_make_max_episode_steps_beyond_the_scenario():
    env = gym.make(ENV_ID, max_episode_steps=150)
    assert env.unwrapped.core.max_cycles == 150
    env.reset(seed=0)
    for k in range(1, 151):
        _, _, term, trunc, _ = env.step(np.zeros(5))
        assert not term and trunc == (k == 150), k
    assert gym.make(ENV_ID).unwrapped.core.max_cycles == 100
    assert gym.make(ENV_ID, max_episode_steps=40, max_cycles=40).unwrapped.core.max_cycles == 40


def test_gym_make_refuses_two_different_episode_lengths():
    with pytest.raises(ValueError, match=r"gym.make\(max_episode_steps=30\) and max_cycles=40 disagree"):
        gym.make(ENV_ID, max_cycles=40, max_episode_steps=30)

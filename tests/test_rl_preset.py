"""``mg_envs/MicrogridRL-v0``: the registered env with the RL keyword defaults (mg_envs.envs.rl_preset)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mg_envs
from mg_envs import microgrid_v0
from mg_envs.envs.rl_preset import RL_DEFAULTS, RL_ENV_ID, rl_kwargs
from mg_envs.envs.vector_env import MicrogridVectorEnv
from mg_envs.sim.reward import RewardWeights


def test_the_id_is_registered_and_passes_gymnasiums_checker():
    assert mg_envs.RL_ENV_ID == RL_ENV_ID == "mg_envs/MicrogridRL-v0"
    env = gym.make(RL_ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    core = env.unwrapped.core
    np.testing.assert_allclose(core.u_max, 0.01 * core.v_ref, rtol=1e-15)
    assert core.weights == RewardWeights(r=0.2, cost_scale_v2=28.8)  # the rest: the default weights


def test_the_same_env_as_microgrid_v0_given_the_same_keywords():
    rl = gym.make(RL_ENV_ID, scenario="random_train")
    plain = gym.make("mg_envs/Microgrid-v0", scenario="random_train", **RL_DEFAULTS)
    rng = np.random.default_rng(3)
    o1, _ = rl.reset(seed=5)
    o2, _ = plain.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    for _ in range(30):
        a = rng.uniform(-1, 1, 5).astype(np.float32)
        s1, s2 = rl.step(a), plain.step(a)
        np.testing.assert_array_equal(s1[0], s2[0])
        assert s1[1] == s2[1]
        np.testing.assert_array_equal(s1[4]["u"], s2[4]["u"])


def test_with_the_input_held_the_reward_is_the_default_reward_over_ten():
    """u = 0 throughout: no input term, so only the cost scale differs (28.8 against 2.88 V^2)."""
    rl = gym.make(RL_ENV_ID)
    default = gym.make("mg_envs/Microgrid-v0")
    rl.reset(seed=0)
    default.reset(seed=0)
    zero = np.zeros(5, np.float32)
    for _ in range(60):  # past the load step at t = 5 s
        r1, r2 = rl.step(zero)[1], default.step(zero)[1]
        assert r1 == pytest.approx(r2 / 10, rel=1e-12) and r2 < 0


def test_a_full_action_is_a_hundredth_of_v_ref():
    env = gym.make(RL_ENV_ID)
    env.reset(seed=0)
    info = env.step(np.array([1, -1, 0.5, 0, -0.25], np.float32))[4]
    v_ref = env.unwrapped.core.v_ref
    np.testing.assert_allclose(info["u"], 0.01 * v_ref * np.array([1, -1, 0.5, 0, -0.25]), rtol=1e-12)


def test_keywords_override_the_defaults_and_weights_merge():
    assert rl_kwargs(reward_weights={"q": 2.0}) == {"u_max_frac": 0.01,
                                                     "reward_weights": {"r": 0.2, "cost_scale_v2": 28.8, "q": 2.0}}
    assert rl_kwargs(reward_weights={"r": 1.0})["reward_weights"]["r"] == 1.0
    weights = RewardWeights(q=3.0)
    assert rl_kwargs(reward_weights=weights)["reward_weights"] is weights
    env = gym.make(RL_ENV_ID, u_max_frac=0.05, max_episode_steps=7)
    env.reset(seed=0)
    core = env.unwrapped.core
    np.testing.assert_allclose(core.u_max, 0.05 * core.v_ref, rtol=1e-15)
    assert core.max_cycles == 7
    steps = 0
    while True:
        steps += 1
        _, _, term, trunc, _ = env.step(np.zeros(5, np.float32))
        if term or trunc:
            break
    assert steps == 7 and trunc


def test_pettingzoo_and_vector_faces_take_the_same_keywords():
    penv = microgrid_v0.parallel_env(**rl_kwargs(scenario="load_step"))
    assert penv.core.weights == RewardWeights(r=0.2, cost_scale_v2=28.8)
    vec = gym.make_vec(RL_ENV_ID, num_envs=3)
    assert type(vec) is MicrogridVectorEnv and vec.num_envs == 3
    np.testing.assert_allclose(vec.core.u_max, 0.01 * vec.core.v_ref, rtol=1e-15)


def test_a_misspelt_keyword_names_the_rl_id():
    with pytest.raises(TypeError, match=r"mg_envs/MicrogridRL-v0: unknown keyword 'senario' \(did you mean 'scenario'"):
        gym.make(RL_ENV_ID, senario="load_step")

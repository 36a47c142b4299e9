"""The RL side: the parameter-sharing SB3 VecEnv, training and checkpoints as policies."""

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from agents import load_policy  # noqa: E402
from agents.shared_vec_env import SharedPolicyVecEnv  # noqa: E402
from agents.train import TrainArgs, train  # noqa: E402
from mg_envs import microgrid_v0  # noqa: E402
from mg_envs.observation import OBS_DIM  # noqa: E402
from mg_envs.policy import rollout  # noqa: E402


def test_observations_are_the_agents_pettingzoo_observations_plus_their_id():
    venv = SharedPolicyVecEnv(2, scenario="load_step")
    venv.seed(7)
    obs = venv.reset()
    assert obs.shape == (10, OBS_DIM + 5)
    env = microgrid_v0.parallel_env(scenario="load_step")
    ref, _ = env.reset(seed=7)
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[i, :OBS_DIM], ref[agent])
        np.testing.assert_array_equal(obs[i, OBS_DIM:], np.eye(5)[i])
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 1)).astype(np.float32)
    obs, rew, dones, infos = venv.step(actions)
    ref, ref_rew, *_ = env.step({a: actions[i] for i, a in enumerate(env.possible_agents)})
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[i, :OBS_DIM], ref[agent])
        assert rew[i] == pytest.approx(ref_rew[agent], rel=1e-6)


def test_truncation_is_not_reported_as_termination_and_keeps_the_terminal_observation():
    venv = SharedPolicyVecEnv(1, scenario="load_step", max_cycles=3)
    venv.seed(0)
    venv.reset()
    zero = np.zeros((5, 1), np.float32)
    for _ in range(2):
        _, _, dones, _ = venv.step(zero)
        assert not dones.any()
    obs, _, dones, infos = venv.step(zero)
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (OBS_DIM + 5,)
        assert info["episode"]["l"] == 3
    # the returned observation is the reset one (flat start: zero voltage deviation)
    np.testing.assert_allclose(obs[:, 0], 0.0, atol=1e-6)


def test_same_seed_same_experience():
    def run(seed):
        venv = SharedPolicyVecEnv(2, scenario="random")
        venv.seed(seed)
        out = [venv.reset()]
        acts = np.random.default_rng(1).uniform(-1, 1, (20, 10, 1)).astype(np.float32)
        for a in acts:
            out.append(venv.step(a)[0])
        return np.array(out)

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_unknown_keyword_is_rejected():
    with pytest.raises(TypeError, match="unknown keyword 'scenaro'.*did you mean 'scenario'"):
        SharedPolicyVecEnv(1, scenaro="load_step")


def test_a_short_training_run_writes_a_checkpoint_that_acts_as_a_policy(tmp_path):
    out = train(TrainArgs(timesteps=640, n_grids=1, out=str(tmp_path / "ppo.zip")))
    with zipfile.ZipFile(out) as zf:
        meta = json.loads(zf.read("mg_envs.json"))
    assert meta["algo"] == "ppo" and meta["agent_id"] is True
    policy = load_policy(out)
    traj = rollout(policy, scenario="load_step", max_cycles=5, seed=0)
    assert traj.v.shape == (6, 5) and np.isfinite(traj.v).all()
    assert np.all(np.abs(traj.actions) <= 1.0)


@pytest.mark.parametrize("preset, bound_pct", [("paper", 0.2), ("stressed", 0.5)])
def test_shipped_checkpoints_restore_the_voltage_better_than_droop(preset, bound_pct):
    """The shipped agents were trained on the random split of their preset; on the paper's load
    step they must end closer to V_ref than droop alone (about 0.27-0.29 % above V_ref on paper,
    1-5 % below on stressed), within the bounds Koopman-DMPC is held to (0.1 % / 0.5 %, doubled
    on paper), and keep every voltage in the 0.95-1.05 band."""
    import agents

    policy = load_policy(Path(agents.__file__).parent / "checkpoints" / f"ppo_shared_{preset}.zip")
    traj = rollout(policy, scenario="load_step", preset=preset, seed=0)
    final = np.abs(traj.v[-1] / traj.v_ref_v - 1) * 100
    assert final.max() < bound_pct
    assert np.all(np.abs(traj.v / traj.v_ref_v - 1) < 0.05)


@pytest.mark.parametrize("content, message", [
    (b"not a zip", "not a stable-baselines3 zip file"),
    (None, "has no mg_envs.json entry"),
])
def test_bad_checkpoints_give_clear_errors(tmp_path, content, message):
    path = tmp_path / "bad.zip"
    if content is None:
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("data", "{}")
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=message):
        load_policy(path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(tmp_path / "missing.zip")

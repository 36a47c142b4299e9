"""The parameter-sharing VecEnv against the PettingZoo env, its episode ends, seeding, the
centralised critic and the training script's outputs."""

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

import mg_envs  # noqa: E402
from agents.shared_vec_env import SharedPolicyVecEnv  # noqa: E402
from agents.train import TrainArgs, check_args, deployable_actor, make_env, make_model, train  # noqa: E402
from mg_envs import microgrid_v0  # noqa: E402
from mg_envs.sim.observation import OBS_DIM  # noqa: E402

N = 5  # inverters of the paper's grid


def narrow_band_scenario() -> dict:
    """load_step with a failure band of +-5 % around V_ref: a full positive input leaves it in the
    first step (+6.5 %), zero input does not (+0.19 %)."""
    path = Path(mg_envs.__file__).parent / "data" / "scenarios" / "load_step.json"
    sc = json.loads(path.read_text())
    sc["initial"]["failure_band_frac"] = [0.95, 1.05]
    return sc


@pytest.mark.parametrize("global_state", [False, True])
def test_every_step_equals_the_pettingzoo_env_across_autoresets(global_state):
    """Two rows, random scenarios, 3 episodes of 4 steps: row r seeded s + r N is the PettingZoo
    env reset with that seed (later resets unseeded, from the same generator); observations bit
    for bit, rewards to float32, the state block is the env's state()."""
    seed, cycles = 11, 4
    venv = SharedPolicyVecEnv(2, global_state=global_state, scenario="random", max_cycles=cycles)
    venv.seed(seed)
    obs = venv.reset()
    envs = [microgrid_v0.parallel_env(scenario="random", max_cycles=cycles) for _ in range(2)]
    ref = [env.reset(seed=seed + r * N)[0] for r, env in enumerate(envs)]
    actions = np.random.default_rng(0).uniform(-1, 1, (3 * cycles, 2 * N, 1)).astype(np.float32)

    def check(obs, ref):
        for r, env in enumerate(envs):
            for i, agent in enumerate(env.possible_agents):
                k = r * N + i
                np.testing.assert_array_equal(obs[k, :OBS_DIM], ref[r][agent])
                np.testing.assert_array_equal(obs[k, OBS_DIM:OBS_DIM + N], np.eye(N)[i])
                if global_state:
                    np.testing.assert_array_equal(obs[k, OBS_DIM + N:], env.state())

    check(obs, ref)
    for t, a in enumerate(actions):
        obs, rew, dones, infos = venv.step(a)
        for r, env in enumerate(envs):
            o, rw, term, trunc, _ = env.step({ag: a[r * N + i] for i, ag in enumerate(env.possible_agents)})
            ended = (t + 1) % cycles == 0
            for i, agent in enumerate(env.possible_agents):
                k = r * N + i
                assert rew[k] == np.float32(rw[agent])
                assert bool(dones[k]) is ended is bool(trunc[agent])
                if ended:
                    np.testing.assert_array_equal(infos[k]["terminal_observation"][:OBS_DIM], o[agent])
            ref[r] = env.reset()[0] if ended else o
        check(obs, ref)


def test_the_scenario_end_is_a_truncation_with_the_terminal_observation():
    venv = SharedPolicyVecEnv(1, scenario="load_step", max_cycles=3)
    venv.seed(0)
    venv.reset()
    zero = np.zeros((N, 1), np.float32)
    for _ in range(2):
        _, _, dones, infos = venv.step(zero)
        assert not dones.any() and infos == [{}] * N
    obs, rew, dones, infos = venv.step(zero)
    env = microgrid_v0.parallel_env(scenario="load_step", max_cycles=3)
    env.reset(seed=0)
    for _ in range(3):
        last, rw, *_ = env.step({a: np.zeros(1, np.float32) for a in env.possible_agents})
    assert dones.all()
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True and "failure" not in info
        np.testing.assert_array_equal(info["terminal_observation"][:OBS_DIM], last[env.possible_agents[i]])
        assert info["episode"]["l"] == 3
    # the returned observation is the reset one: flat start, zero voltage deviation
    np.testing.assert_array_equal(obs[:, 0], 0.0)


def test_a_failure_is_a_termination_not_a_truncation():
    """With a +-5 % failure band, a full positive input on one row pushes its voltages out in
    the first step: that row terminates (TimeLimit.truncated False, the reason in the info),
    the other row, at zero input, goes on."""
    venv = SharedPolicyVecEnv(2, scenario=narrow_band_scenario())
    venv.seed(0)
    venv.reset()
    actions = np.zeros((2 * N, 1), np.float32)
    actions[:N] = 1.0
    obs, _, dones, infos = venv.step(actions)
    env = microgrid_v0.parallel_env(scenario=narrow_band_scenario())
    env.reset(seed=0)
    _, _, term, trunc, _ = env.step({a: np.ones(1, np.float32) for a in env.possible_agents})
    assert all(term.values()) and not any(trunc.values())
    assert dones[:N].all() and not dones[N:].any()
    for info in infos[:N]:
        assert info["TimeLimit.truncated"] is False
        assert info["failure"].startswith("voltage collapse: inverter_")
        assert info["episode"]["l"] == 1
    assert infos[N:] == [{}] * N
    np.testing.assert_array_equal(obs[:N, 0], 0.0)  # the failed row was reset


def test_the_same_seed_gives_the_same_experience_over_several_episodes():
    def run(seed):
        venv = SharedPolicyVecEnv(3, scenario="random", max_cycles=7)
        venv.seed(seed)
        obs, rews = [venv.reset()], []
        for a in np.random.default_rng(1).uniform(-1, 1, (20, 3 * N, 1)).astype(np.float32):
            o, r, d, _ = venv.step(a)
            obs.append(o)
            rews.append(r)
        return np.array(obs), np.array(rews)

    a, b = run(3), run(3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], run(4)[0])


def test_wrong_actions_are_named():
    from mg_envs.errors import ActionError

    venv = SharedPolicyVecEnv(2, scenario="load_step")
    venv.reset()
    with pytest.raises(ActionError, match=r"expected 10 actions \(shape \(10, 1\): 2 grids x 5 inverters\) but found shape \(5, 1\)"):
        venv.step(np.zeros((5, 1), np.float32))
    bad = np.zeros((10, 1), np.float32)
    bad[7] = np.nan
    with pytest.raises(ActionError, match=r"action for row 1, agent 'inverter_3' is nan"):
        venv.step(bad)


def test_unknown_keyword_is_rejected():
    with pytest.raises(TypeError, match="unknown keyword 'scenaro'.*did you mean 'scenario'"):
        SharedPolicyVecEnv(1, scenaro="load_step")


def central(**kw) -> TrainArgs:
    return TrainArgs(critic="central", n_grids=1, n_steps=32, batch_size=32, n_epochs=1, **kw)


def test_the_central_actor_ignores_the_state_and_the_critic_reads_it():
    args = central()
    model = make_model(args, make_env(args))
    rng = np.random.default_rng(0)
    obs = rng.uniform(-2, 2, (8, OBS_DIM + N + N * OBS_DIM)).astype(np.float32)
    other = obs.copy()
    other[:, OBS_DIM + N:] = rng.uniform(-2, 2, (8, N * OBS_DIM))
    policy = model.policy
    with torch.no_grad():
        a1 = policy.get_distribution(torch.as_tensor(obs)).distribution.mean
        a2 = policy.get_distribution(torch.as_tensor(other)).distribution.mean
        v1, v2 = policy.predict_values(torch.as_tensor(obs)), policy.predict_values(torch.as_tensor(other))
    np.testing.assert_array_equal(a1.numpy(), a2.numpy())
    assert np.abs(v1.numpy() - v2.numpy()).min() > 0
    assert policy.mlp_extractor.policy_net[0].in_features == OBS_DIM + N
    assert policy.mlp_extractor.value_net[0].in_features == N + N * OBS_DIM


def test_the_deployable_actor_acts_as_the_central_models_actor():
    args = central()
    model = make_model(args, make_env(args))
    with torch.no_grad():  # move the actor away from its initialisation
        for p in model.policy.mlp_extractor.policy_net.parameters():
            p.add_(torch.from_numpy(np.random.default_rng(5).normal(0, 0.3, tuple(p.shape)).astype(np.float32)))
    plain = deployable_actor(model, args)
    obs = np.random.default_rng(1).uniform(-3, 3, (40, OBS_DIM + N + N * OBS_DIM)).astype(np.float32)
    want = model.predict(obs, deterministic=True)[0]
    got = plain.predict(obs[:, :OBS_DIM + N], deterministic=True)[0]
    np.testing.assert_array_equal(got, want)
    assert plain.observation_space.shape == (OBS_DIM + N,)


@pytest.mark.parametrize("critic", ["shared", "central"])
def test_checkpoints_carry_their_own_name_and_summary(tmp_path, critic):
    from agents import load_policy
    from mg_envs.policy import rollout

    paths = [train(TrainArgs(critic=critic, preset=preset, timesteps=160, n_grids=1, n_steps=32, batch_size=32,
                             n_epochs=1, out=str(tmp_path / f"{preset}.zip"))) for preset in ("paper", "stressed")]
    for path, preset in zip(paths, ("paper", "stressed")):
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read("mg_envs.json"))
        # named by the file, the settings kept apart (never a shipped name)
        assert meta["name"] == preset and meta["settings"] == f"ppo-{critic}-{preset}" and meta["critic"] == critic
        summary = json.loads(path.with_suffix(".train.json").read_text())
        assert summary["name"] == meta["name"] and summary["agent_steps"] == 160
        assert summary["train"]["preset"] == preset
        policy = load_policy(path)
        assert policy.name == meta["name"]
        traj = rollout(policy, scenario="load_step", preset=preset, max_cycles=3, seed=0)
        assert np.isfinite(traj.v).all()  # and the env applied exactly the actions: none outside [-1, 1]
        np.testing.assert_allclose(traj.u[1:len(traj.actions) + 1], traj.actions * 0.1 * traj.v_ref_v, rtol=1e-12, atol=0)


@pytest.mark.parametrize("change, message", [
    ({"critic": "centra"}, r"critic='centra': expected one of \('shared', 'central'\)"),
    ({"critic": "central", "algo": "sac"}, r"critic='central' needs algo='ppo' \(got algo='sac'\)"),
    ({"n_steps": 0}, r"n_steps=0: expected an integer >= 1"),
    ({"gamma": 1.5}, r"gamma=1.5: expected a number in \(0, 1\]"),
])
def test_bad_training_arguments_are_named(change, message):
    with pytest.raises(ValueError, match=message):
        check_args(TrainArgs(**change))


def test_training_with_the_same_seed_gives_the_same_network(tmp_path):
    """Seeded envs, seeded network, one torch thread: a run repeats exactly (the shipped
    checkpoints can be regenerated bit for bit); another seed gives another network."""
    def weights(seed, name):
        path = train(TrainArgs(seed=seed, timesteps=320, n_grids=2, n_steps=32, batch_size=64, n_epochs=2,
                               out=str(tmp_path / name)))
        import stable_baselines3 as sb3

        return [p.detach().numpy().copy() for p in sb3.PPO.load(str(path), device="cpu").policy.parameters()]

    a, b, c = weights(0, "a.zip"), weights(0, "b.zip"), weights(1, "c.zip")
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, z) for x, z in zip(a, c))


@pytest.mark.parametrize("preset, bound_pct", [("paper", 0.2), ("stressed", 0.5)])
def test_shipped_central_critic_checkpoints_restore_the_voltage_better_than_droop(preset, bound_pct):
    """The actors trained with a centralised critic, on the paper's load step: closer to V_ref at
    the end than droop (about 0.27 % above on paper, 1-5 % below on stressed) and than the
    bounds Koopman-DMPC is held to (doubled on paper), every voltage within 5 % throughout."""
    import agents
    from agents import load_policy
    from mg_envs.policy import rollout

    policy = load_policy(Path(agents.__file__).parent / "checkpoints" / f"ppo_central_{preset}.zip")
    assert policy.name == f"ppo_central_{preset}" and policy.inference == "numpy"  # named by its file
    traj = rollout(policy, scenario="load_step", preset=preset, seed=0)
    assert np.abs(traj.v[-1] / traj.v_ref_v - 1).max() * 100 < bound_pct
    assert np.all(np.abs(traj.v / traj.v_ref_v - 1) < 0.05)

"""RLlib path: one PPO iteration on a local Ray instance, checkpoint, restore, evaluate.

Skipped when ray[rllib] is not installed (the ``rllib`` extra; .ci/test runs it in the
gymnasium 1.2.2 venv). Ray runs on the loopback interface with two CPUs and no dashboard.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray.rllib")
pytest.importorskip("torch")

import ray  # noqa: E402
import torch  # noqa: E402

from agents.rllib_policy import load_policy, read_meta  # noqa: E402
from agents.rllib_train import RLlibTrainArgs, check_args, init_ray, main as train_main, train  # noqa: E402
from mg_envs.microgrid_v0 import parallel_env  # noqa: E402
from mg_envs.policy import make_context, rollout  # noqa: E402
from mg_envs.sim.observation import OBS_DIM  # noqa: E402

N_INV = 5  # inverters of the paper's grid
#: one tiny PPO update: 200 env steps = 1000 agent-steps, two minibatches, one epoch
TINY = RLlibTrainArgs(timesteps=1, train_batch=200, minibatch=100, epochs=1, seed=3)


@pytest.fixture(scope="module")
def workdir():
    """One temporary folder for Ray's session files and every checkpoint, removed afterwards."""
    path = Path(tempfile.mkdtemp(prefix="mg_rllib_"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def local_ray(workdir):
    # agents.rllib_train.init_ray: no dashboard, loopback only, one string-hash seed for the workers
    init_ray(num_cpus=2, log_to_driver=False, _temp_dir=str(workdir / "ray"))
    assert ray.is_initialized()
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def shared_ckpt(local_ray, workdir):
    return train(replace(TINY, out=str(workdir / "shared")), log=lambda line: None)


def _weights(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_one_iteration_checkpoint_metadata(shared_ckpt):
    meta = read_meta(shared_ckpt)
    assert meta["name"] == "rllib-ppo-shared-paper"
    assert meta["modules"] == {f"inverter_{i}": "shared" for i in range(1, N_INV + 1)}
    assert meta["ray"] == ray.__version__
    (row,) = meta["history"]  # timesteps=1 stops after the first iteration
    assert row["iteration"] == 1
    # every inverter acts at every env step: agent-steps = env steps x 5, at least one batch
    assert row["agent_steps"] % N_INV == 0 and row["agent_steps"] >= TINY.train_batch * N_INV
    assert (shared_ckpt / "learner_group" / "learner" / "rl_module" / "shared").is_dir()


def test_restored_module_acts_deterministically_from_its_mean(shared_ckpt):
    policy = load_policy(shared_ckpt)
    (module,) = policy.modules.values()
    # one epoch of two Adam steps at lr 3e-4 moves the free log-std at most ~6e-4 from its start
    assert float(module.pi.log_std.detach()) == pytest.approx(TINY.log_std_init, abs=5e-3)
    env = parallel_env(scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    policy.reset(make_context(env))
    actions = policy.act(obs)
    x = torch.from_numpy(np.stack([obs[a] for a in env.possible_agents]))
    with torch.no_grad():
        mean = module.pi(module.encoder({"obs": x})["encoder_out"]["actor"])[:, 0].numpy()
    got = np.array([actions[a][0] for a in env.possible_agents])
    np.testing.assert_allclose(got, np.clip(mean, -1, 1), rtol=0, atol=1e-6)
    assert all(actions[a].shape == (1,) and actions[a].dtype == np.float32 for a in env.possible_agents)
    again = policy.act(obs)
    assert all(np.array_equal(actions[a], again[a]) for a in env.possible_agents)


def _same_weights(first, second) -> bool:
    a, b = (_weights(next(iter(load_policy(p).modules.values()))) for p in (first, second))
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_same_seed_same_weights(local_ray, shared_ckpt, workdir):
    again = train(replace(TINY, out=str(workdir / "again")), log=lambda line: None)
    assert _same_weights(shared_ckpt, again)
    # a remote env runner is a new process each time: the same weights need its hash seed fixed
    remote = [train(replace(TINY, num_env_runners=1, out=str(workdir / f"remote{k}")), log=lambda line: None)
              for k in range(2)]
    assert _same_weights(*remote)
    other = train(replace(TINY, seed=TINY.seed + 1, out=str(workdir / "other")), log=lambda line: None)
    assert not _same_weights(shared_ckpt, other)


def test_mg_eval_runs_the_checkpoint_folder(shared_ckpt, tmp_path):
    from importlib.metadata import entry_points

    # the installed mg-eval command, wherever its module lives
    (script,) = entry_points(group="console_scripts", name="mg-eval")
    mg_eval = script.load()
    code = mg_eval(["run", str(shared_ckpt), "--scenario", "load_step", "--preset", "paper", "--seed", "0",
                    "--out", str(tmp_path), "--no-plots", "--quiet"])
    assert code == 0
    (summary_file,) = tmp_path.glob("*/summary.json")
    assert summary_file.parent.name == "rllib-ppo-shared-paper"
    trajectory = rollout(load_policy(shared_ckpt), scenario="load_step", preset="paper", seed=0)
    expected = trajectory.metrics()["v_max_dev_pct"]
    (metrics_file,) = summary_file.parent.glob("load_step_paper_seed0.json")
    got = json.loads(metrics_file.read_text())
    found = got.get("metrics", got)["v_max_dev_pct"]
    assert found == pytest.approx(expected, rel=1e-9)


def test_per_inverter_on_a_remote_env_runner(local_ray, workdir):
    out = train(replace(TINY, policies="per-inverter", num_env_runners=1, out=str(workdir / "own")),
                log=lambda line: None)
    policy = load_policy(out)
    agents = [f"inverter_{i}" for i in range(1, N_INV + 1)]
    assert sorted(policy.modules) == agents
    assert policy.agent_modules == {a: a for a in agents}
    traj = rollout(policy, scenario="load_step", preset="paper", seed=0)
    assert np.all(np.isfinite(traj.u)) and np.ptp(traj.actions) > 0
    np.testing.assert_allclose(traj.u[1:len(traj.actions) + 1], traj.actions * 0.1 * traj.v_ref_v, rtol=1e-12, atol=0)
    other = parallel_env(grid="cigre_lv", scenario="load_step")  # 13 inverters
    other.reset(seed=0)
    with pytest.raises(ValueError, match=r"one network per inverter for \['inverter_1'.*but this env's agents are"):
        policy.reset(make_context(other))
    # without mg_envs.json the modules are matched by name, the same policy
    plain = _plain_copy(out, workdir / "own_plain")
    again = rollout(load_policy(plain), scenario="load_step", preset="paper", seed=0)
    np.testing.assert_array_equal(again.actions, traj.actions)
    # a module not named after an inverter cannot be matched: the error names what to write
    modules = plain.joinpath("learner_group", "learner", "rl_module")
    (modules / "inverter_1").rename(modules / "p1")
    renamed = load_policy(plain)
    env = parallel_env(scenario="load_step")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"no mg_envs\.json and the modules 'inverter_2' .*; no module is named after "
                                         r"\['inverter_1'\]\. .*write mg_envs\.json beside the checkpoint"):
        renamed.reset(make_context(env))


def test_rllib_runs_the_trip_scenario(local_ray):
    """RLlib's ParallelPettingZooEnv on faults/trip: the five agents at every step (no agent
    leaves, none is renamed), inverter_2's alive flag 0 during t = 3 ... 7 s, the episode truncated
    at the scenario's 100 steps; one PPO iteration on it samples whole 100-step episodes."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, EPISODE_LEN_MEAN
    from ray.tune.registry import register_env

    from agents.rllib_train import ENV_NAME, build_config, make_env
    from mg_envs.sim.observation import ALIVE

    agents = [f"inverter_{i}" for i in range(1, N_INV + 1)]
    env = ParallelPettingZooEnv(parallel_env(scenario="faults/trip"))
    obs, _ = env.reset(seed=0)
    alive = []
    for k in range(100):
        obs, rew, term, trunc, infos = env.step({a: np.zeros(1, np.float32) for a in agents})
        assert sorted(obs) == sorted(rew) == agents and not any(term.values())
        assert trunc["__all__"] == (k == 99)
        alive.append([obs[a][ALIVE] for a in agents])
        assert infos["inverter_2"]["alive"] == (not 30 <= k < 70)
    expected = np.ones((100, N_INV))
    expected[30:70, 1] = 0.0
    np.testing.assert_array_equal(alive, expected)
    args = replace(TINY, scenario="faults/trip", envs_per_runner=1)
    register_env(ENV_NAME, make_env)
    algo = build_config(args, agents).build_algo()
    try:
        result = algo.train()
    finally:
        algo.stop()
    assert result[ENV_RUNNER_RESULTS][EPISODE_LEN_MEAN] == 100


def test_env_runners_replay_no_other_runners_episodes():
    from ray.rllib.env.env_context import EnvContext

    from agents.rllib_train import env_config, make_env

    def first_obs(worker_index, seed):
        env = make_env(EnvContext({**env_config(TINY), "torch_threads": 1}, worker_index=worker_index))
        obs, _ = env.reset(seed=seed)
        return np.stack([obs[a] for a in sorted(obs)])

    # RLlib resets env i of runner w with seed + w + i: env 1 of runner 1 and env 0 of runner 2
    # both get seed + 2, yet must draw different random scenarios
    assert not np.array_equal(first_obs(1, 5), first_obs(2, 5))
    np.testing.assert_array_equal(first_obs(1, 5), first_obs(1, 5))


@pytest.mark.parametrize(("change", "match"), [
    ({"policies": "each"}, r"--policies 'each': expected one of shared, per-inverter"),
    ({"timesteps": 0}, r"--timesteps 0: expected an integer >= 1"),
    ({"num_env_runners": -1}, r"--num-env-runners -1: expected an integer >= 0"),
    ({"cpus_per_runner": 0.0}, r"--cpus-per-runner 0.0: expected a number > 0"),
    ({"train_batch": 15, "num_env_runners": 2}, r"--train-batch 15: expected at least one env step per env, "
                                                r">= 16 \(2 runner\(s\) x 8 envs\)"),
])
def test_bad_arguments_are_named(change, match):
    with pytest.raises(ValueError, match=match):
        check_args(replace(TINY, **change))


def test_cli_refuses_bad_policies_mode(capsys):
    with pytest.raises(SystemExit) as exc:
        train_main(["--policies", "each"])
    assert exc.value.code == 2
    assert "--policies 'each': expected one of shared, per-inverter" in capsys.readouterr().err


def test_folder_without_metadata_or_modules_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"has neither mg_envs\.json \(written by python -m agents\.rllib_train\) "
                                         r"nor RLlib's module folders learner_group/learner/rl_module/<module id>"):
        load_policy(tmp_path)
    (tmp_path / "mg_envs.json").write_text(json.dumps({"format": "sb3"}))
    with pytest.raises(ValueError, match=r"has format 'sb3', expected 'rllib'"):
        load_policy(tmp_path)
    with pytest.raises(ValueError, match="is not an RLlib checkpoint folder"):
        load_policy(tmp_path / "mg_envs.json")


def _plain_copy(checkpoint: Path, where: Path) -> Path:
    """A copy of ``checkpoint`` without mg_envs.json: what a user's own algo.save() leaves."""
    shutil.copytree(checkpoint, where)
    (where / "mg_envs.json").unlink()
    return where


def test_mg_eval_runs_a_plain_shared_checkpoint(shared_ckpt, workdir, tmp_path):
    from mg_envs.evaluation.cli import main as mg_eval

    plain = _plain_copy(shared_ckpt, workdir / "my_rllib_run")
    policy = load_policy(plain)
    assert policy.name == "my_rllib_run" and policy.agent_modules is None
    env = parallel_env(scenario="load_step", preset="paper")
    obs, _ = env.reset(seed=0)
    policy.reset(make_context(env))
    with_meta = load_policy(shared_ckpt)
    with_meta.reset(make_context(env))
    assert all(np.array_equal(policy.act(obs)[a], with_meta.act(obs)[a]) for a in env.possible_agents)
    # the one shared module drives any grid's inverters
    assert mg_eval(["run", str(plain), "--grid", "small6", "--scenario", "load_step", "--seed", "0",
                    "--out", str(tmp_path), "--no-plots", "--quiet"]) == 0
    (metrics_file,) = (tmp_path / "my_rllib_run").glob("*load_step*seed0.json")
    expected = rollout(load_policy(plain), grid="small6", scenario="load_step", seed=0).metrics()["v_max_dev_pct"]
    got = json.loads(metrics_file.read_text())
    assert got.get("metrics", got)["v_max_dev_pct"] == pytest.approx(expected, rel=1e-12)


def test_a_users_own_single_agent_checkpoint(local_ray, workdir, tmp_path, capsys):
    """PPO on the Gymnasium face from RLlib's own API, saved with algo.save(): one joint module."""
    import gymnasium as gym
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.tune.registry import register_env

    from mg_envs.evaluation.cli import main as mg_eval

    register_env("user_microgrid", lambda config: gym.make("mg_envs/Microgrid-v0", **config))
    config = (PPOConfig().environment("user_microgrid", env_config={"scenario": "load_step"})
              .env_runners(num_env_runners=0, num_envs_per_env_runner=1)
              .training(train_batch_size_per_learner=200, minibatch_size=100, num_epochs=1)
              .debugging(seed=0, log_level="ERROR"))
    algo = config.build_algo()
    try:
        algo.train()
        algo.save(str(workdir / "user_gym"))
    finally:
        algo.stop()
    policy = load_policy(workdir / "user_gym")
    (module,) = policy.modules.values()
    env = parallel_env(scenario="load_step")
    obs, _ = env.reset(seed=0)
    policy.reset(make_context(env))
    assert policy.joint
    actions = policy.act(obs)
    joint = torch.from_numpy(np.concatenate([obs[a] for a in env.possible_agents])[None, :])
    with torch.no_grad():
        out = module.forward_inference({"obs": joint})["action_dist_inputs"][0, :N_INV].numpy()
    np.testing.assert_allclose([actions[a][0] for a in env.possible_agents], np.clip(out, -1, 1), rtol=0, atol=1e-6)
    assert mg_eval(["run", str(workdir / "user_gym"), "--scenario", "load_step", "--seed", "0",
                    "--out", str(tmp_path), "--no-plots", "--quiet"]) == 0
    # on a grid of 13 inverters the joint module (5 inverters' observations in, 5 actions out) does not fit
    capsys.readouterr()
    assert mg_eval(["run", str(workdir / "user_gym"), "--grid", "cigre_lv", "--scenario", "load_step",
                    "--seed", "0", "--out", str(tmp_path), "--no-plots", "--quiet"]) != 0
    err = capsys.readouterr().err
    assert f"the modules 'default_policy' (observation {N_INV * OBS_DIM}, action {N_INV})" in err
    assert (f"all of them ({13 * OBS_DIM} values, 13 actions): evaluate it on the grid it was trained on "
            "(mg-eval --grid)") in err

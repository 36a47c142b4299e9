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
from mg_envs.sim.observation import OBS_DIM, select_fields  # noqa: E402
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
    # the env applied exactly the policy's actions: none was outside [-1, 1] (the env would have clipped it)
    np.testing.assert_allclose(traj.u[1:len(traj.actions) + 1], traj.actions * 0.1 * traj.v_ref_v, rtol=1e-12, atol=0)
    assert np.ptp(traj.actions) > 0  # and they depend on the observation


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


# --- fast inference ------------------------------------------------------------------------------

def shipped(preset: str) -> Path:
    import agents

    return Path(agents.__file__).parent / "checkpoints" / f"ppo_shared_{preset}.zip"


def sb3_actions(model, obs: np.ndarray) -> np.ndarray:
    return model.predict(obs, deterministic=True)[0]


@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_the_numpy_actor_of_a_shipped_checkpoint_equals_sb3_predict(preset):
    """Weights extracted once: the same deterministic action as SB3's predict to 1e-6 (measured
    at most 2.4e-7) on 8000 random observations from 0.1 to the full +-100 of the space."""
    policy = load_policy(shipped(preset))
    assert policy.inference == "numpy" and policy.actor.output == "clip"
    rng = np.random.default_rng(1)
    for scale in (0.1, 1.0, 10.0, 100.0):
        obs = rng.uniform(-scale, scale, (2000, len(policy.obs_fields) + 5)).astype(np.float32)
        np.testing.assert_allclose(policy.actor(obs), sb3_actions(policy.model, obs), rtol=0, atol=1e-6)


def test_the_fleet_act_equals_predict_with_the_ids_appended():
    """SB3Policy.act folds the one-hot ids into per-inverter biases; the actions for each
    inverter are SB3's for [obs_i, id_i]."""
    policy, reference = load_policy(shipped("stressed")), load_policy(shipped("stressed"), inference="sb3")
    assert reference.inference == "sb3"
    env = microgrid_v0.parallel_env(scenario="load_step", preset="stressed")
    obs, _ = env.reset(seed=0)
    from mg_envs.policy import make_context

    policy.reset(make_context(env))
    reference.reset(make_context(env))
    rng = np.random.default_rng(2)
    for _ in range(50):
        fake = {a: rng.uniform(-3, 3, OBS_DIM).astype(np.float32) for a in obs}
        got, want = policy.act(fake), reference.act(fake)
        own = select_fields(np.stack([fake[a] for a in policy.agents]), policy.obs_fields)  # its nine base fields
        stacked = np.concatenate([own, np.eye(5, dtype=np.float32)], axis=1)
        direct = sb3_actions(reference.model, stacked)
        for i, a in enumerate(policy.agents):
            assert got[a].shape == (1,) and got[a].dtype == np.float32
            np.testing.assert_allclose(got[a], want[a], rtol=0, atol=1e-6)
            np.testing.assert_allclose(got[a], direct[i], rtol=0, atol=1e-6)
    assert policy.last_act_time_s > 0 and not hasattr(policy, "last_cycle_time_s")


def test_numpy_and_sb3_inference_give_the_same_episode():
    a = rollout(load_policy(shipped("paper")), scenario="load_step", preset="paper", seed=0)
    b = rollout(load_policy(shipped("paper"), inference="sb3"), scenario="load_step", preset="paper", seed=0)
    np.testing.assert_allclose(a.actions, b.actions, rtol=0, atol=1e-6)
    assert np.isnan(a.cycle_time_s).all()  # one batched call for the fleet: no per-inverter time


def _pendulum():
    import gymnasium as gym

    return gym.make("Pendulum-v1")  # Box obs (3,), actions in [-2, 2]: clipping and rescaling show


@pytest.mark.parametrize("algo", ["ppo", "ppo_leaky_relu", "sac", "td3"])
def test_the_numpy_actor_matches_predict_for_each_algorithm_including_bounds(algo):
    """Untrained PPO (clipped to the bounds), SAC (tanh then rescale) and TD3 (tanh layer then
    rescale) on an action space of [-2, 2]. The last layer is redrawn so that the outputs go past
    tanh's [-1, 1] (SAC, TD3) or past the bounds (PPO, through its bias), with pre-activations
    small enough for float32 torch to be within 1e-6 of the exact value."""
    import stable_baselines3 as sb3
    import torch

    from agents.numpy_actor import NumpyActor

    kwargs = {"policy_kwargs": {"activation_fn": torch.nn.LeakyReLU}} if algo == "ppo_leaky_relu" else {}
    algo = algo[:3]
    cls = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]
    model = cls("MlpPolicy", _pendulum(), seed=0, device="cpu", **kwargs)
    last = {"ppo": lambda: model.policy.action_net, "sac": lambda: model.policy.actor.mu,
            "td3": lambda: model.policy.actor.mu[-2]}[algo]()
    sd, bias = {"ppo": (0.5, 1.8), "sac": (0.1, 0.0), "td3": (0.1, 0.0)}[algo]
    with torch.no_grad():
        last.weight.copy_(torch.from_numpy(np.random.default_rng(4).normal(0, sd, tuple(last.weight.shape))))
        last.bias.fill_(bias)
    actor = NumpyActor.from_sb3(model)
    obs = np.random.default_rng(3).uniform(-1, 1, (4000, 3)).astype(np.float32)
    want = sb3_actions(model, obs)
    np.testing.assert_allclose(actor(obs), want, rtol=0, atol=1e-6)
    assert np.all(np.abs(want) <= 2.0) and np.abs(want).max() > 1.0  # outside tanh's [-1, 1]: rescaled
    if algo == "ppo":
        assert np.mean(want == 2.0) > 0.05  # clipped (measured 8 % with LeakyReLU, more with tanh)


def test_an_unsupported_actor_falls_back_to_predict_or_says_why():
    import stable_baselines3 as sb3

    from agents.numpy_actor import NumpyActor, UnsupportedActor
    from agents.sb3_policy import SB3Policy

    model = sb3.PPO("MlpPolicy", _pendulum(), use_sde=True, seed=0, device="cpu")
    with pytest.raises(UnsupportedActor, match="action distribution StateDependentNoiseDistribution"):
        NumpyActor.from_sb3(model)
    auto = SB3Policy(model, "ppo-sde", agent_id=False)
    assert auto.inference == "sb3" and "StateDependentNoiseDistribution" in auto.unsupported_reason
    with pytest.raises(UnsupportedActor, match=r"ppo-sde: no numpy inference .* use inference='sb3'"):
        SB3Policy(model, "ppo-sde", agent_id=False, inference="numpy")
    with pytest.raises(ValueError, match=r"inference='numpi' \(did you mean 'numpy'\?\); expected one of"):
        load_policy(shipped("paper"), inference="numpi")


def test_docs_agents_carries_the_inference_table_of_the_results_file():
    """docs/agents.md holds what bench_policies.py writes from benchmarks/results_policies.json."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_policies", root / "benchmarks" / "bench_policies.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    results = json.loads((root / "benchmarks" / "results_policies.json").read_text())
    assert bench.write_docs(results, check=True) is False


# --- actor files: inference without torch ----------------------------------------------------------
SHIPPED_STEMS = ("ppo_shared_paper", "ppo_shared_stressed", "ppo_central_paper", "ppo_central_stressed",
                 "ppo_shared_faults_paper", "ppo_shared_faults_stressed")


def _checkpoint(stem: str) -> Path:
    import agents

    return Path(agents.__file__).parent / "checkpoints" / f"{stem}.zip"


@pytest.mark.parametrize("stem", SHIPPED_STEMS)
def test_the_shipped_actor_file_holds_the_checkpoints_actor_and_acts_as_sb3_predict(stem):
    """The .npz beside each shipped .zip: the very float32 weights NumpyActor.from_sb3 extracts
    (bit for bit), written from that .zip (its checksum), and actions within 1e-6 of SB3's
    deterministic predict on [obs | id] over 8000 observations up to the space's +-100."""
    import agents
    from agents.actor_policy import load_actor_policy

    zip_path = _checkpoint(stem)
    sb3_policy = load_policy(zip_path)
    npz = load_actor_policy(agents.actor_file(zip_path))
    assert npz.name == stem and npz.agent_id is True
    assert len(npz.actor.layers) == len(sb3_policy.actor.layers)
    for mine, theirs in zip(npz.actor.layers, sb3_policy.actor.layers):
        np.testing.assert_array_equal(mine.weight, theirs.weight)
        np.testing.assert_array_equal(mine.bias, theirs.bias)
        assert (mine.activation is None) == (theirs.activation is None)
    rng = np.random.default_rng(5)
    for scale in (0.1, 1.0, 10.0, 100.0):
        obs = rng.uniform(-scale, scale, (2000, len(npz.obs_fields) + 5)).astype(np.float32)
        np.testing.assert_array_equal(npz.actor(obs), sb3_policy.actor(obs))
        np.testing.assert_allclose(npz.actor(obs), sb3_actions(sb3_policy.model, obs), rtol=0, atol=1e-6)
    from agents.export_actors import main as export_main

    assert export_main(["--check", str(zip_path)]) == 0


def test_without_torch_a_checkpoint_runs_its_actor_file_and_gives_the_same_episode(monkeypatch, tmp_path):
    import agents
    from agents.actor_policy import ActorPolicy
    from agents.checkpoint_check import CheckpointError

    zip_path = _checkpoint("ppo_shared_faults_paper")
    with_torch = rollout(load_policy(zip_path), scenario="faults/trip", preset="paper", seed=0)
    monkeypatch.setattr(agents, "rl_extra_installed", lambda: False)
    policy = load_policy(zip_path)
    assert type(policy) is ActorPolicy and policy.name == "ppo_shared_faults_paper"
    without = rollout(policy, scenario="faults/trip", preset="paper", seed=0)
    np.testing.assert_array_equal(without.actions, with_torch.actions)
    np.testing.assert_array_equal(without.v, with_torch.v)
    # a checkpoint without its actor file names the extra and the export command
    lone = tmp_path / "lone.zip"
    lone.write_bytes(zip_path.read_bytes())
    with pytest.raises(ImportError, match=r"needs the rl extra .*or its actor file lone.npz beside it "
                                          r"\(python -m agents.export_actors"):
        load_policy(lone)
    # an actor file exported from another checkpoint is refused
    agents.actor_file(lone).write_bytes(agents.actor_file(_checkpoint("ppo_shared_paper")).read_bytes())
    with pytest.raises(CheckpointError, match="was not written from .*lone.zip .*checksum differs.*export_actors"):
        load_policy(lone)


@pytest.mark.parametrize("content, message", [
    (b"not a zip", "is not a .npz file written by NumpyActor.save"),
    ("meta", "format 'other'; expected 'mg_envs-numpy-actor-1'"),
    ("layers", "layer 1 is missing or its weights do not chain"),
])
def test_bad_actor_files_give_clear_errors(tmp_path, content, message):
    from agents.actor_policy import load_actor_policy
    from agents.numpy_actor import ActorFileError

    good = np.load(_checkpoint("ppo_shared_paper").with_suffix(".npz"))
    arrays = {k: good[k] for k in good.files}
    path = tmp_path / "bad.npz"
    if content == "meta":
        arrays["meta"] = np.array(json.dumps({"format": "other"}))
    elif content == "layers":
        arrays["w1"] = arrays["w1"][:3]
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        np.savez(path, **arrays)
    with pytest.raises(ActorFileError, match=message):
        load_actor_policy(path)


def test_a_trained_checkpoint_is_named_by_its_file_and_ships_its_actor_file(tmp_path, monkeypatch):
    import agents
    from agents.actor_policy import load_actor_policy
    from agents.train import TrainArgs

    monkeypatch.chdir(tmp_path)
    args = TrainArgs(timesteps=640, n_grids=1)
    assert args.checkpoint_path() == Path("checkpoints") / "ppo_shared_paper.zip"  # not agents/checkpoints/
    assert args.settings_tag == "ppo-shared-paper" and args.name == "ppo_shared_paper"
    out = train(TrainArgs(timesteps=640, n_grids=1, out=str(tmp_path / "my_ppo.zip")), progress=False)
    with zipfile.ZipFile(out) as zf:
        meta = json.loads(zf.read("mg_envs.json"))
    assert meta["name"] == "my_ppo" and meta["settings"] == "ppo-shared-paper"
    summary = json.loads(out.with_suffix(".train.json").read_text())
    assert summary["name"] == "my_ppo" and summary["train"]["torch_threads"] == 1
    sb3_policy, npz = load_policy(out), load_actor_policy(agents.actor_file(out))
    assert sb3_policy.name == npz.name == "my_ppo"
    obs = np.random.default_rng(0).uniform(-1, 1, (100, OBS_DIM + 5)).astype(np.float32)
    np.testing.assert_array_equal(npz.actor(obs), sb3_policy.actor(obs))
    with pytest.raises(ValueError, match=r"out='my_ppo': expected a path ending in .zip"):
        train(TrainArgs(timesteps=640, n_grids=1, out="my_ppo"))


def test_training_shows_a_bar_with_agent_steps_per_second_and_the_mean_return(tmp_path, capsys):
    from agents.train import main as train_main

    assert train_main(["--timesteps", "1280", "--n-grids", "1", "--n-steps", "128", "--batch-size", "128",
                       "--out", str(tmp_path / "p.zip")]) == 0
    captured = capsys.readouterr()
    bar = captured.err.replace("\r", "\n")
    assert "training p: 100%" in bar and "agent-steps/s" in bar and "mean episode return -" in bar
    assert captured.out.startswith(f"{tmp_path / 'p.zip'} (policy p: mg-eval run ")

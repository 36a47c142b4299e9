"""The lean PPO loop against stable-baselines3's PPO: the same rollouts, advantages and loss, and
checkpoints that load as SB3's; the numba tanh against torch's."""

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

import mg_envs  # noqa: E402
from agents.fast_tanh import fast_tanh, sequential_forward  # noqa: E402
from agents.lean_ppo import LeanPPO  # noqa: E402
from agents.shared_vec_env import SharedPolicyVecEnv  # noqa: E402
from agents.train import TrainArgs, check_args, make_env, make_model, train  # noqa: E402
from mg_envs.sim.observation import OBS_DIM  # noqa: E402


def test_the_numba_tanh_is_tanh_and_differentiates_as_tanh():
    x = torch.cat([torch.linspace(-12, 12, 20001), torch.tensor([0.0, -0.0, 7.9, -7.9, 30.0, -30.0])])
    exact = torch.tanh(x.double())
    assert float((fast_tanh(x).double() - exact).abs().max()) < 5e-7
    assert math.isnan(float(fast_tanh(torch.tensor([float("nan")]))[0]))
    a = x.clone().requires_grad_(True)
    b = x.clone().requires_grad_(True)
    fast_tanh(a).sum().backward()
    torch.tanh(b).sum().backward()
    np.testing.assert_allclose(a.grad.numpy(), b.grad.numpy(), atol=1e-6)  # 1 - tanh^2
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2), torch.nn.ReLU())
    inp = torch.randn(50, 3)
    np.testing.assert_allclose(sequential_forward(net, inp).detach().numpy(), net(inp).detach().numpy(), atol=1e-6)


def _pair(scenario, max_cycles, n_grids=2, n_steps=8, seed=3):
    """An SB3 PPO and a LeanPPO with the same initial network and seeded envs, both with a
    deterministic policy (log-std -20), so that their rollouts are the same trajectories."""
    args = TrainArgs(n_grids=n_grids, n_steps=n_steps, batch_size=n_grids * 5 * n_steps, n_epochs=1, seed=seed,
                     scenario=scenario, trainer="sb3")
    kw = {"scenario": scenario, "reward_weights": {"r": args.r_weight}, "max_cycles": max_cycles}
    from stable_baselines3.common.vec_env import VecMonitor

    sb3_env = VecMonitor(SharedPolicyVecEnv(n_grids, **kw))
    sb3_env.seed(seed)
    sb3 = make_model(args, sb3_env)
    lean_env = SharedPolicyVecEnv(n_grids, **kw)
    lean_env.seed(seed)
    lean_model = make_model(args, lean_env)
    lean_model.policy.load_state_dict(sb3.policy.state_dict())
    for m in (sb3, lean_model):
        with torch.no_grad():
            m.policy.log_std.fill_(-20.0)
    return sb3, LeanPPO(lean_model, lean_env, seed=seed)


def narrow_band_scenario() -> dict:
    """load_step with a failure band of +-5 %: a full positive input leaves it in the first step."""
    sc = json.loads((Path(mg_envs.__file__).parent / "data" / "scenarios" / "load_step.json").read_text())
    sc["initial"]["failure_band_frac"] = [0.95, 1.05]
    return sc


@pytest.mark.parametrize("case", ["truncations", "failures"])
def test_a_rollout_gives_sb3s_rewards_values_and_advantages(case):
    """Random scenarios cut at 3 steps (truncations, bootstrapped with gamma V(terminal obs)) or a
    +-5 % band left in every first step (terminations, not bootstrapped): SB3's rollout buffer
    and the lean loop's hold the same rewards, values, episode starts, GAE advantages and
    returns, and the lean loop took the same actions."""
    scenario, cycles = ("random", 3) if case == "truncations" else (narrow_band_scenario(), None)
    sb3, lean = _pair(scenario, cycles)
    if case == "failures":  # a mean action of +5, clipped to +1: the band is left at once
        for policy in (sb3.policy, lean.policy):
            with torch.no_grad():
                policy.action_net.bias.fill_(5.0)
    _, callback = sb3._setup_learn(10_000, callback=None)
    callback.on_training_start(locals(), globals())
    sb3.collect_rollouts(sb3.env, callback, sb3.rollout_buffer, n_rollout_steps=sb3.n_steps)
    last_v, last_d = lean.collect()
    adv, ret = lean.advantages(last_v, last_d)
    buf = sb3.rollout_buffer
    starts = buf.episode_starts
    assert starts[1:].any()  # episodes did end inside the rollout
    np.testing.assert_array_equal(lean.buf_start.numpy(), starts)
    np.testing.assert_allclose(lean.buf_obs.numpy(), buf.observations, atol=1e-5)
    np.testing.assert_allclose(lean.buf_act.numpy().clip(-1, 1), buf.actions[..., 0].clip(-1, 1), atol=1e-5)
    np.testing.assert_allclose(lean.buf_val.numpy(), buf.values, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lean.buf_rew.numpy(), buf.rewards, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(adv.numpy(), buf.advantages, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ret.numpy(), buf.returns, rtol=1e-4, atol=1e-5)
    if case == "failures":  # every step ends an episode, none is bootstrapped: reward = the env's reward
        assert starts[1:].all()
    else:
        cut = np.flatnonzero(starts[1:, 0])  # steps after which grid 0 was truncated
        assert cut.size and not np.allclose(lean.buf_rew.numpy()[cut], 0.0)


def test_the_minibatch_loss_is_sb3s():
    """On one minibatch, the clipped surrogate, the value loss and the entropy term computed from
    SB3's own ``evaluate_actions`` (its PPO.train's formula) equal the lean loop's loss."""
    args = TrainArgs(n_grids=2, n_steps=16, batch_size=160, seed=1)
    env = SharedPolicyVecEnv(2, scenario="random", reward_weights={"r": 0.2})
    env.seed(1)
    lean = LeanPPO(make_model(args, env), env, seed=1)
    lean.ent_coef = 0.01  # the entropy term too
    last_v, last_d = lean.collect()
    adv, ret = lean.advantages(last_v, last_d)
    obs, act = lean.buf_obs.reshape(160, -1), lean.buf_act.reshape(-1)
    old = lean.buf_logp.reshape(-1) + 0.05 * torch.randn(160, generator=torch.Generator().manual_seed(0))
    a, r = adv.reshape(-1), ret.reshape(-1)
    with torch.no_grad():  # move the network off the collecting one, so that the ratios are not 1
        for p in lean.policy.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
    loss, *_ = lean.minibatch_loss(obs, act, old, a, r)
    values, log_prob, entropy = lean.policy.evaluate_actions(obs, act[:, None])
    an = (a - a.mean()) / (a.std() + 1e-8)
    ratio = torch.exp(log_prob - old)
    ref = (-torch.min(an * ratio, an * torch.clamp(ratio, 0.8, 1.2)).mean() - 0.01 * entropy.mean()
           + 0.5 * torch.nn.functional.mse_loss(r, values.flatten()))
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    assert not torch.allclose(ratio, torch.ones_like(ratio), atol=1e-3)


def test_a_lean_checkpoint_loads_and_evaluates_as_an_sb3_one(tmp_path):
    """The lean loop trains the SB3 model's own policy: the checkpoint is SB3's format, its
    numpy actor (the .npz beside it) gives SB3 predict's actions, and the summary says which
    loop ran and where its time went."""
    from stable_baselines3 import PPO

    from agents import load_policy

    out = train(TrainArgs(timesteps=640, n_grids=2, n_steps=32, batch_size=64, n_epochs=2,
                          out=str(tmp_path / "lean.zip")), progress=False)
    summary = json.loads(out.with_suffix(".train.json").read_text())
    assert summary["loop"] == "lean" and summary["agent_steps"] == 640
    assert set(summary["timing_s"]) >= {"env", "inference", "rollout", "update"}
    model = PPO.load(str(out), device="cpu")
    assert model.num_timesteps == 640
    obs = np.random.default_rng(0).uniform(-1, 1, (64, OBS_DIM + 5)).astype(np.float32)
    policy = load_policy(out)
    np.testing.assert_allclose(policy.actor(obs), model.predict(obs, deterministic=True)[0], atol=1e-6)
    with zipfile.ZipFile(out) as zf:
        assert json.loads(zf.read("mg_envs.json"))["train"]["trainer"] == "auto"
    assert out.with_suffix(".npz").is_file()


def test_the_same_seed_gives_the_same_lean_run_and_sb3_still_runs(tmp_path):
    def weights(name, **kw):
        path = train(TrainArgs(timesteps=320, n_grids=2, n_steps=32, batch_size=64, n_epochs=2, out=str(tmp_path / name),
                               **kw), progress=False)
        from stable_baselines3 import PPO

        return [p.detach().numpy().copy() for p in PPO.load(str(path), device="cpu").policy.parameters()]

    a, b = weights("a.zip"), weights("b.zip")
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = weights("c.zip", trainer="sb3")
    assert any(not np.array_equal(x, z) for x, z in zip(a, c))  # another loop, other random draws


@pytest.mark.parametrize("change, message", [
    ({"trainer": "lena"}, r"trainer='lena': expected one of \('auto', 'lean', 'sb3'\)"),
    ({"trainer": "lean", "algo": "sac"}, r"trainer='lean' trains PPO only \(got algo='sac'\)"),
    ({"pretrain": "dmpc", "algo": "td3"}, r"pretrain='dmpc' needs algo='ppo' \(got algo='td3'\)"),
    ({"pretrain": "bc"}, r"pretrain='bc': expected one of \('none', 'dmpc'\)"),
    ({"net_arch": "64,x"}, r"net_arch='64,x': expected comma-separated layer sizes >= 1"),
    ({"bc_steps": 0}, r"bc_steps=0: expected an integer >= 1"),
    ({"eval_every": -1}, r"eval_every=-1: expected an integer >= 0"),
])
def test_bad_new_training_arguments_are_named(change, message):
    with pytest.raises(ValueError, match=message):
        check_args(TrainArgs(**change))


def test_the_network_size_is_an_argument(tmp_path):
    from stable_baselines3 import PPO

    out = train(TrainArgs(timesteps=160, n_grids=1, n_steps=32, batch_size=32, n_epochs=1, net_arch="32,16",
                          out=str(tmp_path / "small.zip")), progress=False)
    shapes = [tuple(p.shape) for p in PPO.load(str(out), device="cpu").policy.mlp_extractor.policy_net.parameters()]
    assert shapes == [(32, OBS_DIM + 5), (32,), (16, 32), (16,)]  # every field and the one-hot id


def test_the_sb3_env_helper_still_builds_the_monitored_vecenv():
    env = make_env(TrainArgs(n_grids=1))
    assert type(env).__name__ == "VecMonitor" and env.num_envs == 5

"""Other MARL libraries on the env as shipped (no user-side wrapper): TorchRL's PettingZoo wrapper,
Tianshou 2.x, SuperSuit and skrl (RLlib: tests/test_rllib.py).

Each test runs the recipe of docs/marl.md, on the fault scenarios with trips too (``faults/trip``,
``faults/random_train``) unchanged: the agents keep their names through a trip, so every library
sees the same N agents at every step, the tripped one flagged by its observation's ``alive``
field (and ``infos[agent]["alive"]``). They skip when the library is not installed
(``pip install 'mg-envs[marl]'``; Tianshou 2 pins deepdiff < 8, which pandapower >= 3.2 refuses,
so the ``all`` extra leaves it out and CI runs it in the BenchMARL venv, see .ci/test).
"""

from __future__ import annotations

import numpy as np
import pytest

from mg_envs import microgrid_v0
from mg_envs.sim.observation import ALIVE, OBS_DIM

N_STEPS = 30
#: faults/trip: inverter_2 (index 1) is out during the steps that start at 3.0 ... 6.9 s
TRIP_OUT = range(30, 70)
TRIP_STEPS = 100


def _trip_alive(n_steps: int = TRIP_STEPS) -> np.ndarray:
    """(n_steps, 5) the alive flags after each step of faults/trip."""
    alive = np.ones((n_steps, 5))
    alive[list(TRIP_OUT), 1] = 0.0
    return alive


@pytest.mark.parametrize("scenario", ["load_step", "random_train"])
def test_torchrl_pettingzoo_wrapper_rollout_and_specs(scenario):
    pytest.importorskip("torchrl")
    import torch
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    check_env_specs(PettingZooWrapper(env=microgrid_v0.parallel_env(scenario=scenario), use_mask=False), seed=0)
    # return_state: the global state for a centralised critic, sized by the env's state_space
    env = PettingZooWrapper(env=microgrid_v0.parallel_env(scenario=scenario), use_mask=False, return_state=True)
    check_env_specs(env, seed=0)
    assert env.observation_spec["state"].shape == (5 * OBS_DIM,)
    assert env.group_map == {"inverter": [f"inverter_{i}" for i in range(1, 6)]}
    td = env.rollout(N_STEPS, break_when_any_done=False, auto_reset=False, tensordict=env.reset(seed=3))
    assert td.batch_size == torch.Size([N_STEPS])
    assert set(td["next", "inverter", "info"].keys()) == set(microgrid_v0.INFO_KEYS)
    assert td["next", "inverter", "observation"].shape == (N_STEPS, 5, OBS_DIM)
    assert td["next", "state"].shape == (N_STEPS, 5 * OBS_DIM)
    # the same actions replayed on the PettingZoo env give the same rewards, voltages and state
    pz = microgrid_v0.parallel_env(scenario=scenario)
    pz.reset(seed=3)
    actions = td["inverter", "action"].numpy()
    for k in range(N_STEPS):
        obs, rew, *_, infos = pz.step({a: actions[k, i] for i, a in enumerate(pz.possible_agents)})
        np.testing.assert_allclose(td["next", "inverter", "reward"][k, :, 0].numpy(),
                                   [rew[a] for a in pz.possible_agents], rtol=1e-6)
        np.testing.assert_allclose(td["next", "inverter", "info", "v"][k].numpy(),
                                   [infos[a]["v"] for a in pz.possible_agents], rtol=1e-6)
        np.testing.assert_array_equal(td["next", "state"][k].numpy(), pz.state())


def test_tianshou_2_collector_and_one_ppo_update():
    """Tianshou 2.x: the AEC env through its PettingZooEnv, one PPO shared by every inverter
    (MultiAgentOnPolicyAlgorithm given the same algorithm for each agent), a collector over two
    envs and one update that moves the actor's weights."""
    pytest.importorskip("tianshou", minversion="2.0")
    import torch
    from tianshou.algorithm import PPO
    from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
    from tianshou.algorithm.multiagent.marl import MultiAgentOnPolicyAlgorithm
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic
    from tianshou.utils.torch_utils import policy_within_training_step, torch_train_mode
    from torch.distributions import Independent, Normal

    def make_env():
        return PettingZooEnv(microgrid_v0.env(scenario="random_train", max_cycles=20))

    def dist(loc_scale):
        loc, scale = loc_scale
        return Independent(Normal(loc, scale), 1)

    env = make_env()
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(0)
    actor = ContinuousActorProbabilistic(preprocess_net=Net(state_shape=obs_dim, hidden_sizes=[32]),
                                         action_shape=act_dim, unbounded=True)
    critic = ContinuousCritic(preprocess_net=Net(state_shape=obs_dim, hidden_sizes=[32]))
    # the env's actions already are [-1, 1]: no scaling, Gaussian samples clipped into the box
    policy = ProbabilisticActorPolicy(actor=actor, dist_fn=dist, action_space=env.action_space, action_scaling=False)
    shared = PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=3e-4))
    algorithm = MultiAgentOnPolicyAlgorithm(algorithms=[shared] * len(env.agents), env=env)
    envs = DummyVectorEnv([make_env for _ in range(2)])
    envs.seed(0)
    collector = Collector(algorithm, envs, VectorReplayBuffer(1000, 2))
    collector.reset()
    result = collector.collect(n_step=400)
    # 20 cycles of 5 agents: each episode is 100 AEC steps, so 400 steps are 4 whole episodes
    assert result.n_collected_steps == 400 and result.n_collected_episodes == 4
    assert result.lens.tolist() == [100] * 4 and result.returns.shape == (4, 5)
    assert (result.returns < 0).all()  # minus a cost at every step
    buf = collector.buffer
    assert set(buf.info.keys()) == set(microgrid_v0.INFO_KEYS) | {"env_id"}
    assert len(buf) == 400 and buf.obs.obs.shape[1:] == (OBS_DIM,) and buf.rew.shape[1:] == (5,)
    # PettingZoo's AEC form fills the rewards at the last agent's turn of a cycle and clears them at
    # the next turn, and Tianshou stores that dict: only inverter_5's transitions carry rewards
    ids, rew = buf.obs.agent_id[:100], buf.rew[:100]  # the first episode of env 0
    last = ids == "inverter_5"
    assert last.sum() == 20 and (rew[~last] == 0).all() and (rew[last] < 0).all()
    before = [p.detach().clone() for p in actor.parameters()]
    with policy_within_training_step(algorithm.policy), torch_train_mode(algorithm):
        algorithm.update(buffer=buf, batch_size=64, repeat=1)
    assert all(torch.isfinite(p).all() for p in actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters()))


def test_supersuit_vector_env_is_the_pettingzoo_env_with_truncation():
    """SuperSuit's vector env (every agent of two copies one Gymnasium sub-env): the same
    observations and rewards as the PettingZoo env, truncated (not terminated) at max_cycles
    and reset automatically."""
    ss = pytest.importorskip("supersuit")
    cycles = 6
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(microgrid_v0.parallel_env(max_cycles=cycles)), 2,
                                 num_cpus=0, base_class="gymnasium")
    assert venv.num_envs == 10
    obs, _ = venv.reset(seed=0)
    pz = microgrid_v0.parallel_env(max_cycles=cycles)
    ref, _ = pz.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (cycles + 2, 10, 1)).astype(np.float32)
    for t, a in enumerate(actions):
        np.testing.assert_array_equal(obs[:5], np.stack(list(ref.values())))
        obs, rew, term, trunc, _ = venv.step(a)
        ref, r, _, tr, _ = pz.step({agent: a[i] for i, agent in enumerate(pz.possible_agents)})
        np.testing.assert_allclose(rew[:5], list(r.values()), rtol=1e-6)
        ended = t + 1 == cycles
        assert trunc.tolist() == [ended] * 10 and not term.any()
        if ended:
            ref, _ = pz.reset()  # SuperSuit's reset draws no seed: the load_step episode is fixed


def test_skrl_pettingzoo_wrapper_steps_the_env():
    """skrl's PettingZoo wrapper reads the ``observation_spaces`` / ``action_spaces`` dicts (the
    PettingZoo convention since 1.22): rewards and the state equal the env's."""
    pytest.importorskip("skrl")
    import torch
    from skrl.envs.wrappers.torch import wrap_env

    pz = microgrid_v0.parallel_env(max_cycles=5)
    assert pz.observation_spaces == {a: pz.observation_space(a) for a in pz.possible_agents}
    assert pz.action_spaces == {a: pz.action_space(a) for a in pz.possible_agents}
    env = wrap_env(pz, wrapper="pettingzoo")
    obs, _ = env.reset()
    ref = microgrid_v0.parallel_env(max_cycles=5)
    ref.reset(seed=None)
    assert {a: o.shape for a, o in obs.items()} == {a: torch.Size([1, OBS_DIM]) for a in pz.possible_agents}
    for _ in range(5):
        actions = {a: torch.full((1, 1), 0.3) for a in pz.possible_agents}
        _, rew, term, trunc, _ = env.step(actions)
        _, r, *_ = ref.step({a: np.full(1, 0.3, np.float32) for a in pz.possible_agents})
        for a in pz.possible_agents:
            assert rew[a].item() == pytest.approx(r[a], rel=1e-6)
        np.testing.assert_array_equal(env.state()[pz.possible_agents[0]].numpy()[0], ref.state())
    assert all(t.item() for t in trunc.values()) and not any(t.item() for t in term.values())


# ------------------------------------------------------------------ trips, unchanged, in every library
def test_torchrl_pettingzoo_wrapper_runs_the_trip_scenario():
    """TorchRL's PettingZooWrapper (parallel) builds on faults/trip (it failed with KeyError
    'inverter_1.r1' when a reconnection renamed the agent), runs the whole episode with five agents,
    and its observation and info tensors carry inverter_2's alive flag at the scenario's times."""
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(env=microgrid_v0.parallel_env(scenario="faults/trip"), use_mask=False, return_state=True)
    check_env_specs(env, seed=0)
    assert env.group_map == {"inverter": [f"inverter_{i}" for i in range(1, 6)]}
    td = env.rollout(TRIP_STEPS + 10, break_when_any_done=True, auto_reset=False, tensordict=env.reset(seed=0))
    assert td.batch_size == (TRIP_STEPS,)  # ends at the scenario's 100 steps, not at the trip
    nxt = td["next"]
    np.testing.assert_array_equal(nxt["inverter", "observation"][..., ALIVE].numpy(), _trip_alive())
    np.testing.assert_array_equal(nxt["inverter", "info", "alive"].numpy(), _trip_alive().astype(bool))
    np.testing.assert_array_equal(nxt["state"][:, ALIVE::OBS_DIM].numpy(), _trip_alive())
    assert (nxt["inverter", "reward"][list(TRIP_OUT), 1] == 0).all() and (nxt["inverter", "reward"][:30] < 0).all()
    assert not nxt["inverter", "terminated"].any()
    assert nxt["inverter", "truncated"][-1].all() and not nxt["inverter", "truncated"][:-1].any()


def test_torchrl_pettingzoo_wrapper_runs_the_random_fault_split():
    """faults/random_train (random trips among other faults): the wrapper's episode, replayed on
    the PettingZoo env with the same seed and actions, gives the same alive flags and rewards."""
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    env = PettingZooWrapper(env=microgrid_v0.parallel_env(scenario="faults/random_train"), use_mask=False)
    seen_trip = False
    for seed in range(6):
        td = env.rollout(TRIP_STEPS + 10, break_when_any_done=True, auto_reset=False, tensordict=env.reset(seed=seed))
        pz = microgrid_v0.parallel_env(scenario="faults/random_train")
        pz.reset(seed=seed)
        actions = td["inverter", "action"].numpy()
        for k in range(td.batch_size[0]):
            obs, rew, term, trunc, infos = pz.step({a: actions[k, i] for i, a in enumerate(pz.possible_agents)})
            np.testing.assert_array_equal(td["next", "inverter", "info", "alive"][k].numpy(),
                                          [infos[a]["alive"] for a in pz.possible_agents])
            np.testing.assert_allclose(td["next", "inverter", "reward"][k, :, 0].numpy(),
                                       [rew[a] for a in pz.possible_agents], rtol=1e-6)
        seen_trip |= not td["next", "inverter", "info", "alive"].all()
        assert td.batch_size[0] == pz.core.steps[0] and not pz.agents  # the episode ran to its end
    assert seen_trip  # some of these episodes trip an inverter


@pytest.mark.parametrize("scenario", ["faults/trip", "faults/random_train"])
def test_supersuit_vector_env_runs_the_trip_scenarios(scenario):
    """SuperSuit's vector env refuses agent death; with fixed names it runs the trip scenarios:
    ten sub-envs (two copies of five agents) at every step, truncated at the scenario's end."""
    ss = pytest.importorskip("supersuit")
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(microgrid_v0.parallel_env(scenario=scenario)), 2,
                                 num_cpus=0, base_class="gymnasium")
    obs, _ = venv.reset(seed=0)
    alive = []
    for k in range(TRIP_STEPS):
        obs, rew, term, trunc, infos = venv.step(np.zeros((10, 1), np.float32))
        assert obs.shape == (10, OBS_DIM) and not term.any()
        assert bool(trunc.all()) == (k == TRIP_STEPS - 1)
        alive.append(obs[:, ALIVE] if k < TRIP_STEPS - 1 else np.array([i["alive"] for i in infos], float))
    alive = np.array(alive)
    if scenario == "faults/trip":
        np.testing.assert_array_equal(alive[:, :5], _trip_alive())
        np.testing.assert_array_equal(alive[:, 5:], _trip_alive())


def test_skrl_runs_the_trip_scenario():
    pytest.importorskip("skrl")
    from skrl.envs.wrappers.torch import wrap_env

    env = wrap_env(microgrid_v0.parallel_env(scenario="faults/trip"), wrapper="pettingzoo")
    env.reset()
    assert env.num_agents == env.max_num_agents == 5
    alive = []
    import torch

    for k in range(TRIP_STEPS):
        obs, rew, term, trunc, infos = env.step({a: torch.zeros((1, 1)) for a in env.possible_agents})
        assert set(obs) == set(env.possible_agents) and not any(t.item() for t in term.values())
        assert all(t.item() for t in trunc.values()) is (k == TRIP_STEPS - 1)
        alive.append([obs[a][0, ALIVE].item() for a in env.possible_agents])
        if k in TRIP_OUT:
            assert rew["inverter_2"].item() == 0.0
    np.testing.assert_array_equal(alive, _trip_alive())


def test_tianshou_2_runs_the_trip_scenario():
    """Tianshou's PettingZooEnv (AEC) used to end the episode at the first trip; now an episode of
    faults/trip is the scenario's 100 cycles of five agents, inverter_2 flagged while out."""
    pytest.importorskip("tianshou", minversion="2.0")
    from tianshou.env import PettingZooEnv

    env = PettingZooEnv(microgrid_v0.env(scenario="faults/trip"))
    assert env.agents == [f"inverter_{i}" for i in range(1, 6)]
    obs, _ = env.reset(seed=0)
    alive, n, done = [], 0, False
    while not done:
        assert obs["agent_id"] == env.agents[n % 5]
        obs, rew, term, trunc, info = env.step(np.zeros(1, np.float32))
        n += 1
        done = term or trunc
        if n % 5 == 0:  # a full cycle: the observation is inverter_1's of the next cycle
            alive.append(env.env.unwrapped.state()[ALIVE::OBS_DIM])
    assert n == 5 * TRIP_STEPS and trunc and not term
    np.testing.assert_array_equal(np.array(alive), _trip_alive())

"""The batched TorchRL env (agents.torchrl_env) against TorchRL's checker, the PettingZoo env
(step for step, across automatic and partial resets and through trips), a data collector and
bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from gymnasium.error import ResetNeeded  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import mg_envs  # noqa: E402
from agents.torchrl_env import INFO_KEYS, MicrogridTorchRLEnv  # noqa: E402
from mg_envs import microgrid_v0  # noqa: E402
from mg_envs.errors import ActionError  # noqa: E402
from mg_envs.sim.fault_channel import TRIPPED_DEGREE  # noqa: E402
from mg_envs.sim.observation import OBS_DIM  # noqa: E402

N = 5  # inverters of the paper's grid


def narrow_band_scenario() -> dict:
    """load_step with a failure band of +-5 % around V_ref: a full positive input leaves it in the
    first step (+6.5 %), zero input does not (+0.19 %)."""
    path = Path(mg_envs.__file__).parent / "data" / "scenarios" / "load_step.json"
    sc = json.loads(path.read_text())
    sc["initial"]["failure_band_frac"] = [0.95, 1.05]
    return sc


def replay(env: MicrogridTorchRLEnv, actions: np.ndarray) -> TensorDict:
    """``env.rollout`` with the given float32 actions (steps, rows, agents), resetting rows as they end."""
    steps = iter(torch.from_numpy(actions)[..., None])

    def policy(td):
        td.set(("agents", "action"), next(steps))
        return td

    return env.rollout(len(actions), policy, break_when_any_done=False, auto_reset=False, tensordict=env.reset())


@pytest.mark.parametrize("kwargs", [
    {"scenario": "load_step"}, {"scenario": "random_train"}, {"scenario": "faults/trip"},
    {"scenario": "faults/random_train", "info": True}, {"grid": "ieee33"},
], ids=["load_step", "random_train", "faults-trip", "faults-random_train-info", "ieee33"])
def test_check_env_specs(kwargs):
    env = MicrogridTorchRLEnv(3, **kwargs)
    check_env_specs(env, seed=0)
    check_env_specs(env, seed=0, break_when_any_done="both")
    n = env.core.n_inv
    assert env.group_map == {"agents": [f"inverter_{i}" for i in range(1, n + 1)]}
    assert env.full_action_spec["agents", "action"].shape == (3, n, 1)
    assert env.observation_spec["state"].shape == (3, n * OBS_DIM)
    assert set(env.done_keys) == {"done", "terminated", "truncated", ("agents", "done"), ("agents", "terminated"),
                                  ("agents", "truncated")}
    assert env.reset_keys == ["_reset", ("agents", "_reset")]


def test_every_step_equals_the_pettingzoo_env_across_automatic_resets():
    """Three rows of the random training split, 3 episodes of 4 steps: after set_seed(s), row r is
    the PettingZoo env reset with seed s + r (later resets unseeded, from the same generator):
    observations and state bit for bit, rewards and infos to float32, flags exactly."""
    seed, cycles, rows = 11, 4, 3
    env = MicrogridTorchRLEnv(rows, info=True, scenario="random_train", max_cycles=cycles)
    env.set_seed(seed)
    actions = np.random.default_rng(0).uniform(-1, 1, (3 * cycles, rows, N)).astype(np.float32)
    td = replay(env, actions)
    assert td.batch_size == (rows, 3 * cycles)
    for r in range(rows):
        pz = microgrid_v0.parallel_env(scenario="random_train", max_cycles=cycles)
        obs, _ = pz.reset(seed=seed + r)
        for t in range(3 * cycles):
            np.testing.assert_array_equal(td["agents", "observation"][r, t].numpy(), np.stack(list(obs.values())))
            np.testing.assert_array_equal(td["state"][r, t].numpy(), pz.state())
            obs, rew, term, trunc, infos = pz.step({a: actions[t, r, i:i + 1] for i, a in enumerate(pz.possible_agents)})
            nxt = td["next"][r, t]
            np.testing.assert_array_equal(nxt["agents", "observation"].numpy(), np.stack(list(obs.values())))
            np.testing.assert_array_equal(nxt["state"].numpy(), pz.state())
            np.testing.assert_array_equal(nxt["agents", "reward"][:, 0].numpy(), np.float32(list(rew.values())))
            for key in INFO_KEYS:
                np.testing.assert_array_equal(nxt["agents", "info", key].numpy(),
                                              np.float32([infos[a][key] for a in pz.possible_agents]))
            ended = (t + 1) % cycles == 0
            assert list(trunc.values()) == [ended] * N and not any(term.values())
            assert nxt["truncated"].item() is ended and nxt["done"].item() is ended and not nxt["terminated"].item()
            assert nxt["agents", "truncated"].flatten().tolist() == [ended] * N
            assert nxt["agents", "done"].flatten().tolist() == [ended] * N
            assert nxt["agents", "mask"].all()
            if ended:
                obs, _ = pz.reset()
    # every row drew its own episodes: the first loads differ between rows
    first = td["agents", "observation"][:, 0, :, 2]
    assert not torch.equal(first[0], first[1]) and not torch.equal(first[1], first[2])


def test_a_failure_terminates_its_row_and_only_that_row_is_reset():
    """With a +-5 % failure band, a full positive input on row 0 pushes its voltages out in the
    first step: row 0 terminates (not truncated), is reset on its own and starts again from the
    flat start; rows 1 and 2 go on. The stored terminal observation is the failed step's."""
    env = MicrogridTorchRLEnv(3, scenario=narrow_band_scenario())
    env.set_seed(0)
    actions = np.zeros((3, 3, N), np.float32)
    actions[0, 0] = 1.0
    td = replay(env, actions)
    first = td["next"][:, 0]
    assert first["terminated"].flatten().tolist() == [True, False, False]
    assert first["truncated"].flatten().tolist() == [False] * 3 and first["done"].flatten().tolist() == [True, False, False]
    assert first["agents", "terminated"][0].all() and not first["agents", "terminated"][1:].any()
    assert env.core.failure[0] is None  # reset since; the reason was reported at the step
    pz = microgrid_v0.parallel_env(scenario=narrow_band_scenario())
    start, _ = pz.reset(seed=0)
    obs, _, term, _, _ = pz.step({a: np.ones(1, np.float32) for a in pz.possible_agents})
    assert all(term.values()) and pz.failure_reason().startswith("voltage collapse: inverter_")
    np.testing.assert_array_equal(first["agents", "observation"][0].numpy(), np.stack(list(obs.values())))
    # row 0 starts over (flat start), rows 1 and 2 continue from their first step
    np.testing.assert_array_equal(td["agents", "observation"][0, 1].numpy(), np.stack(list(start.values())))
    np.testing.assert_array_equal(td["agents", "observation"][1:, 1].numpy(), first["agents", "observation"][1:].numpy())
    assert env.core.steps.tolist() == [2, 3, 3]


@pytest.mark.parametrize("reset_key", ["_reset", ("agents", "_reset")])
def test_a_reset_mask_resets_only_its_rows(reset_key):
    env = MicrogridTorchRLEnv(3, scenario="random_train")
    env.set_seed(5)
    td = env.reset()
    for _ in range(3):
        td.set(("agents", "action"), torch.full((3, N, 1), 0.5))
        td = env.step(td).get("next")
    before = td["agents", "observation"].clone()
    shape = (3, 1) if reset_key == "_reset" else (3, N, 1)
    mask = torch.zeros(shape, dtype=torch.bool)
    mask[1] = True
    out = env.reset(td.set(reset_key, mask))
    assert env.core.steps.tolist() == [3, 0, 3]
    np.testing.assert_array_equal(out["agents", "observation"][[0, 2]].numpy(), before[[0, 2]].numpy())
    # row 1 is the second episode of the PettingZoo env seeded 5 + 1, drawn from its generator
    pz = microgrid_v0.parallel_env(scenario="random_train")
    pz.reset(seed=6)
    obs, _ = pz.reset()
    np.testing.assert_array_equal(out["agents", "observation"][1].numpy(), np.stack(list(obs.values())))


def test_a_tripped_inverter_keeps_its_slot_masked_and_its_action_ignored():
    """faults/trip: inverter 2 trips at t = 3 s and reconnects at t = 7 s. It stays agent 1 of the
    group throughout; while it is out its mask is False, its reward 0, its degree -1 and its
    action has no effect (a second rollout with other actions for it gives the same data). The
    live agents are the PettingZoo env's, value for value."""
    steps = 100
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, (steps, 2, N)).astype(np.float32)
    env = MicrogridTorchRLEnv(2, scenario="faults/trip")
    env.set_seed(1)
    td = replay(env, actions)
    mask = td["next", "agents", "mask"]
    out = ~mask[0, :, 1]
    assert out.sum().item() == 40 and out[30:70].all()  # tripped from the step at 3 s to the one at 7 s
    assert mask[:, :, [0, 2, 3, 4]].all() and torch.equal(mask[0], mask[1])
    assert (td["next", "agents", "reward"][:, 30:70, 1] == 0).all()
    assert (td["next", "agents", "reward"][:, :30] < 0).all()
    assert (td["next", "agents", "observation"][:, 30:70, 1, 8] == TRIPPED_DEGREE).all()
    other = actions.copy()
    other[30:70, :, 1] = rng.uniform(-1, 1, (40, 2))
    env.set_seed(1)
    td2 = replay(env, other)
    for key in [("next", "agents", "observation"), ("next", "agents", "reward"), ("next", "state")]:
        assert torch.equal(td[key], td2[key])
    pz = microgrid_v0.parallel_env(scenario="faults/trip")
    pz.reset(seed=1)
    for t in range(steps):
        obs, rew, *_ = pz.step({a: actions[t, 0, pz._index[a]:pz._index[a] + 1] for a in pz.agents})
        for name, o in obs.items():
            i = pz._index[name]
            np.testing.assert_array_equal(td["next", "agents", "observation"][0, t, i].numpy(), o)
            assert td["next", "agents", "reward"][0, t, i].item() == np.float32(rew[name])


def test_set_seed_repeats_the_experience_and_another_seed_changes_it():
    env = MicrogridTorchRLEnv(2, scenario="faults/random_train", max_cycles=5)
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 2, N)).astype(np.float32)
    env.set_seed(3)
    a = replay(env, actions)
    env.set_seed(3)
    b = replay(env, actions)
    env.set_seed(4)
    c = replay(env, actions)
    assert torch.equal(a["next", "agents", "observation"], b["next", "agents", "observation"])
    assert not torch.equal(a["next", "agents", "observation"], c["next", "agents", "observation"])


def test_a_data_collector_runs_whole_episodes_with_non_positive_rewards():
    """TorchRL's single-process collector with a random policy: every row ends exactly every max_cycles steps
    (truncation), the reward is minus a cost (never positive), and each step's next observation
    is the following step's observation except where the row was reset."""
    from torchrl.envs.utils import RandomPolicy

    from agents.torchrl_env import make_collector

    rows, cycles = 4, 6
    env = MicrogridTorchRLEnv(rows, scenario="random_train", max_cycles=cycles)
    collector = make_collector(env, RandomPolicy(env.full_action_spec), frames_per_batch=rows * 15,
                                  total_frames=rows * 30)
    collector.set_seed(0)
    batches = list(collector)
    collector.shutdown()
    assert [b.batch_size for b in batches] == [torch.Size([rows, 15])] * 2
    data = torch.cat(batches, dim=1)
    ended = data["next", "truncated"][..., 0]
    expected = (torch.arange(30) + 1) % cycles == 0
    assert torch.equal(ended, expected.expand(rows, 30)) and not data["next", "terminated"].any()
    assert (data["next", "agents", "reward"] <= 0).all()
    cont = ~ended[:, :-1]
    assert torch.equal(data["next", "agents", "observation"][:, :-1][cont], data["agents", "observation"][:, 1:][cont])
    assert not torch.equal(data["next", "agents", "observation"][:, :-1][~cont],
                           data["agents", "observation"][:, 1:][~cont])


def test_bad_input_is_named():
    with pytest.raises(TypeError, match=r"unknown keyword 'scenaro' \(did you mean 'scenario'\?\)"):
        MicrogridTorchRLEnv(2, scenaro="load_step")
    with pytest.raises(ValueError, match=r"device='cuda': the simulator runs on the CPU; expected 'cpu'"):
        MicrogridTorchRLEnv(2, device="cuda")
    with pytest.raises(ValueError, match=r"group='_x': expected a non-empty name that is not a root key"):
        MicrogridTorchRLEnv(2, group="_x")
    with pytest.raises(ValueError, match=r"group='state': expected a non-empty name"):
        MicrogridTorchRLEnv(2, group="state")
    with pytest.raises(ValueError, match=r"n_envs=0: expected an integer >= 1"):
        MicrogridTorchRLEnv(0)
    env = MicrogridTorchRLEnv(2, max_cycles=2)
    with pytest.raises(ValueError, match=r"set_seed\(seed\): seed=-1; expected None or an integer >= 0"):
        env.set_seed(-1)
    td = env.reset()
    with pytest.raises(ActionError, match=r"\('agents', 'action'\) has shape \(2, 5\); expected \(2, 5, 1\)"):
        env.step(td.set(("agents", "action"), torch.zeros(2, N)))
    bad = torch.zeros(2, N, 1)
    bad[1, 3] = float("nan")
    with pytest.raises(ActionError, match=r"action for row 1, agent 'inverter_4' is nan"):
        env.step(td.set(("agents", "action"), bad))
    partial = td.clone().set(("agents", "action"), torch.zeros(2, N, 1)).set("_step", torch.tensor([True, False]))
    with pytest.raises(ValueError, match=r"partial steps \(a '_step' mask with False rows\) are not supported"):
        env.step(partial)
    for _ in range(2):
        td = env.step(td.set(("agents", "action"), torch.zeros(2, N, 1))).get("next")
    with pytest.raises(ResetNeeded, match=r"rows \[0, 1\] have ended"):
        env.step(td.set(("agents", "action"), torch.zeros(2, N, 1)))


def test_another_group_name_carries_the_same_data():
    """``group="inverter"`` (the group TorchRL's PettingZooWrapper makes of this env) moves the
    per-agent keys, and the reset keys, under that name; the data are those of the default group."""
    env, other = MicrogridTorchRLEnv(2, scenario="random_train"), MicrogridTorchRLEnv(2, scenario="random_train",
                                                                                        group="inverter")
    check_env_specs(other, seed=0)
    assert other.group_map == {"inverter": env.group_map["agents"]}
    assert other.reset_keys == ["_reset", ("inverter", "_reset")]
    actions = np.random.default_rng(1).uniform(-1, 1, (4, 2, N)).astype(np.float32)
    env.set_seed(2)
    other.set_seed(2)
    a = replay(env, actions)
    steps = iter(torch.from_numpy(actions)[..., None])
    b = other.rollout(4, lambda td: td.set(("inverter", "action"), next(steps)), break_when_any_done=False,
                      auto_reset=False, tensordict=other.reset())
    assert torch.equal(a["next", "agents", "observation"], b["next", "inverter", "observation"])
    assert torch.equal(a["next", "agents", "reward"], b["next", "inverter", "reward"])

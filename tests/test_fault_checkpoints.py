"""The two fault-trained shipped checkpoints load through their registered names and run on faults.

Each one is built the way ``mg-eval`` builds it (the entry point's factory, numpy inference) and
runs a fault episode; every action it took is then recomputed by stable-baselines3's own
``predict`` (torch) on the observations it was given: the same actions to float32 precision,
a finite episode, actions that are not all zero and that move with the observation; and all
voltages 5 % low ask every inverter for more input (the paper-preset checkpoint does not: a
strict xfail that says so).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from mg_envs.evaluation.policies import RunSpec, resolve_policy  # noqa: E402
from mg_envs.policy import rollout  # noqa: E402
from mg_envs.scenarios import load_scenario  # noqa: E402
from mg_envs.sim.observation import BASE_OBS_FIELDS, OBS_DIM, select_fields  # noqa: E402

CASES = [("ppo-shared-faults-paper", "paper", "faults/packet_drop"),
         ("ppo-shared-faults-stressed", "stressed", "faults/trip")]


class Recorder:
    """Passes everything through to ``inner`` and keeps the observations and actions."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name
        self.observations, self.actions = [], []

    def reset(self, context):
        self.agents = context.agents
        self.inner.reset(context)

    def act(self, observations):
        actions = self.inner.act(observations)
        self.observations.append(np.stack([observations[a] for a in self.agents]))
        self.actions.append(np.stack([np.asarray(actions[a], dtype=np.float32).reshape(1) for a in self.agents]))
        return actions


@pytest.mark.parametrize(("name", "preset", "scenario"), CASES)
def test_a_fault_trained_checkpoint_acts_as_its_network_says_on_a_fault_episode(name, preset, scenario):
    run = RunSpec(load_scenario(scenario), preset, 0)
    policy = resolve_policy(name).make(run)
    assert policy.inference == "numpy" and policy.agent_id
    rec = Recorder(policy)
    traj = rollout(rec, scenario=scenario, preset=preset, seed=0)
    assert traj.failure is None and np.isfinite(traj.v).all() and np.isfinite(traj.rewards).all()
    obs, actions = np.array(rec.observations), np.array(rec.actions)[..., 0]  # (T, 5, OBS_DIM), (T, 5)
    assert obs.shape == (traj.actions.shape[0], 5, OBS_DIM)
    obs = select_fields(obs, policy.obs_fields)  # the fields the checkpoint was trained on
    np.testing.assert_array_equal(actions, traj.actions.astype(np.float32))  # what reached the env's log
    ids = np.eye(5, dtype=np.float32)
    torch_actions = np.stack([policy.model.predict(np.concatenate([o, ids], axis=1), deterministic=True)[0][:, 0]
                              for o in obs])
    np.testing.assert_allclose(actions, torch_actions, rtol=0, atol=1e-6)
    live = obs[..., BASE_OBS_FIELDS.index("degree")] >= 0  # a tripped inverter's action is the network's too, but the env ignores it
    assert np.count_nonzero(actions[live]) == actions[live].size and np.abs(actions[live]).max() > 0.01  # it acts
    assert len({tuple(np.round(a, 6)) for a in actions}) > 10  # and its actions move with what it observes


@pytest.mark.parametrize(("name", "preset"), [
    pytest.param("ppo-shared-faults-paper", "paper", marks=pytest.mark.xfail(
        strict=True, reason="the shipped checkpoint (retrained after cloning Koopman-DMPC) regulates better than "
                            "the one it replaced on the fault scenarios, but 5 % low voltages, far outside what it "
                            "met in training, raise its inputs by only 0.003-0.005")),
    ("ppo-shared-faults-stressed", "stressed"),
])
def test_a_fault_trained_checkpoint_asks_for_more_input_when_every_voltage_is_low(name, preset):
    """All voltages 5 % below V_ref (v_dev = v_nbr_dev = -1) against all at V_ref, L1's degrees:
    every inverter's action is at least 0.02 (0.34 V) higher."""
    policy = resolve_policy(name).make(RunSpec(load_scenario("load_step"), preset, 0))
    ids = np.eye(5, dtype=np.float32)
    fields = list(policy.obs_fields)  # the checkpoint's own fields, by name
    probe = np.zeros((2, 5, len(fields)), dtype=np.float32)
    probe[:, :, fields.index("degree")] = np.array([2, 2, 3, 2, 1]) / 4  # the normalised degrees on L1
    if "alive" in fields:
        probe[:, :, fields.index("alive")] = 1.0
    probe[1, :, fields.index("v_dev")] = probe[1, :, fields.index("v_nbr_dev")] = -1.0
    at_ref, low = (policy.model.predict(np.concatenate([o, ids], axis=1), deterministic=True)[0][:, 0] for o in probe)
    assert np.all(low - at_ref > 0.02), (at_ref, low)

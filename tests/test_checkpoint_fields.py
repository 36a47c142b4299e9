"""Checkpoints select the observation fields they were trained on, by name.

The shipped checkpoints were trained on the nine base fields, before ``alive`` was appended: their
actions on fixed rollouts are pinned (hashes recorded with the nine-field observation, before the
field was added, ``tests/data/shipped_checkpoint_actions.json``) and must not move
(``ppo-shared-faults-paper`` was retrained since, with the field: its pins were dropped). A checkpoint
that records its fields gets exactly those columns, in its order.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from agents.actor_policy import ActorPolicy, checkpoint_fields, load_actor_policy
from agents.numpy_actor import NumpyActor, _Layer
from agents.shipped import SHIPPED, checkpoint_path
from mg_envs.policy import make_context, rollout
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.sim.observation import ALIVE, BASE_OBS_FIELDS, OBS_DIM, OBS_FIELDS, field_indices, select_fields

RECORDED = json.loads((Path(__file__).with_name("data") / "shipped_checkpoint_actions.json").read_text())


def _actions_hash(policy, scenario: str, preset: str, seed: int) -> str:
    tr = rollout(policy, scenario=scenario, preset=preset, seed=seed)
    return hashlib.sha256(np.ascontiguousarray(tr.actions, dtype=np.float64).tobytes()).hexdigest()


@pytest.mark.parametrize("key", sorted(RECORDED))
def test_a_shipped_actor_file_acts_exactly_as_before_the_alive_field(key):
    name, scenario, preset, seed = key.rsplit(":", 3)
    policy = load_actor_policy(checkpoint_path(name).with_suffix(".npz"), name=name)
    assert policy.obs_fields == BASE_OBS_FIELDS  # the shipped files record no fields
    assert _actions_hash(policy, scenario, preset, int(seed)) == RECORDED[key]


@pytest.mark.parametrize("name", ["ppo-shared-faults-stressed", "ppo-central-paper"])
def test_a_shipped_sb3_checkpoint_acts_exactly_as_before_the_alive_field(name):
    pytest.importorskip("stable_baselines3")
    from agents import load_policy

    policy = load_policy(checkpoint_path(name))
    assert policy.obs_fields == BASE_OBS_FIELDS and policy.inference == "numpy"
    preset = SHIPPED[name][1]
    assert _actions_hash(policy, "faults/trip", preset, 3) == RECORDED[f"{name}:faults/trip:{preset}:3"]


def _linear_actor(weights: np.ndarray) -> NumpyActor:
    """actions = obs @ weights (one output, clipped to [-1, 1])."""
    w = np.asarray(weights, dtype=np.float32).reshape(-1, 1)
    return NumpyActor([_Layer(w, np.zeros(1, np.float32), None)], "clip", np.full(1, -1.0, np.float32),
                      np.full(1, 1.0, np.float32))


def test_recorded_fields_are_selected_by_name_in_their_order():
    """An actor trained on (alive, v_dev) sees exactly those two columns: its action is
    0.5 alive + 0.01 v_dev, computed here from the env's own observation."""
    env = parallel_env(scenario="faults/trip")
    obs, _ = env.reset(seed=0)
    policy = ActorPolicy(_linear_actor([0.5, 0.01]), "probe", agent_id=False, obs_fields=("alive", "v_dev"))
    policy.reset(make_context(env))
    for _ in range(40):  # past the trip of inverter_2 at t = 3 s
        acts = policy.act(obs)
        for a in env.agents:
            assert acts[a][0] == np.float32(np.float32(0.5) * obs[a][ALIVE] + np.float32(0.01) * obs[a][0])
        obs, *_ = env.step(acts)
    assert obs["inverter_2"][ALIVE] == 0.0 and policy.act(obs)["inverter_2"][0] == np.float32(0.01) * obs["inverter_2"][0]


def test_a_checkpoint_whose_size_does_not_match_its_fields_is_refused():
    env = parallel_env()
    env.reset(seed=0)
    policy = ActorPolicy(_linear_actor(np.ones(OBS_DIM)), "probe", agent_id=False)  # base fields, 10 inputs
    with pytest.raises(ValueError, match=rf"expects observations of size {OBS_DIM} but this env gives 9 "
                                         r"\(9 observation fields, 5 inverters\)"):
        policy.reset(make_context(env))


def test_field_names_are_checked():
    assert checkpoint_fields({}, "ckpt") == BASE_OBS_FIELDS
    assert checkpoint_fields({"obs_fields": list(OBS_FIELDS)}, "ckpt") == OBS_FIELDS
    with pytest.raises(ValueError, match=r"ckpt: observation field 'alve' \(did you mean 'alive'\?\); expected names from"):
        checkpoint_fields({"obs_fields": ["v_dev", "alve"]}, "ckpt")
    with pytest.raises(ValueError, match=r"ckpt: obs_fields='v_dev'; expected a list of observation field names"):
        checkpoint_fields({"obs_fields": "v_dev"}, "ckpt")
    with pytest.raises(ValueError, match=r"a field is repeated"):
        field_indices(["p", "p"])
    obs = np.arange(2 * OBS_DIM, dtype=np.float32).reshape(2, OBS_DIM)
    assert np.shares_memory(select_fields(obs, BASE_OBS_FIELDS), obs)  # the leading columns: a view
    np.testing.assert_array_equal(select_fields(obs, ("alive", "p")), obs[:, [ALIVE, 1]])

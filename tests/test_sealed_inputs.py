"""Inputs that once got past the checks: each ends in a named error or in a correct run.

Seeds, actions, ``reset_mask``, the AEC form after a trip, and the immutability of shipped
grids. Every refusal is pinned by its message; every acceptance is checked by the values it
must produce (the same trajectory as the canonical input).
"""

from __future__ import annotations

import numpy as np
import pytest

import mg_envs  # noqa: F401 - registers the env ids
from mg_envs import microgrid_v0
from mg_envs.errors import ActionError
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.envs.vector_env import MicrogridVectorEnv

SEED_ERROR = r"seed=.*; expected None or an integer >= 0 \(a Python int, a numpy integer or a 0-d integer array\)"


def _gym_run(seed, steps=3):
    env = MicrogridEnv(scenario="random_train")
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        out.append(env.step(np.full(5, 0.3, np.float32))[0])
    return np.array(out)


def _parallel_run(seed, steps=3):
    env = microgrid_v0.parallel_env(scenario="random_train")
    obs, _ = env.reset(seed=seed)
    out = [np.concatenate([obs[a] for a in env.possible_agents])]
    for _ in range(steps):
        obs = env.step({a: np.full(1, 0.3, np.float32) for a in env.agents})[0]
        out.append(np.concatenate([obs[a] for a in env.possible_agents]))
    return np.array(out)


def _aec_first_obs(seed):
    env = microgrid_v0.env(scenario="random_train")
    env.reset(seed=seed)
    return np.concatenate([env.observe(a) for a in env.possible_agents])


def _vector_first_obs(seed, n=3):
    vec = MicrogridVectorEnv(n, scenario="random_train")
    return vec.reset(seed=seed)[0]


# --------------------------------------------------------------------------- seeds
INTEGER_SEEDS = [np.int64(5), np.int32(5), np.uint8(5), np.array(5), np.array(5, dtype=np.uint16)]


@pytest.mark.parametrize("seed", INTEGER_SEEDS, ids=lambda s: f"{type(s).__name__}-{np.asarray(s).dtype}")
def test_numpy_integer_seeds_give_the_python_int_trajectory_on_every_face(seed):
    # random_train draws its loads and events from the seed: another seed gives other numbers
    assert not np.array_equal(_gym_run(5), _gym_run(6))
    assert np.array_equal(_gym_run(seed), _gym_run(5))
    assert np.array_equal(_parallel_run(seed), _parallel_run(5))
    assert np.array_equal(_aec_first_obs(seed), _aec_first_obs(5))
    # the vector env seeds row r with seed + r, as with a Python int
    assert np.array_equal(_vector_first_obs(seed), _vector_first_obs(5))


BAD_SEEDS = [5.0, True, np.bool_(True), -1, np.int64(-3), "5", np.array(5.0), np.array([5]), [1, None, 3],
             (5,), np.timedelta64(5), np.datetime64(5, "s"), 1 + 0j]


@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
@pytest.mark.parametrize("face", ["gym", "parallel", "aec"])
def test_a_bad_seed_is_refused_by_name_on_every_single_env_face(face, seed):
    env = {"gym": MicrogridEnv, "parallel": microgrid_v0.parallel_env, "aec": microgrid_v0.env}[face]()
    with pytest.raises(ValueError, match=r"reset\(seed=\.\.\.\): " + SEED_ERROR):
        env.reset(seed=seed)
    env.reset(seed=0)  # and the env stays usable


def test_vector_seed_lists_follow_gymnasium():
    """A list has one seed per row, None leaving a row unseeded (as Gymnasium's SyncVectorEnv)."""
    single = [MicrogridEnv(scenario="random_train").reset(seed=s)[0] for s in (1, 3)]
    for seeds in ([1, None, 3], (1, None, 3), np.array([1, 7, 3])):
        obs, _ = MicrogridVectorEnv(3, scenario="random_train").reset(seed=seeds)
        assert np.array_equal(obs[0], single[0]) and np.array_equal(obs[2], single[1])
    vec = MicrogridVectorEnv(3)
    for bad, row in (([1, 2.5, 3], 1), ([1, 2, [3]], 2), ([None, None, True], 2), (np.array([1, -1, 3]), 1)):
        with pytest.raises(ValueError, match=rf"reset\(seed=\[...\]\) for row {row}: " + SEED_ERROR):
            vec.reset(seed=bad)
    for bad in (np.array(5.0), "5", 5.5):
        with pytest.raises(ValueError, match=r"reset\(seed=\.\.\.\): " + SEED_ERROR):
            vec.reset(seed=bad)
    with pytest.raises(ValueError, match=r"expected 3 seeds \(one per row\) but found 1"):
        vec.reset(seed=np.array([1]))


def test_core_entropy_seeds_refuse_none_inside_by_name():
    from mg_envs.sim.core import MicrogridCore

    core = MicrogridCore(1)
    with pytest.raises(ValueError, match=r"reset\(seed=\.\.\.\) for row 0 \[1\]: seed=None inside a sequence"):
        core.reset_row(0, [1, None, 3])
    with pytest.raises(ValueError, match=r"for row 0: seed=\[\]; expected None, an integer >= 0 or a non-empty list"):
        core.reset_row(0, [])
    core.reset_row(0, np.array([1, 2]))
    a = core.observations().copy()
    core.reset_row(0, (1, 2))
    assert np.array_equal(core.observations(), a)


# --------------------------------------------------------------------------- actions
NOT_REAL_ACTIONS = [  # (value, the message's text of it alone, the message's text of a list or array of it)
    (np.timedelta64(1), r"np.timedelta64\(1\) \(a timedelta64\)", "timedelta64"),
    (np.datetime64(1, "s"), r"np.datetime64\('1970-01-01T00:00:01'\) \(a datetime64\)", "datetime64"),
    (2**2000, r"11481306952742545\d+\.\.\., beyond the float64 range", "beyond the float64 range"),
    (-(2**1100), r"-135829852904938\d+\.\.\., beyond the float64 range", "beyond the float64 range"),
    (np.longdouble("1e4000"), r"np.longdouble\('1e\+4000'\), beyond the float64 range", "beyond the float64 range"),
]


@pytest.mark.parametrize("bad,shown,kind", NOT_REAL_ACTIONS, ids=lambda v: type(v).__name__)
def test_a_non_real_or_too_large_action_is_an_action_error_on_every_face(bad, shown, kind):
    expected = r"; expected a finite number in \[-1, 1\]"
    par = microgrid_v0.parallel_env()
    par.reset(seed=0)
    for value, pattern in ((bad, shown), ([bad], ".*" + kind), (np.array([bad]), ".*" + kind)):
        acts = {a: np.zeros(1, np.float32) for a in par.agents}
        acts["inverter_2"] = value
        with pytest.raises(ActionError, match=r"action for agent 'inverter_2' is " + pattern):
            par.step(acts)
    aec = microgrid_v0.env()
    aec.reset(seed=0)
    with pytest.raises(ActionError, match=r"action for agent 'inverter_1' is " + shown + expected):
        aec.step(bad)
    gym_env = MicrogridEnv()
    gym_env.reset(seed=0)
    joint = [0.0, 0.0, bad, 0.0, 0.0]
    with pytest.raises(ActionError, match=r"action for agent 'inverter_3' is " + shown + expected):
        gym_env.step(joint)
    vec = MicrogridVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ActionError, match=r"action for row 1, agent 'inverter_3' is " + shown + expected):
        vec.step([[0.0] * 5, joint])
    # nothing moved: the next valid step is the first one of every face
    assert par.core.steps.tolist() == gym_env.core.steps.tolist() == [0] and vec.core.steps.tolist() == [0, 0]
    assert aec.unwrapped.core.steps.tolist() == [0] and aec.agent_selection == "inverter_1"


def test_large_real_actions_within_the_float64_range_are_clipped_to_one():
    ref = MicrogridEnv()
    ref.reset(seed=0)
    expected = ref.step(np.array([1, -1, 1, -1, 1], np.float32))[0]
    for joint in ([2**70, -(2**70), 10**300, -(2**1000), np.longdouble("1e300")],
                  np.array([2**70, -(2**70), 10**300, -(2**1000), 3], dtype=object)):
        env = MicrogridEnv()
        env.reset(seed=0)
        obs, _, _, _, info = env.step(joint)
        assert np.array_equal(obs, expected) and info["clipped"].all()


# --------------------------------------------------------------------------- reset_mask
def _pair(n=3, scenario="random_train"):
    import gymnasium as gym

    native = MicrogridVectorEnv(n, scenario=scenario)
    sync = gym.make_vec("mg_envs/Microgrid-v0", num_envs=n, vectorization_mode="sync", scenario=scenario)
    return native, sync


@pytest.mark.parametrize("scenario", ["random_train", "faults/random_train"])
def test_reset_mask_resets_only_the_masked_rows_as_gymnasiums_sync_vector_env(scenario):
    native, sync = _pair(scenario=scenario)
    actions = np.random.default_rng(1).uniform(-1, 1, (9, 3, 5)).astype(np.float32)
    for env in (native, sync):
        env.reset(seed=10)
    for a in actions[:4]:
        obs_n, *_ = native.step(a)
        obs_s, *_ = sync.step(a)
    assert np.array_equal(obs_n, obs_s)
    last, t_before = obs_n.copy(), native.core.steps.copy()
    mask = np.array([False, True, False])
    obs_n, info_n = native.reset(seed=20, options={"reset_mask": mask})
    obs_s, info_s = sync.reset(seed=20, options={"reset_mask": mask.copy()})
    assert np.array_equal(obs_n, obs_s)
    assert np.array_equal(obs_n[[0, 2]], last[[0, 2]]) and not np.array_equal(obs_n[1], last[1])
    assert native.core.steps.tolist() == [t_before[0], 0, t_before[2]]
    for key in ("v", "p", "q", "omega", "u", "t", "clipped", "clip_count", "event_fired", "failed", "n_dropped_buses"):
        assert np.array_equal(info_n[key], info_s[key]), key
        assert info_n[f"_{key}"].tolist() == [False, True, False], key
    assert np.all(info_n["v"][[0, 2]] == 0) and np.all(info_n["v"][1] > 0)
    # the reset row is the single env reset with that row's seed, 20 + 1; the others went on
    single = MicrogridEnv(scenario=scenario)
    assert np.array_equal(obs_n[1], single.reset(seed=21)[0])
    for a in actions[4:]:
        obs_n, rew_n, term_n, trunc_n, _ = native.step(a)
        obs_s, rew_s, term_s, trunc_s, _ = sync.step(a)
        assert np.array_equal(obs_n, obs_s) and np.array_equal(rew_n, rew_s)
        assert np.array_equal(term_n, term_s) and np.array_equal(trunc_n, trunc_s)


def test_rows_outside_the_mask_keep_their_trajectory():
    env = MicrogridVectorEnv(2, scenario="load_step")
    ref = MicrogridVectorEnv(2, scenario="load_step")
    for e in (env, ref):
        e.reset(seed=0)
        for _ in range(3):
            e.step(np.full((2, 5), 0.2))
    obs, _ = env.reset(options={"reset_mask": np.array([False, True])})
    ref_obs = ref.core.observations().reshape(2, -1)
    assert np.array_equal(obs[0], ref_obs[0]) and env.core.steps.tolist() == [3, 0]
    for _ in range(60):  # through the load step at t = 5 s
        a, *_ = env.step(np.full((2, 5), 0.2))
        b, *_ = ref.step(np.full((2, 5), 0.2))
        assert np.array_equal(a[0], b[0])
    assert env.core.steps.tolist() == [63, 60]


def test_a_bad_reset_mask_is_refused_by_name_and_changes_nothing():
    env = MicrogridVectorEnv(3)
    with pytest.raises(ValueError, match=r"rows \[0, 2\] have never been reset; the first reset must reset every row"):
        env.reset(options={"reset_mask": np.array([False, True, False])})
    env.reset(seed=0)
    env.step(np.zeros((3, 5)))
    where = r"reset\(options=\{'reset_mask': \.\.\.\}\): "
    for mask, error, message in (
        ([True, False, True], TypeError, r"reset_mask=\[True, False, True\] is a list; expected a numpy bool array of shape \(3,\)"),
        (np.array([True, False]), ValueError, r"reset_mask has shape \(2,\); expected \(3,\) \(one flag per row\)"),
        (np.ones((3, 1), bool), ValueError, r"reset_mask has shape \(3, 1\); expected \(3,\)"),
        (np.array([1, 0, 1]), TypeError, r"reset_mask has dtype int64; expected dtype=np.bool_"),
        (np.array([1.0, 0.0, 1.0]), TypeError, r"reset_mask has dtype float64; expected dtype=np.bool_"),
        (np.zeros(3, bool), ValueError, r"reset_mask=\[False, False, False\] resets no row; expected at least one True"),
    ):
        with pytest.raises(error, match=where + message):
            env.reset(options={"reset_mask": mask})
        assert env.core.steps.tolist() == [1, 1, 1]
    with pytest.raises(TypeError, match=r"reset\(options=\[1\]\): expected None or a dict"):
        env.reset(options=[1])


# --------------------------------------------------------------------------- the AEC form after a trip
def _aec_episode(actions_for_dead):
    """faults/trip through the AEC form, each live agent acting 0.1; a dead agent's step is first
    given ``actions_for_dead`` (refused), then None. Returns (voltages per step, refusals)."""
    from mg_envs.errors import ActionError

    env = microgrid_v0.env(scenario="faults/trip")
    env.reset(seed=0)
    refused = []
    voltages = []
    for agent in env.agent_iter(5000):
        _, _, term, trunc, _ = env.last()
        if term or trunc:
            if actions_for_dead is not None:
                with pytest.raises(ActionError, match=rf"action for agent '{agent}' is .*, but the agent is "
                                   r"(terminated|truncated); expected None \(a terminated or truncated agent"):
                    env.step(actions_for_dead)
                refused.append(agent)
                assert env.agent_selection == agent
            env.step(None)
        else:
            before = int(env.unwrapped.core.steps[0])
            env.step(np.array([0.1], np.float32))
            if int(env.unwrapped.core.steps[0]) > before:
                voltages.append(env.unwrapped.core.v[0].copy())
    return np.array(voltages), refused


def test_the_aec_form_survives_an_action_for_a_tripped_agent():
    clean, none_refused = _aec_episode(None)
    for bad in (np.array([0.1], np.float32), 0.0, np.array([np.nan])):
        voltages, refused = _aec_episode(bad)
        assert "inverter_2" in refused  # the tripped inverter, refused and then stepped with None
        assert np.array_equal(voltages, clean)  # the whole episode ran, identically
    assert none_refused == [] and clean.shape == (100, 5)
    # the same episode through the parallel env: the AEC form ran the same steps
    par = microgrid_v0.parallel_env(scenario="faults/trip")
    par.reset(seed=0)
    for k in range(100):
        par.step({a: np.array([0.1], np.float32) for a in par.agents})
        assert np.array_equal(par.core.v[0], clean[k])


def test_pettingzoos_api_test_passes_on_the_aec_form_with_a_trip_after_a_refused_dead_action():
    from pettingzoo.test import api_test

    from mg_envs.errors import ActionError

    env = microgrid_v0.env(scenario="faults/trip")
    env.reset(seed=0)
    for agent in env.agent_iter(5000):
        _, _, term, trunc, _ = env.last()
        if term or trunc:
            with pytest.raises(ActionError):
                env.step(np.zeros(1, np.float32))
            env.step(None)
        else:
            env.step(np.zeros(1, np.float32))
    api_test(env, num_cycles=120)  # resets the env that went through the refusals


# --------------------------------------------------------------------------- edges in either order
def _voltages(scenario, grid=None, steps=80):
    from mg_envs.sim.core import MicrogridCore

    core = MicrogridCore(1, scenario=scenario, grid=grid)
    core.reset_row(0, seed=0)
    out = []
    for _ in range(steps):
        core.step(np.full((1, core.n_inv), 0.2))
        out.append(core.observations()[0].copy())
    return np.array(out)


def _with_events(events):
    return {"name": "edges", "duration_s": 10.0, "initial": {"loads": {"default": "base"}}, "events": events}


def test_event_edges_are_accepted_in_either_order_as_graph_edges_are():
    from mg_envs.grids.grid_io import grid_from_dict, grid_to_dict, load_grid
    from mg_envs.scenarios import scenario_from_dict

    low = [[1, 2], [2, 3], [3, 4], [4, 5]]
    high = [[2, 1], [3, 2], [4, 3], [5, 4]]
    comm = lambda edges: _with_events([{"t_s": 2.0, "kind": "comm", "edges": edges}])  # noqa: E731
    assert scenario_from_dict(comm(high)).events[0].edges == tuple(map(tuple, low))  # normalised, low first
    reference = _voltages(comm(low))
    assert not np.array_equal(reference, _voltages(_with_events([])))  # the event does change the run
    assert np.array_equal(_voltages(comm(high)), reference)
    assert np.array_equal(_voltages(comm([[2, 1], [2, 3], [4, 3], [4, 5]])), reference)
    link = lambda edge: _with_events([{"t_s": 2.0, "kind": "link", "edges": [edge], "status": "down"},  # noqa: E731
                                      {"t_s": 5.0, "kind": "link", "edges": [edge], "status": "up"}])
    assert np.array_equal(_voltages(link([4, 1])), _voltages(link([1, 4])))
    # a grid's graph written high first is the same grid
    data = grid_to_dict(load_grid(None))
    data["comm_graphs"]["L1"] = [[b, a] for a, b in data["comm_graphs"]["L1"]]
    assert grid_from_dict(data) == load_grid(None)
    for bad, pattern in (([2, 2], r"events\[0\]\.edges has \(2, 2\); expected two different inverters in 1\.\.5"),
                         ([6, 1], r"events\[0\]\.edges has \(1, 6\); expected two different inverters in 1\.\.5"),
                         ([1.5, 2], r"events\[0\]\.edges\[0\]\[0\]=1\.5; expected an integer"),
                         ([1, 2, 3], r"events\[0\]\.edges\[0\]=\[1, 2, 3\]; expected an \[inverter, inverter\] pair")):
        with pytest.raises(ValueError, match=pattern):
            _voltages(comm([bad]), steps=1)

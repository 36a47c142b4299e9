"""Fault scenarios: the faulty channel, noisy and late measurements, trips, and their life cycle."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

from mg_envs import microgrid_v0
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ScenarioError
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.grids.network import admittance_matrix, load_admittances
from mg_envs.policy import DistributedPolicy, rollout
from mg_envs.scenarios import scenario_path
from mg_envs.envs.vector_env import MicrogridVectorEnv
from mg_envs.sim.observation import ALIVE, OBS_DIM, OBS_FIELDS
from mg_envs.errors import ActionError

DEGREE = OBS_FIELDS.index("degree")

FAULTS = ["faults/link_loss", "faults/packet_drop", "faults/comm_delay", "faults/noise",
          "faults/measurement_delay", "faults/trip", "faults/no_spanning_tree", "faults/random_train",
          "faults/random_test"]


def scenario(**extra) -> dict:
    """load_step with extra top-level fields (events appended)."""
    data = json.loads(scenario_path("load_step").read_text())
    data["events"] = data["events"] + extra.pop("events", [])
    return {**data, **extra}


def run(core, steps, action=0.0, record=None):
    core.reset_row(0, seed=3)
    out = []
    for _ in range(steps):
        core.step(np.full((1, core.n_inv), action))
        out.append(record(core) if record else None)
    return out


# ---------------------------------------------------------------- the channel
def test_a_lost_link_freezes_the_neighbour_value_at_the_last_one_received_and_restoring_it_resumes():
    sc = scenario(events=[{"t_s": 2.0, "kind": "link", "edges": [[1, 2]], "status": "down"},
                          {"t_s": 6.0, "kind": "link", "edges": [[1, 2]], "status": "up"}])
    core = MicrogridCore(scenario=sc, backend="numpy")
    rows = run(core, 80, 0.3, lambda c: (c.faults.recv[0, 0, 1, 0], c.v[0].copy(), c.observations()[0].copy()))
    held, v_before = rows[19][0], rows[19][1][1]  # the event fires at the start of step 20 (the 21st)
    assert held == v_before
    for k in range(20, 60):
        assert rows[k][0] == held  # frozen, exactly
        assert rows[k][1][1] != held  # while the true voltage moves on
        v_nbr = core.obs_spec.decode(rows[k][2][0], 0)["v_nbr"]  # inverter 1 hears 2 (frozen) and 4
        assert v_nbr == pytest.approx((held + rows[k][1][3]) / 2, rel=1e-6)
    for k in range(60, 80):
        assert rows[k][0] == rows[k][1][1]  # restored: fresh values again
    assert core.faults.status(0)["links_down"] == []


def test_packet_drop_rate_matches_its_probability_within_a_binomial_bound():
    core = MicrogridCore(scenario=scenario(faults={"packet_drop_prob": 0.3}), backend="numpy")
    trials = drops = 0
    for seed in range(4):
        core.reset_row(0, seed=seed)
        links = core.adjacency[0] > 0
        for _ in range(100):
            before = core.faults.recv[0].copy()
            core.step(np.zeros((1, core.n_inv)))
            got = core.faults.delivered[0]
            trials += int(links.sum())
            drops += int((links & ~got).sum())
            # a dropped value is the last one received
            np.testing.assert_array_equal(core.faults.recv[0][links & ~got], before[links & ~got])
            np.testing.assert_array_equal(core.faults.recv[0][links & got][:, 0],
                                          np.broadcast_to(core.v[0], (5, 5))[links & got])
    sd = np.sqrt(trials * 0.3 * 0.7)
    assert abs(drops - 0.3 * trials) < 4 * sd, (drops, trials)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_a_communication_delay_shifts_the_received_values_by_exactly_k_steps(delay):
    core = MicrogridCore(scenario=scenario(faults={"comm_delay_steps": delay}), backend="numpy")
    rows = run(core, 60, -0.4, lambda c: (c.faults.recv[0, :, :, 0].copy(), c.v[0].copy()))
    links = core.adjacency[0] > 0
    for k in range(delay, 60):
        sent = np.broadcast_to(rows[k - delay][1], (5, 5))
        np.testing.assert_array_equal(rows[k][0][links], sent[links])


def test_a_measurement_delay_shows_the_own_signals_k_steps_late():
    core = MicrogridCore(scenario=scenario(faults={"measurement_delay_steps": 2}), backend="numpy")
    rows = run(core, 40, 0.2, lambda c: (c.faults.meas[0].copy(), np.stack([c.v[0], c.p[0], c.q[0], c.omega[0]], -1)))
    for k in range(2, 40):
        np.testing.assert_array_equal(rows[k][0], rows[k - 2][1])


def test_measurement_noise_has_the_stated_std_and_the_same_seed_gives_the_same_trajectory():
    sc = scenario(faults={"noise_std": {"v": 0.5, "p": 50.0, "q": 20.0, "omega": 0.01}})
    env = MicrogridEnv(scenario=sc)
    err, obs_a = [], []
    env.reset(seed=5)
    for _ in range(100):
        o, *_ = env.step(np.zeros(5))
        c = env.core
        err.append(c.faults.meas[0] - np.stack([c.v[0], c.p[0], c.q[0], c.omega[0]], -1))
        obs_a.append(o)
    err = np.concatenate(err)  # (500, 4)
    for k, std in enumerate((0.5, 50.0, 20.0, 0.01)):
        n = err.shape[0]
        assert abs(err[:, k].std() / std - 1) < 5 / np.sqrt(2 * n)
        assert abs(err[:, k].mean()) < 5 * std / np.sqrt(n)
    env.reset(seed=5)
    obs_b = [env.step(np.zeros(5))[0] for _ in range(100)]
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_b))
    env.reset(seed=6)
    assert not np.array_equal(env.step(np.zeros(5))[0], obs_a[0])


# ---------------------------------------------------------------- trips
def _currents(core, r=0):
    """Bus currents Y_bus V with the inverter voltages of the env and the other buses solved
    from zero injection (the tripped inverter's bus is one of them)."""
    grid, cfg = core.grid, core.config[r]
    y = admittance_matrix(grid, cfg.line_closed, load_admittances(cfg.load_p_w, cfg.load_q_var, core.v_nominal))
    src = [b - 1 for i, b in enumerate(grid.inverter_buses) if not core.faults.tripped[r, i]]
    rest = [b for b in range(grid.n_buses) if b not in src]
    e = (core.v[r] * (core.zr[r] + 1j * core.zi[r]))[~core.faults.tripped[r]]
    v = np.zeros(grid.n_buses, dtype=complex)
    v[src] = e
    v[rest] = -np.linalg.solve(y[np.ix_(rest, rest)], y[np.ix_(rest, src)] @ e)
    return v, y @ v, src


def test_a_trip_removes_the_source_and_a_reconnection_restores_it():
    core = MicrogridCore(scenario="faults/trip", backend="numpy")
    core.reset_row(0, seed=0)
    for k in range(100):
        core.step(np.full((1, 5), 0.1))
        tripped = 30 <= k < 70
        assert bool(core.faults.tripped[0, 1]) == tripped
        if not tripped:
            assert core.p[0, 1] != 0.0
            continue
        assert core.p[0, 1] == 0.0 and core.q[0, 1] == 0.0
        assert not core.adjacency[0, 1].any() and not core.adjacency[0, :, 1].any()
        v, i_bus, src = _currents(core)
        s = v * np.conj(i_bus)
        others = [0, 2, 3, 4]
        np.testing.assert_allclose(s[src].real, core.p[0, others], rtol=1e-6)
        np.testing.assert_allclose(s[src].imag, core.q[0, others], rtol=1e-6, atol=1e-6)
        assert abs(i_bus[core.grid.inverter_buses[1] - 1]) < 1e-9 * np.abs(i_bus).max()  # an ordinary bus
        # while off, the inverter reports the voltage of its bus
        assert core.v[0, 1] == pytest.approx(abs(v[core.grid.inverter_buses[1] - 1]), rel=1e-9)
        # power balance: what the four sources inject is what the lines and loads take
        assert core.p[0, others].sum() == pytest.approx(np.vdot(i_bus, v).real, rel=1e-9)
    obs = core.observations()[0]
    assert obs[1, DEGREE] != -1.0 and obs[1, ALIVE] == 1.0


def test_a_tripped_inverters_action_is_ignored_and_its_observation_flagged():
    env = MicrogridEnv(scenario="faults/trip")
    env.reset(seed=0)
    for _ in range(35):
        obs, *_, info = env.step(np.ones(5) * 0.5)
    assert info["u"][1] == 0.0 and info["u"][0] == pytest.approx(0.5 * env.core.u_max[0])
    row = obs.reshape(5, OBS_DIM)[1]
    assert row[DEGREE] == -1.0 and row[ALIVE] == 0.0 and not row[:DEGREE].any()
    assert not info["alive"][1] and info["alive"][[0, 2, 3, 4]].all()
    assert env.fault_status()["tripped"] == ["inverter_2"]


def test_the_renamed_pettingzoo_life_cycle_of_a_trip_and_a_reconnection():
    """agent_names="renamed": the tripped agent is terminated and leaves; it comes back as a new agent."""
    env = microgrid_v0.parallel_env(scenario="faults/trip", agent_names="renamed")
    assert env.possible_agents[-1] == "inverter_2.r1" and len(env.possible_agents) == 6
    obs, _ = env.reset(seed=0)
    for k in range(100):
        obs, rew, term, trunc, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
        if k == 30:
            assert term["inverter_2"] and not term["inverter_1"]
            assert "inverter_2" not in env.agents and len(env.agents) == 4
        if 30 < k < 70:
            assert "inverter_2" not in obs and "inverter_2.r1" not in obs
        if k == 70:
            assert "inverter_2.r1" in env.agents and "inverter_2.r1" in obs and not term["inverter_2.r1"]
    assert env.agents == [] and all(trunc[a] for a in obs)
    parallel_api_test(microgrid_v0.parallel_env(scenario="faults/trip", agent_names="renamed"), num_cycles=120)
    api_test(microgrid_v0.env(scenario="faults/trip", agent_names="renamed"), num_cycles=120)


def _trip_window(name: str) -> tuple[float, float]:
    """(trip time, reconnection time) of inverter_2 in the shipped scenario file ``name``."""
    events = json.loads(scenario_path(name).read_text())["events"]
    (t_trip,) = [e["t_s"] for e in events if e["kind"] == "trip" and e["inverters"] == [2]]
    (t_back,) = [e["t_s"] for e in events if e["kind"] == "reconnect" and e["inverters"] == [2]]
    return t_trip, t_back


def test_fixed_names_keep_every_agent_through_a_trip():
    """The default: the same five agents at every step, inverter_2 flagged (obs, infos, state)
    while out, reward 0, never terminated, and back under its own name."""
    t_trip, t_back = _trip_window("faults/trip")
    env = microgrid_v0.parallel_env(scenario="faults/trip")
    names = [f"inverter_{i}" for i in range(1, 6)]
    assert env.possible_agents == names and env.agent_names == "fixed"
    assert env.observation_fields == OBS_FIELDS and env.observation_fields[ALIVE] == "alive"
    obs, infos = env.reset(seed=0)
    assert obs["inverter_2"][ALIVE] == 1.0 and infos["inverter_2"]["alive"] is True
    out_steps = []
    for k in range(100):
        assert env.agents == names
        seen_alive = bool(obs["inverter_2"][ALIVE])  # what the agent acts on
        obs, rew, term, trunc, infos = env.step({a: np.full(1, 0.2, np.float32) for a in env.agents})
        out = t_trip <= k * env.core.dt < t_back  # the configuration in force during step k
        out_steps += [k] if out else []
        assert list(obs) == list(rew) == list(term) == list(infos) == names
        assert obs["inverter_2"][ALIVE] == (0.0 if out else 1.0)
        assert infos["inverter_2"]["alive"] is (not out)
        assert all(obs[a][ALIVE] == 1.0 and infos[a]["alive"] for a in names if a != "inverter_2")
        np.testing.assert_array_equal(env.state()[ALIVE::OBS_DIM], [1.0, 0.0 if out else 1.0, 1.0, 1.0, 1.0])
        assert (rew["inverter_2"] == 0.0) is out and rew["inverter_1"] < 0.0
        if out:
            assert obs["inverter_2"][DEGREE] == -1.0
        # an action given on an observation with alive = 0 is ignored (u = 0 V)
        assert (infos["inverter_2"]["u"] == 0.0) is (not seen_alive)
        assert not any(term.values())
        assert all(trunc.values()) is (k == 99)
    assert out_steps == list(range(30, 70))  # t = 3 s to 7 s at T_s = 0.1 s
    assert env.agents == []
    parallel_api_test(microgrid_v0.parallel_env(scenario="faults/trip"), num_cycles=120)
    api_test(microgrid_v0.env(scenario="faults/trip"), num_cycles=120)


def test_an_action_while_tripped_changes_nothing():
    """Two runs whose actions differ only in inverter_2's while it is out (its observation has
    alive = 0; values in and outside [-1, 1]) give bit-identical observations, rewards and infos;
    the same difference while it is connected changes the run (the comparison can fail)."""
    def run_with(other, while_out=True):
        env = microgrid_v0.parallel_env(scenario="faults/trip")
        obs, _ = env.reset(seed=0)
        rows = []
        for k in range(100):
            acts = {a: np.full(1, 0.1 * i, np.float32) for i, a in enumerate(env.agents)}
            if bool(obs["inverter_2"][ALIVE] == 0.0) == while_out:
                acts["inverter_2"] = np.full(1, other, np.float32)
            obs, rew, _, _, infos = env.step(acts)
            rows.append((np.stack(list(obs.values())), list(rew.values()),
                         [(i["clip_count"], i["clipped"], i["u"], i["v"]) for i in infos.values()]))
        return rows

    def same(a, b):
        return all(np.array_equal(x[0], y[0]) and x[1] == y[1] and x[2] == y[2] for x, y in zip(a, b))

    base = run_with(0.1)
    assert same(base, run_with(-0.9)) and same(base, run_with(7.5))
    assert not same(base, run_with(-0.9, while_out=False))


def test_a_tripped_agents_action_is_still_checked():
    env = microgrid_v0.parallel_env(scenario="faults/trip")
    env.reset(seed=0)
    acts = {a: np.zeros(1, np.float32) for a in env.agents}
    for _ in range(35):
        env.step(acts)
    assert env.fault_status()["tripped"] == ["inverter_2"]
    with pytest.raises(ActionError, match="inverter_2"):
        env.step({**acts, "inverter_2": np.full(1, np.nan, np.float32)})
    with pytest.raises(ActionError, match="missing action for agent 'inverter_2'"):
        env.step({a: v for a, v in acts.items() if a != "inverter_2"})


def test_agent_names_is_checked():
    with pytest.raises(ValueError, match=r"agent_names='renamd'.*did you mean 'renamed'.*expected one of \('fixed', 'renamed'\)"):
        microgrid_v0.parallel_env(scenario="faults/trip", agent_names="renamd")
    assert microgrid_v0.env(agent_names="renamed").unwrapped.agent_names == "renamed"


def test_a_trip_on_the_sparse_network_is_refused():
    with pytest.raises(ValueError, match="network='sparse' cannot run scenario 'faults/trip'"):
        MicrogridCore(scenario="faults/trip", network="sparse")


# ---------------------------------------------------------------- every face, every fault
@pytest.mark.parametrize("name", FAULTS)
def test_every_face_runs_every_fault_scenario_with_finite_observations(name):
    rng = np.random.default_rng(0)
    par = microgrid_v0.parallel_env(scenario=name)
    obs, _ = par.reset(seed=1)
    while par.agents:
        obs, *_ = par.step({a: rng.uniform(-1, 1, 1).astype(np.float32) for a in par.agents})
        assert all(np.isfinite(o).all() for o in obs.values())
    gym_env = MicrogridEnv(scenario=name)
    gym_env.reset(seed=1)
    done = False
    while not done:
        o, r, te, tr, _ = gym_env.step(rng.uniform(-1, 1, 5))
        assert np.isfinite(o).all() and np.isfinite(r)
        done = te or tr
    vec = MicrogridVectorEnv(3, scenario=name)
    vec.reset(seed=1)
    for _ in range(110):  # through an autoreset
        o, r, *_ = vec.step(rng.uniform(-1, 1, (3, 5)))
        assert np.isfinite(o).all() and np.isfinite(r).all()
    assert len(vec.fault_status()) == 3


def test_a_graph_without_spanning_tree_runs_and_is_reported():
    env = MicrogridEnv(scenario="faults/no_spanning_tree")
    env.reset(seed=0)
    assert env.fault_status()["spanning_tree"] is False
    o, *_ = env.step(np.zeros(5))
    assert np.isfinite(o).all()
    assert o.reshape(5, OBS_DIM)[4, DEGREE] == 0.0  # inverter 5 has no neighbours
    ok = MicrogridEnv(scenario="load_step")
    ok.reset(seed=0)
    assert ok.fault_status()["spanning_tree"] is True


def test_a_scenario_without_faults_builds_no_fault_machinery():
    assert MicrogridCore(scenario="load_step").faults is None


# ---------------------------------------------------------------- plans through the channel
class Counter:
    """A local controller whose plan is the number of steps it has acted; remembers what it got."""

    def reset(self, context, index):
        self.k, self.got = 0, []

    def act(self, observation):
        self.k += 1
        return 0.0

    def plan(self):
        return np.array([float(self.k)])

    def refine(self, plans):
        self.got.append([float(p[0]) for p in plans])
        return 0.0


def test_exchanged_plans_pass_through_the_delayed_and_lossy_channel():
    policy = DistributedPolicy("counter", Counter, exchange_rounds=1)
    rollout(policy, scenario=scenario(faults={"comm_delay_steps": 2}), seed=0)
    got = policy.locals[0].got  # inverter 1's neighbours are 2 and 4 on L1
    assert got[0] == [] and got[1] == []  # nothing sent 2 steps before the first steps
    assert all(g == [c - 1.0, c - 1.0] for c, g in enumerate(got[2:], start=2))  # the plans of 2 steps earlier
    sc = scenario(events=[{"t_s": 2.0, "kind": "link", "edges": [[1, 2]], "status": "down"}])
    rollout(policy, scenario=sc, seed=0)
    got = policy.locals[0].got
    assert got[:21] == [[float(c), float(c)] for c in range(1, 22)]  # fresh every step up to the sample at 2 s
    # the link is down from the step that starts at t = 2 s: the observation after it (act 22)
    # is the first measured without it, and so is the plan: frozen at the last one received
    assert [g[0] for g in got[21:]] == [21.0] * (len(got) - 21)
    assert [g[1] for g in got[21:]] == [float(c) for c in range(22, len(got) + 1)]


# ---------------------------------------------------------------- random faults, validation
def test_random_fault_splits_draw_from_seeded_generators():
    train = MicrogridCore(scenario="faults/random_train", backend="numpy")
    test = MicrogridCore(scenario="faults/random_test", backend="numpy")
    kinds = set()
    for seed in range(12):
        a = [ev.label for ev in _events(train, seed)]
        assert a == [ev.label for ev in _events(train, seed)]
        assert a != [ev.label for ev in _events(test, seed)]
        kinds |= {ev.kind for ev in _events(train, seed)}
        f = train.compiled[0].scenario.faults
        kinds |= {k for k, on in (("drop", f.packet_drop_prob > 0), ("delay", f.comm_delay_steps > 0),
                                  ("noise", f.noise.v > 0)) if on}
    assert {"link", "trip", "drop", "delay", "noise"} <= kinds


def _events(core, seed):
    core.reset_row(0, seed=seed)
    return [ev for evs in core.compiled[0].events_by_step.values() for ev in evs]


@pytest.mark.parametrize("extra, match", [
    ({"faults": {"packet_drop_prob": 1.5}}, r"faults\.packet_drop_prob"),
    ({"faults": {"comm_delay_steps": -1}}, r"faults\.comm_delay_steps"),
    ({"faults": {"comm_delay_steps": 2.5}}, r"faults\.comm_delay_steps"),
    ({"faults": {"noise_std": {"voltage": 1.0}}}, r"faults\.noise_std.*voltage"),
    ({"faults": {"noise_std": {"v": -1.0}}}, r"faults\.noise_std\.v"),
    ({"faults": {"packet_drop": 0.3}}, r"packet_drop"),
    ({"faults": {"random": {"n_faults": [1, 2]}}}, r"faults\.random: random faults are drawn"),
    ({"events": [{"t_s": 1.0, "kind": "link", "edges": [[1, 2]], "status": "sideways"}]}, r"events\[1\]\.status"),
    ({"events": [{"t_s": 1.0, "kind": "link", "edges": [], "status": "down"}]}, r"events\[1\]\.edges"),
    ({"events": [{"t_s": 1.0, "kind": "trip", "inverters": [9]}]}, r"events\[1\]\.inverters names inverter 9"),
    ({"events": [{"t_s": 1.0, "kind": "reconnect", "inverters": [2]}]}, r"inverter 2 is already connected"),
    ({"events": [{"t_s": 1.0, "kind": "trip", "inverters": [1, 2, 3, 4, 5]}]}, r"trips the last connected inverter"),
    ({"events": [{"t_s": 1.0, "kind": "link", "edges": [[1, 7]], "status": "down"}]}, r"events\[1\]\.edges has \(1, 7\)"),
])
def test_bad_fault_specs_are_refused_naming_the_field(extra, match):
    with pytest.raises(ScenarioError, match=match):
        MicrogridCore(scenario=scenario(**extra))


def test_the_fault_report_section_replaces_its_own_block_only(tmp_path):
    from baselines.fault_results import END, MARK, write_section

    report = tmp_path / "r.md"
    report.write_text("# head\n\nkept\n")
    section = {"title": "T", "paper": "P", "body": ["one"]}
    write_section(report, section)
    write_section(report, {**section, "body": ["two"]})
    text = report.read_text()
    assert text.startswith("# head\n\nkept\n") and text.count(MARK) == 1 and text.count(END) == 1
    assert "two" in text and "one" not in text


def test_a_channel_too_large_for_memory_is_refused_naming_the_settings():
    sc = scenario(faults={"comm_delay_steps": 1000})
    with pytest.raises(ValueError, match=r"n_envs=30000 rows x 5 inverters with comm_delay_steps up to 1000 .* GB"):
        MicrogridCore(30000, scenario=sc, max_substep_s=1e-3)

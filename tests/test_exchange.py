"""Plans exchanged among communication neighbours: the channel they travel, and Koopman-DMPC's rounds.

The channel tests drive a policy that sends, in round r of step k, the plan [j, r, k] from
inverter j, and read what the harness put in each inbox, beside the env's own record of which
measurement messages arrived (read by the test, never by the policy).
"""

import json

import numpy as np
import pytest

from baselines.droop import droop_policy
from baselines.koopman_dmpc import koopman_dmpc_policy
from mg_envs.grids.grid_io import load_grid
from mg_envs.policy.messages import Endpoint
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import DistributedPolicy, rollout
from mg_envs.scenarios import scenario_path


class Stamps:
    """Sends [j, round, step] from every inverter; records every inbox after every delivery.

    ``probe`` (test side) is called at every act with the step number, to read the env.
    """

    name = "stamps"

    def __init__(self, rounds: int, probe=None):
        self.exchange_rounds = rounds
        self.probe = probe
        self.seen: list[dict] = []  # one per step: {round: [(inbox, ages) per inverter]}

    def reset(self, context):
        self.agents = context.agents
        self.k = -1

    def set_endpoints(self, endpoints):
        assert all(type(e) is Endpoint for e in endpoints)
        self.endpoints = endpoints

    def _send(self, rnd):
        for e in self.endpoints:
            e.outbox = [e.index, rnd, self.k]

    def act(self, observations):
        self.k += 1
        if self.probe is not None:
            self.probe(self.k)
        self.seen.append({})
        self._send(0)
        return {a: np.zeros(1, np.float32) for a in self.agents}

    def refine(self, rnd):
        self.seen[-1][rnd] = [({j: tuple(p.tolist()) for j, p in e.inbox.items()}, dict(e.age_steps))
                              for e in self.endpoints]
        self._send(rnd + 1)
        return {a: np.zeros(1, np.float32) for a in self.agents}


def _fault_scenario(**faults) -> dict:
    data = json.loads(scenario_path("load_step").read_text())
    return {**data, "faults": faults}


def test_without_faults_every_plan_arrives_at_once_over_the_graph_in_force_only():
    env = parallel_env(scenario="comm_change")
    policy = Stamps(rounds=2)
    rollout(policy, env, seed=0)
    grid = env.core.grid
    for k, step in enumerate(policy.seen):
        graph = grid.comm_adjacency("L1" if k <= 50 else "L2")  # the switch takes effect in step 50
        for rnd in (0, 1):
            for i, (inbox, ages) in enumerate(step[rnd]):
                assert sorted(inbox) == np.flatnonzero(graph[i]).tolist(), (k, rnd, i)
                assert all(inbox[j] == (j, rnd, k) and ages[j] == 0 for j in inbox)


def test_a_plan_arrives_only_over_an_edge_of_the_communication_graph_even_with_faults():
    env = parallel_env(scenario="faults/packet_drop")
    policy = Stamps(rounds=1)
    rollout(policy, env, seed=0)
    row = env.core.grid.comm_adjacency("L1")[0]
    assert row.tolist() == [0, 1, 0, 1, 0]
    heard = set().union(*(step[0][0][0].keys() for step in policy.seen))
    assert heard == {1, 3}


@pytest.mark.parametrize("rounds", [1, 3])
def test_a_dropped_plan_is_dropped_with_the_measurement_of_that_link_and_step_in_every_round(rounds):
    env = parallel_env(scenario=_fault_scenario(packet_drop_prob=0.4))
    masks = []

    def probe(k):  # what the channel delivered for the observation this act is computed on
        masks.append(env.core.faults.delivered[0] & (env.core.adjacency[0] > 0))

    policy = Stamps(rounds, probe)
    rollout(policy, env, seed=3)
    links = env.core.adjacency[0] > 0
    last = {}
    n_dropped = n_fresh = 0
    for k, step in enumerate(policy.seen):
        for i, j in zip(*np.nonzero(links)):
            for rnd in range(rounds):
                inbox, ages = step[rnd][i]
                if masks[k][i, j]:
                    assert inbox[j] == (j, rnd, k) and ages[j] == 0
                    last[(i, j, rnd)] = k
                    n_fresh += 1
                elif (i, j, rnd) in last:  # dropped: the last plan received, from that step
                    sent = last[(i, j, rnd)]
                    assert inbox[j] == (j, rnd, sent) and ages[j] == k - sent
                    n_dropped += 1
                else:
                    assert j not in inbox
    assert n_dropped > 0.3 * (n_dropped + n_fresh) * 0.8  # the draws did drop plans (40 % of them)


def test_a_delayed_plan_arrives_exactly_d_steps_later_and_nothing_before():
    delay = 3
    policy = Stamps(rounds=2)
    rollout(policy, scenario=_fault_scenario(comm_delay_steps=delay), seed=0)
    for k, step in enumerate(policy.seen):
        for rnd in (0, 1):
            inbox, ages = step[rnd][2]  # inverter 3 hears 2, 4 and 5 on L1
            if k < delay:
                assert inbox == {}
            else:
                assert inbox == {j: (j, rnd, k - delay) for j in (1, 3, 4)}
                assert ages == dict.fromkeys((1, 3, 4), delay)


def test_a_lost_link_holds_the_last_plan_and_a_tripped_inverter_sends_and_hears_nothing():
    env = parallel_env(scenario="faults/link_loss")
    policy = Stamps(rounds=1)
    rollout(policy, env, seed=0)
    # links 1-2 and 3-5 lost from t = 4 s (step 40) to 8 s (step 80): acts 41..80 see them down
    for k in (41, 60, 80):
        inbox, ages = policy.seen[k][0][0]
        assert inbox[1] == (1, 0, 40) and ages[1] == k - 40 and inbox[3] == (3, 0, k)
    assert policy.seen[81][0][0][0][1] == (1, 0, 81)
    env = parallel_env(scenario="faults/trip")
    policy = Stamps(rounds=1)
    rollout(policy, env, seed=0)
    # inverter 2 tripped at 3 s and reconnected at 7 s: no edges in between
    for k in (31, 50, 70):
        assert all(1 not in inbox for inbox, _ in policy.seen[k][0]), k
        assert policy.seen[k][0][1][0] == {}
    assert policy.seen[71][0][0][0][1] == (1, 0, 71)


def test_a_policy_with_endpoints_is_checked_and_an_outbox_must_hold_numbers():
    class Bad(Stamps):
        def _send(self, rnd):
            for e in self.endpoints:
                e.outbox = {"not": "a plan"}

    with pytest.raises(TypeError, match=r"inverter 1's outbox holds a dict: expected a plan"):
        rollout(Bad(rounds=1), scenario="load_step", max_cycles=2)
    with pytest.raises(ValueError, match=r"policy stamps: exchange_rounds=-2: expected an integer >= 0"):
        rollout(Stamps(rounds=-2), scenario="load_step", max_cycles=2)

    class NoRefine:
        name = "no-refine"
        exchange_rounds = 1

        def reset(self, context):
            self.agents = context.agents

        def set_endpoints(self, endpoints):
            pass

        def act(self, observations):
            return {a: np.zeros(1, np.float32) for a in self.agents}

    with pytest.raises(TypeError, match=r"policy no-refine has exchange_rounds=1 but no refine\(round_index\)"):
        rollout(NoRefine(), scenario="load_step", max_cycles=2)


def test_a_loop_of_your_own_exchanges_over_a_given_graph():
    """PolicyStepper with a GraphChannel: the same actions as rollout's on a fault-free scenario."""
    from mg_envs.policy.messages import GraphChannel
    from mg_envs.policy import PolicyStepper, make_context

    traj = rollout(koopman_dmpc_policy(preset="paper", exchange_rounds=2), scenario="load_step", seed=0,
                   max_cycles=20)
    env = parallel_env(scenario="load_step")
    obs, _ = env.reset(seed=0)
    context = make_context(env)
    policy = koopman_dmpc_policy(preset="paper", exchange_rounds=2)
    policy.reset(context)
    stepper = PolicyStepper(policy, context.n_agents, GraphChannel(context.adjacency))
    assert stepper.rounds == 2 and len(stepper.endpoints) == 5
    actions = []
    for _ in range(20):
        act, elapsed = stepper.step(obs)
        assert elapsed > 0
        actions.append([float(act[a][0]) for a in context.agents])
        obs, *_ = env.step(act)
    np.testing.assert_array_equal(np.array(actions), traj.actions)
    plain = koopman_dmpc_policy(preset="paper")
    plain.reset(context)
    with pytest.raises(ValueError, match=r"policy koopman-dmpc-exchange2 exchanges messages \(exchange_rounds=2\): "
                                         "give a channel"):
        PolicyStepper(koopman_dmpc_policy(preset="paper", exchange_rounds=2), 5)
    assert PolicyStepper(plain, 5).rounds == 0  # rounds 0: no channel needed


def _final_dev_pct(traj):
    return np.abs(traj.v[-1] / traj.v_ref_v - 1).max() * 100


def test_one_exchange_round_keeps_regulation_and_improves_consensus():
    base = rollout(koopman_dmpc_policy(preset="paper"), scenario="load_step", preset="paper", seed=0)
    policy = koopman_dmpc_policy(preset="paper", exchange_rounds=1)
    traj = rollout(policy, scenario="load_step", preset="paper", seed=0)
    assert _final_dev_pct(traj) < 0.1
    assert np.all(np.abs(traj.v / traj.v_ref_v - 1) < 0.05)
    assert policy.n_failures == 0
    # sharing plans lets every inverter anticipate its neighbours: (L V)_i shrinks
    assert traj.metrics()["consensus_err_rms_v"] < 0.9 * base.metrics()["consensus_err_rms_v"]


def test_the_exchange_follows_the_communication_graph_when_it_changes():
    policy = koopman_dmpc_policy(preset="paper", exchange_rounds=1)
    rollout(policy, scenario="comm_change", preset="paper", seed=0)
    star = load_grid().comm_adjacency("L2")  # the graph after t = 5 s
    assert [list(n) for n in policy.neighbours] == [list(np.flatnonzero(r)) for r in star]
    assert [sorted(e.inbox) for e in policy.endpoints] == [list(np.flatnonzero(r)) for r in star]


def test_refine_without_neighbours_keeps_the_action():
    policy = koopman_dmpc_policy(preset="paper", exchange_rounds=1)
    env_traj = rollout(policy, scenario="load_step", preset="paper", seed=0, max_cycles=3)
    ctrl = policy.locals[0]
    a = ctrl.u_v / ctrl.u_max
    assert ctrl.refine([]) == a
    assert env_traj.v.shape == (4, 5)


def test_plan_is_the_qp_prediction_of_the_applied_plan():
    policy = koopman_dmpc_policy(preset="paper", horizon=5)
    rollout(policy, scenario="load_step", preset="paper", seed=0, max_cycles=10)
    ctrl = policy.locals[2]
    plan = ctrl.plan()
    assert plan.shape == (5,)
    expected = ctrl.qp.phi_v @ ctrl._psi + ctrl.qp.gamma_v @ ctrl._plan_u + ctrl.offset[0]
    np.testing.assert_allclose(plan, expected, atol=1e-12)


def test_bad_exchange_rounds_are_rejected():
    with pytest.raises(ValueError, match=r"exchange_rounds=-1: expected an integer >= 0"):
        koopman_dmpc_policy(preset="paper", exchange_rounds=-1)
    with pytest.raises(TypeError, match="needs local controllers with plan"):
        policy = DistributedPolicy("x", droop_policy()._make_local, exchange_rounds=1)
        rollout(policy, scenario="load_step", max_cycles=2)

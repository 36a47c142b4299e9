"""Koopman-DMPC with rounds of exchanging predicted trajectories among communication neighbours."""

import numpy as np
import pytest

from baselines.droop import droop_policy
from baselines.koopman_dmpc import koopman_dmpc_policy
from mg_envs.grid import load_grid
from mg_envs.policy import DistributedPolicy, rollout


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

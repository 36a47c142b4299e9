"""The voltage-and-frequency task inside the simulator: its actions, sharing terms, reward and
observation fields, computed from a :class:`~mg_envs.sim.core.MicrogridCore`'s arrays.

The task's definitions (field list, weights, stage cost) are :mod:`mg_envs.sim.vf_task`; this
module applies them to the core's state, the true one or (in a fault scenario) what the
inverters measured and received. The core calls these functions only when ``task`` is
``"voltage_frequency"``; the voltage task never reaches them.
"""

from __future__ import annotations

import numpy as np

from mg_envs.errors import ActionError
from mg_envs.scenarios.scenario import Scenario
from mg_envs.sim import vf_task
from mg_envs.sim.actions import REAL_KINDS, joint_actions


def split_actions(core, actions):
    """(a_V (n_envs, n_inv), a_omega clipped to [-1, 1], a_omega's clipping flags) of V+f ``actions``
    (n_envs, n_inv, 2), checked (shape, real and finite entries, naming the agent) before any state changes."""
    shape = (core.n_envs, core.n_inv, 2)
    if type(actions) is not np.ndarray or actions.dtype.kind not in REAL_KINDS or actions.dtype.itemsize > 8:
        actions = joint_actions(actions, core.agents, shape, check_finite=False)
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != shape:
        raise ActionError(f"expected actions of shape {shape} (n_envs, n_inverters, 2: a_V and a_omega) of "
                          f"task='voltage_frequency' but found {actions.shape}")
    bad = ~np.isfinite(actions)
    if bad.any():
        r, i, k = map(int, np.argwhere(bad)[0])
        where = f"row {r}, " if core.n_envs > 1 else ""
        raise ActionError(f"action for {where}agent {core.agents[i]!r}, component {('a_V', 'a_omega')[k]}, is "
                          f"{float(actions[r, i, k])!r}; expected a finite number in [-1, 1]")
    a_omega = actions[..., 1]
    return np.ascontiguousarray(actions[..., 0]), np.clip(a_omega, -1.0, 1.0), np.abs(a_omega) > 1.0

def sharing_terms(core):
    """((L m P)_i in rad/s, (L n Q)_i in V), each (n_envs, n_inv), of the true state on the graph in force."""
    net = core.networks
    lists = net.neighbour_lists()
    mp = core.params.m_rad_s_per_w * core.p
    nq = core.params.n_v_per_var * core.q
    deg = net.degree
    p_share = deg * mp - vf_task.neighbour_sums(mp, net.adjacency, lists)
    q_share = deg * nq - vf_task.neighbour_sums(nq, net.adjacency, lists)
    return p_share, q_share

def reward(core) -> np.ndarray:
    """The V+f reward (n_envs, n_inv) of :func:`mg_envs.sim.vf_task.vf_stage_cost` on the true state."""
    p_share, q_share = sharing_terms(core)
    cost = vf_task.vf_stage_cost(core.omega, p_share, core.v, core.v_ref, q_share, core.u - core.u_prev,
                                 core.u_omega - core.u_omega_prev, core.u_max, core.u_omega_max, core.vf_weights)
    return vf_task.vf_reward(cost, core.v, core.v_ref, core.vf_weights)

def fields(core) -> np.ndarray:
    """The V+f task's extra observation fields (n_envs, n_inv, 4): from the true state, or, in a
    fault scenario, from the measurements and what the channel delivered (as the voltage fields)."""
    net, m = core.networks, core.params.m_rad_s_per_w
    f = core.faults
    if f is None:
        lists = net.neighbour_lists()
        s_om = vf_task.neighbour_sums(core.omega, net.adjacency, lists)
        s_mp = vf_task.neighbour_sums(m * core.p, net.adjacency, lists)
        return vf_task.vf_fields(core.u_omega, core.omega, core.p, m, net.degree, s_om, s_mp, core.u_omega_max)
    a = net.adjacency
    deg = a.sum(axis=2)
    s_om = np.einsum("bij,bij->bi", a, f.recv[..., 2])
    s_mp = np.einsum("bij,bij->bi", a, f.recv[..., 3])
    out = vf_task.vf_fields(core.u_omega, f.meas[..., 3], f.meas[..., 1], m, deg, s_om, s_mp, core.u_omega_max)
    out[f.tripped] = 0.0
    return out

def task_of(task, scenario: Scenario) -> str:
    """The task of an env: the keyword, else the scenario's, else the voltage task; they must agree."""
    if task is not None:
        vf_task.check_task(task)
        if scenario.task is not None and scenario.task != task:
            raise ValueError(f"task={task!r} but scenario {scenario.name!r} is written for task={scenario.task!r}; "
                             "leave task out or pass the scenario's")
        return task
    return scenario.task or vf_task.VOLTAGE

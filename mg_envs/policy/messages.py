"""Messages between the inverters of a distributed policy: endpoints the harness fills.

A policy that exchanges plans (a :class:`mg_envs.policy.DistributedPolicy` with
``exchange_rounds > 0``, or any policy with ``set_endpoints``) is given, once per episode right
after ``reset``, one :class:`Endpoint` per inverter (a tuple in agent order). An endpoint is
plain data and holds nothing callable: the policy writes the plan an inverter sends into its
``outbox``; between two calls of the policy the harness (:func:`mg_envs.policy.rollout`) moves
the outboxes into the neighbours' ``inbox`` through the channel model below. The policy never
holds a reference to the harness, the env or the channel: it cannot ask for anything, it only
finds what arrived.

One control step with ``R = exchange_rounds`` (the policy's attribute)::

    actions = policy.act(observations)   # each endpoint's outbox: that inverter's round-0 plan
    for r in range(R):
        harness: deliver round r          # outboxes -> inboxes, through the channel
        actions = policy.refine(r)        # reads the inboxes, writes the outboxes of round r + 1

The actions of the last call are applied. ``rollout`` times ``act`` and every ``refine`` (the
fleet time, ``Trajectory.act_time_fleet_s``); the delivery itself is the simulated network and
is not timed.

**The channel** is the one the measurements travel (:mod:`mg_envs.sim.fault_channel`). Number the
control steps k = 0, 1, ... (act number k gets the observation measured at the end of step
k - 1, or at reset for k = 0). The plan inverter j sends in round r of step k reaches inverter
i in round r of step k + d, d the scenario's ``comm_delay_steps`` (0 without faults), if and
only if, at step k + d:

* (i, j) is an edge of the communication graph in force (the graph the observation of step
  k + d was measured on; a tripped inverter has no edges),
* the link (i, j) is up (not lost by a ``link`` event), and
* the packet on (i, j) is not dropped.

These three are one mask, :attr:`mg_envs.sim.fault_channel.FaultRuntime.delivered`: the drop draw
made once per directed link and step for the measurement of that step, reused as it is. A
link that drops the neighbour's measurement of step k + d drops every round's plan of that
step too, and a link that delivers the measurement delivers every round's plan. Without faults
the mask is the communication graph in force: no delay, no drop.

What the inbox holds: for each neighbour j of the graph in force, the last plan received from
j *in the same round index* (fresh when it arrived now, else the one held from an earlier
step), with ``age_steps[j]`` the number of steps since it was sent (``d`` for a fresh one, more
for a held one). No entry for j before anything from j has arrived (the first d steps, or when
every packet so far was dropped) or while (i, j) is not an edge of the graph in force. A plan is
an array of real numbers; the harness delivers a read-only float64 copy, the same object to
every receiver. ``None`` in an outbox sends nothing (a tripped inverter's controller is not
called and sends nothing).
"""

from __future__ import annotations

import numpy as np

__all__ = ["Endpoint", "GraphChannel", "PlanChannel"]


class Endpoint:
    """One inverter's message endpoint: data only, written by the policy and by the harness.

    Attributes:
        index: the inverter (0-based, agent order).
        outbox: the plan this inverter sends in the coming round (the policy writes it; an array
            of real numbers or None).
        inbox: {j: read-only float64 array}, the last plan held from each neighbour j in the
            round just delivered (the harness writes it; see the module docstring).
        age_steps: {j: int}, control steps since the plan in ``inbox[j]`` was sent.
    """

    __slots__ = ("index", "outbox", "inbox", "age_steps")

    def __init__(self, index: int):
        self.index = int(index)
        self.outbox = None
        self.inbox: dict[int, np.ndarray] = {}
        self.age_steps: dict[int, int] = {}

    def __repr__(self) -> str:
        return f"Endpoint(index={self.index}, inbox from {sorted(self.inbox)})"


def _as_plan(value, index: int):
    """``value`` as a read-only float64 copy (None stays None)."""
    if value is None:
        return None
    try:
        plan = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"inverter {index + 1}'s outbox holds a {type(value).__name__}: expected a plan "
                        f"(an array of real numbers) or None ({exc})") from None
    plan.flags.writeable = False
    return plan


class _Channel:
    """Delivery into endpoints, given per step the graph, the arrival mask and the delay."""

    def __init__(self):
        self._sent: dict[tuple[int, int], tuple] = {}  # (step, round) -> each inverter's plan
        self._held: dict[tuple[int, int, int], tuple[np.ndarray, int]] = {}  # (i, j, round) -> (plan, sent at)

    def _deliver(self, endpoints, k: int, round_index: int, graph: np.ndarray, arrives: np.ndarray,
                 delay: int) -> None:
        self._sent[(k, round_index)] = tuple(_as_plan(e.outbox, i) for i, e in enumerate(endpoints))
        for key in [key for key in self._sent if key[0] < k - delay]:
            del self._sent[key]
        source = self._sent.get((k - delay, round_index))
        for i, endpoint in enumerate(endpoints):
            inbox, age = {}, {}
            for j in np.flatnonzero(graph[i]).tolist():
                key = (i, j, round_index)
                if source is not None and arrives[i, j] and source[j] is not None:
                    self._held[key] = (source[j], k - delay)
                held = self._held.get(key)
                if held is not None:
                    inbox[j], age[j] = held[0], k - held[1]
            endpoint.inbox, endpoint.age_steps = inbox, age


class PlanChannel(_Channel):
    """The harness's side of the exchange for row ``r`` of a core: moves plans between endpoints.

    It reads the env's channel (graph in force, link state, the step's drop draws, the delay)
    and writes the endpoints' inboxes; it is never handed to a policy.
    """

    def __init__(self, core, r: int = 0):
        super().__init__()
        self._core, self._r = core, r

    def deliver(self, endpoints, round_index: int) -> None:
        """Send every endpoint's outbox for round ``round_index`` of this step; fill the inboxes."""
        core, r = self._core, self._r
        faults = core.faults
        graph = core.adjacency[r] > 0
        arrives = graph if faults is None else graph & faults.delivered[r]
        delay = 0 if faults is None else int(faults.cdelay[r])
        self._deliver(endpoints, int(core.steps[r]), round_index, graph, arrives, delay)


class GraphChannel(_Channel):
    """Delivery without an env, for a loop of your own: every plan reaches the neighbours in
    ``adjacency`` ((n_inv, n_inv) 0/1, an attribute you may replace when the links change) in its
    own round, no delay, no drop. A round-0 delivery starts a new step."""

    def __init__(self, adjacency):
        super().__init__()
        self.adjacency = np.asarray(adjacency)
        self._k = -1

    def deliver(self, endpoints, round_index: int) -> None:
        if round_index == 0:
            self._k += 1
        graph = np.asarray(self.adjacency) > 0
        self._deliver(endpoints, self._k, round_index, graph, graph, 0)

"""Timing is measured the same way for every policy.

rollout times ``act`` for the whole fleet, for any policy; per-inverter cycle times come only
from a DistributedPolicy (which times each local controller itself), solver times only from
local controllers that report one. A fake clock makes the measured durations exact, so the
tests assert what is timed, not how fast this machine is.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import mg_envs.policy.protocol as protocol_module
import mg_envs.policy.harness as harness_module
from baselines.consensus import consensus_policy
from mg_envs.evaluation.metrics import TIMING_UNITS, format_table
from mg_envs.policy import DistributedPolicy, rollout

STEPS = 6
N_INV = 5


class FakeClock:
    """perf_counter stand-in: time moves only when a policy says it worked (integer seconds)."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def work(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def clock(monkeypatch):
    fake = FakeClock()
    # the clock of DistributedPolicy (each local controller) and of the rollout's stepper (the fleet)
    monkeypatch.setattr(protocol_module, "perf_counter", fake)
    monkeypatch.setattr(harness_module, "perf_counter", fake)
    return fake


class FleetPolicy:
    """Computes every inverter's action in one call, and claims a per-inverter time of its own."""

    name = "fleet"

    def __init__(self, clock: FakeClock):
        self.clock = clock

    def reset(self, context):
        self.agents = context.agents

    def act(self, observations):
        self.clock.work(7.0)
        self.last_cycle_time_s = np.full(len(self.agents), 7.0)  # a batched call charged to each: ignored
        self.last_solver_time_s = np.full(len(self.agents), 3.0)  # not a distributed policy: ignored
        return {a: np.zeros(1, np.float32) for a in self.agents}


class Local:
    """Inverter i works (i + 1) s per act and 10 s per exchange round; reports a 0.5 s solve."""

    def __init__(self, clock: FakeClock, report_solver: bool):
        self.clock = clock
        self.report_solver = report_solver

    def reset(self, context, index):
        self.index = index

    def act(self, observation):
        self.clock.work(self.index + 1.0)
        if self.report_solver:
            self.last_solver_time_s = 0.5 * (self.index + 1)
        return 0.0

    def plan(self):
        return None

    def refine(self, neighbour_plans):
        self.clock.work(10.0)
        return 0.0


def test_a_fleet_policy_gets_the_fleet_time_and_no_per_inverter_times(clock):
    traj = rollout(FleetPolicy(clock), scenario="load_step", max_cycles=STEPS)
    assert traj.act_time_fleet_s.shape == (STEPS,) and np.all(traj.act_time_fleet_s == 7.0)
    assert traj.cycle_time_s.shape == (STEPS, N_INV) and np.isnan(traj.cycle_time_s).all()
    assert np.isnan(traj.solver_time_s).all()
    m = traj.metrics()
    assert m["act_time_fleet_us_median"] == 7e6 and m["act_time_fleet_us_p99"] == 7e6
    assert all(math.isnan(m[k]) for k in TIMING_UNITS if not k.startswith("act_time_fleet"))


@pytest.mark.parametrize("exchange_rounds", [0, 2])
def test_a_distributed_policy_gets_each_inverters_own_time_and_the_fleet_holds_them_all(clock, exchange_rounds):
    policy = DistributedPolicy("probe", lambda: Local(clock, True), exchange_rounds=exchange_rounds)
    traj = rollout(policy, scenario="load_step", max_cycles=STEPS)
    own = np.arange(1.0, N_INV + 1) + 10.0 * exchange_rounds
    assert np.array_equal(traj.cycle_time_s, np.tile(own, (STEPS, 1)))
    assert np.array_equal(traj.act_time_fleet_s, np.full(STEPS, own.sum()))  # nothing timed twice or lost
    assert np.array_equal(traj.solver_time_s, np.tile(0.5 * np.arange(1.0, N_INV + 1), (STEPS, 1)))
    m = traj.metrics()
    assert m["cycle_time_per_inverter_us_median"] == np.median(own) * 1e6
    assert m["solver_time_per_inverter_us_median"] == 1.5e6
    assert m["act_time_fleet_us_median"] == own.sum() * 1e6


def test_solver_time_is_nan_where_the_local_controller_reports_none(clock):
    traj = rollout(DistributedPolicy("probe", lambda: Local(clock, False)), scenario="load_step", max_cycles=STEPS)
    assert np.isnan(traj.solver_time_s).all() and np.all(traj.cycle_time_s > 0)
    assert math.isnan(traj.metrics()["solver_time_per_inverter_us_median"])


def test_real_clock_times_are_finite_and_positive_where_they_apply():
    traj = rollout(consensus_policy(), scenario="load_step", max_cycles=STEPS)
    assert np.all(np.isfinite(traj.act_time_fleet_s) & (traj.act_time_fleet_s > 0))
    assert np.all(np.isfinite(traj.cycle_time_s) & (traj.cycle_time_s > 0))
    assert np.isnan(traj.solver_time_s).all()  # consensus has no solver
    m = traj.metrics()
    for key in ("act_time_fleet_us_median", "act_time_fleet_us_p99", "cycle_time_per_inverter_us_median",
                "cycle_time_per_inverter_us_p99"):
        assert math.isfinite(m[key]) and m[key] > 0, key


def test_the_table_and_json_name_every_timing_column_and_leave_blanks_where_none_applies(clock):
    from mg_envs.evaluation.output import json_safe

    fleet = rollout(FleetPolicy(clock), scenario="load_step", max_cycles=STEPS).metrics()
    local = rollout(DistributedPolicy("probe", lambda: Local(clock, True)), scenario="load_step",
                    max_cycles=STEPS).metrics()
    lines = format_table({"fleet": fleet, "probe": local}).splitlines()
    rows = {line.split()[0]: line.split() for line in lines[2:]}
    assert rows["cycle_time_per_inverter_us_median"][-2:] == ["-", "3e+06"]
    assert rows["act_time_fleet_us_median"][-2:] == ["7e+06", "1.5e+07"]
    data = json.loads(json.dumps(json_safe(fleet), allow_nan=False))
    assert data["cycle_time_per_inverter_us_p99"] is None and data["act_time_fleet_us_p99"] == 7e6

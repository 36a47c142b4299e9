"""Trajectories stay bit-identical: a hash of every shipped grid and scenario, recorded once.

Each case runs a fixed action sequence (drawn from its own seeded generator) through the env
and hashes the exact float64 bytes of the state, observation and reward at every step. The
observation enters by its base fields, selected by name (``BASE_OBS_FIELDS``): fields appended
later (``alive``, ...) do not move the hash; their values are pinned by their own tests. A change
of layout, of a kernel's code or of the order of a floating-point sum shows up here; a change of
the physics that is meant (a new model switched on for a grid) is recorded again with

    python tests/test_trajectory_hashes.py --write

and the commit says why the numbers moved.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

HASHES = Path(__file__).with_name("data") / "trajectory_hashes.json"
STEPS = 60


def _cases() -> list[tuple[str, str, str, str, int]]:
    """(grid, scenario, preset, physics, n_envs) of every shipped grid and scenario (the fault
    scenarios included: ``shipped_scenarios`` lists them)."""
    from mg_envs.grids.grid_io import shipped_grids
    from mg_envs.scenarios import shipped_scenarios

    cases = []
    for grid in shipped_grids():
        for sc in shipped_scenarios(grid):
            cases.append((grid, sc, "default", "phasor", 1))
    for sc in ("load_step", "line_switch", "comm_change", "random_train"):
        cases.append(("ieee14_paper", sc, "stressed", "phasor", 1))
        cases.append(("ieee14_paper", sc, "paper", "paper", 1))
    cases.append(("synthetic_feeder_40", "random_train", "default", "phasor", 1))
    cases.append(("synthetic_meshed_12_seed3", "random_test", "default", "phasor", 1))
    cases.append(("ieee14_paper", "random_train", "default", "phasor", 3))
    cases.append(("ieee33", "random_train", "default", "phasor", 3))
    return cases


def _case_id(case) -> str:
    grid, sc, preset, physics, n_envs = case
    return f"{grid}:{sc}:{preset}:{physics}:{n_envs}"


def trajectory_hash(grid: str, scenario: str, preset: str, physics: str, n_envs: int) -> str:
    """sha256 of the exact bytes of (state, observation, reward) over STEPS steps of the core."""
    from mg_envs.sim.core import MicrogridCore
    from mg_envs.sim.observation import BASE_OBS_FIELDS, select_fields

    kw = {} if preset == "default" else {"preset": preset}
    core = MicrogridCore(n_envs, scenario=scenario, grid=grid, physics=physics, **kw)
    core.reset_rows(np.arange(n_envs), [11 + r for r in range(n_envs)])
    rng = np.random.default_rng(2024)
    h = hashlib.sha256()
    for k in range(STEPS):
        a = 0.4 * rng.uniform(-1.0, 1.0, size=(n_envs, core.n_inv))
        rew, term, trunc, _, _ = core.step(a)
        for arr in (core.v, core.omega, core.p, core.q, core.zr, core.zi, np.asarray(rew, dtype=np.float64),
                    np.asarray(select_fields(core.observations(), BASE_OBS_FIELDS), dtype=np.float64)):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        done = np.flatnonzero(np.asarray(term) | np.asarray(trunc))
        if done.size:
            core.reset_rows(done, [1000 + 7 * k + int(r) for r in done])
    return h.hexdigest()


@pytest.fixture(scope="module")
def recorded() -> dict[str, str]:
    return json.loads(HASHES.read_text())


@pytest.mark.parametrize("case", _cases(), ids=_case_id)
def test_the_trajectory_is_bit_identical_to_the_recorded_one(case, recorded):
    key = _case_id(case)
    assert key in recorded, f"{key} has no recorded hash: run python tests/test_trajectory_hashes.py --write"
    assert trajectory_hash(*case) == recorded[key]


def test_the_alive_field_follows_the_trip_and_reconnection_times_of_the_scenario_file():
    """``alive`` (appended after the base fields, so outside the hash) is 1 before the trip, 0
    while the inverter is out and 1 after its reconnection, at the times faults/trip gives; the
    other inverters stay 1. The observation after step k shows the configuration of step k."""
    from mg_envs.scenarios import scenario_path
    from mg_envs.sim.core import MicrogridCore
    from mg_envs.sim.observation import ALIVE

    events = json.loads(scenario_path("faults/trip").read_text())["events"]
    (t_trip,) = [e["t_s"] for e in events if e["kind"] == "trip"]
    (t_back,) = [e["t_s"] for e in events if e["kind"] == "reconnect"]
    (who,) = {i - 1 for e in events if e["kind"] in ("trip", "reconnect") for i in e["inverters"]}
    core = MicrogridCore(1, scenario="faults/trip")
    core.reset_rows([0], [11])
    alive = [core.observations()[0, :, ALIVE].copy()]
    rng = np.random.default_rng(2024)
    for _ in range(core.max_cycles):
        core.step(0.4 * rng.uniform(-1.0, 1.0, size=(1, core.n_inv)))
        alive.append(core.observations()[0, :, ALIVE].copy())
    alive = np.array(alive)  # (1 + steps, n_inv): at reset, then after each step
    t_start = np.arange(alive.shape[0] - 1) * core.dt  # start of the step each row ends
    expected = np.ones_like(alive)
    expected[1:, who] = np.where((t_start >= t_trip - 1e-9) & (t_start < t_back - 1e-9), 0.0, 1.0)
    np.testing.assert_array_equal(alive, expected)
    assert expected[:, who].sum() == alive.shape[0] - round((t_back - t_trip) / core.dt)  # 40 steps out


def test_the_hash_sees_a_change_in_the_last_bit():
    from mg_envs.sim.core import MicrogridCore

    core = MicrogridCore(1, scenario="load_step")
    core.reset_rows([0], [11])
    a = np.full((1, core.n_inv), 0.1)
    core.step(a)
    before = hashlib.sha256(core.v.tobytes()).hexdigest()
    core.v[0, 0] = np.nextafter(core.v[0, 0], np.inf)
    assert hashlib.sha256(core.v.tobytes()).hexdigest() != before


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_trajectory_hashes.py --write")
    out = {_case_id(c): trajectory_hash(*c) for c in _cases()}
    HASHES.parent.mkdir(exist_ok=True)
    HASHES.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"{len(out)} hashes written to {HASHES}")

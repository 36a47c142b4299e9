"""The benchmark grids: their data, their presets and scenarios, every env face on them, and
clear errors for bad grid files. None of this needs pandapower (tests/test_pandapower.py does)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import mg_envs
from mg_envs import microgrid_v0
from mg_envs.errors import GridError, PresetError, ScenarioError
from mg_envs.grids.grid import Grid, Line, electrical_neighbours
from mg_envs.grids.grid_io import grid_from_dict, grid_to_dict, load_grid
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.grids.network import admittance_matrix, base_loads, load_admittances, reduce_network
from mg_envs.grids.pandapower_export import bus_voltages
from mg_envs.grids.presets import get_preset
from mg_envs.scenarios import load_scenario, shipped_scenarios
from mg_envs.scenarios.schedule import apply_event, compile_scenario
from mg_envs.envs.vector_env import MicrogridVectorEnv

BENCHMARKS = {  # name: (buses, inverters, load buses, nominal voltage V, f0 Hz)
    "cigre_lv": (54, 13, 15, 400.0, 50.0),
    "ieee33": (45, 12, 32, 12_660.0, 60.0),
    "cigre_mv": (30, 15, 11, 20_000.0, 50.0),
}
GRID_SCENARIOS = ("load_step", "line_switch", "comm_change", "random_train", "random_test", "random_ood")
SMALL6 = Path(mg_envs.__file__).parent / "data" / "grids" / "small6.json"


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_benchmark_grid_sizes_sources_and_presets(name):
    n_buses, n_inv, n_loads, v_base, f0 = BENCHMARKS[name]
    grid = load_grid(name)
    assert (grid.n_buses, grid.n_inverters, len(grid.load_buses)) == (n_buses, n_inv, n_loads)
    assert grid.v_base_v == v_base and grid.f0_hz == f0
    assert "pandapower" in grid.source and ("C6.04.02" in grid.source or "Baran" in grid.source)
    assert grid.agents == tuple(f"inverter_{k}" for k in range(1, n_inv + 1))
    preset = get_preset(None, grid)
    assert preset.name == grid.default_preset == "nominal"
    assert np.all(np.asarray(preset.v_ref_v) == v_base)
    # set points share the base load in proportion to the ratings; m S and n S are the same
    # for every inverter (1 % of 2 pi f0 and 2 % of V_ref at rated power)
    p, q = base_loads(grid, preset)
    assert sum(preset.p_ref_w) == pytest.approx(p.sum()) and sum(preset.q_ref_var) == pytest.approx(q.sum())
    rating = 0.01 * 2 * math.pi * f0 / np.asarray(preset.m_rad_s_per_w)
    assert np.allclose(np.asarray(preset.n_v_per_var) * rating, 0.02 * v_base)
    assert np.allclose(np.asarray(preset.p_ref_w) / rating, p.sum() / rating.sum())
    assert all(ln.r_ohm > 0 for ln in grid.lines)                  # lossy, as in the data
    # the generated graph joins electrical neighbours, stored in the file, connected
    adj = grid.comm_adjacency("electrical")
    lap = np.diag(adj.sum(1)) - adj
    assert np.sort(np.linalg.eigvalsh(lap))[1] > 1e-9


def test_ieee33_loads_are_baran_and_wus():
    grid = load_grid("ieee33")
    p, q = base_loads(grid, get_preset(None, grid))
    assert p[1] == pytest.approx(100e3) and q[1] == pytest.approx(60e3)     # bus 2: 100 kW, 60 kvar
    assert p[:33].sum() == pytest.approx(3.715e6) and q[:33].sum() == pytest.approx(2.3e6)
    assert p[0] == 0.0                                                          # the substation bus
    # five tie lines, normally open
    assert sum(ln.normally_open for ln in grid.lines) == 5


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_grid_file_round_trip(name):
    grid = load_grid(name)
    again = grid_from_dict(json.loads(json.dumps(grid_to_dict(grid))))
    assert grid_to_dict(again) == grid_to_dict(grid)


def test_electrical_neighbours_on_a_feeder():
    # 1 - 2 - 3 - 4 - 5 with a lateral 3 - 6; inverters at 1, 3, 5, 6
    lines = [Line(f"L{k}", a, b, 1.0) for k, (a, b) in enumerate([(1, 2), (2, 3), (3, 4), (4, 5), (3, 6)])]
    assert electrical_neighbours(6, lines, [1, 3, 5, 6]) == ((1, 2), (2, 3), (2, 4))
    # a normally open tie 5 - 6 is not a path
    lines.append(Line("T", 5, 6, 1.0, normally_open=True))
    assert electrical_neighbours(6, lines, [1, 3, 5, 6]) == ((1, 2), (2, 3), (2, 4))
    assert electrical_neighbours(6, lines, [1, 3, 5, 6], [True] * 6) == ((1, 2), (2, 3), (2, 4), (3, 4))


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_load_step_resolves_bus_by_bus(name):
    grid = load_grid(name)
    preset = get_preset(None, grid)
    sc = load_scenario("load_step", grid)
    assert sc.grid == name
    compiled = compile_scenario(sc, grid, preset)
    base_p, base_q = base_loads(grid, preset)
    stepped = np.array(compiled.events_by_step[50][0].buses) - 1
    assert np.all(compiled.initial.load_p_w[stepped] == 0.0)
    rest = np.setdiff1d(np.array(grid.load_buses) - 1, stepped)
    assert np.array_equal(compiled.initial.load_p_w[rest], base_p[rest])
    after = apply_event(compiled.initial, compiled.events_by_step[50][0], grid, preset)
    assert np.array_equal(after.load_p_w, base_p) and np.array_equal(after.load_q_var, base_q)


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_every_face_constructs_and_steps_on_every_scenario(name):
    grid = load_grid(name)
    n = grid.n_inverters
    assert set(GRID_SCENARIOS) <= set(shipped_scenarios(grid))
    for sc in GRID_SCENARIOS:
        env = microgrid_v0.parallel_env(grid=name, scenario=sc)
        obs, _ = env.reset(seed=1)
        assert env.agents == [f"inverter_{k}" for k in range(1, n + 1)]
        for _ in range(3):
            obs, rew, term, trunc, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
        assert all(np.all(np.isfinite(o)) for o in obs.values()) and not any(term.values())
        v = np.array([infos[a]["v"] for a in env.agents])
        assert np.all(np.abs(v / grid.v_base_v - 1) < 0.1)   # inside the 0.9-1.1 band after 0.3 s
    aec = microgrid_v0.env(grid=name, scenario="line_switch")
    aec.reset(seed=0)
    for agent in aec.agent_iter(2 * n):
        aec.step(np.zeros(1, np.float32))
    gym_env = MicrogridEnv(grid=name, scenario="comm_change")
    obs, _ = gym_env.reset(seed=0)
    assert gym_env.action_space.shape == (n,)
    gym_env.step(np.zeros(n, np.float32))
    vec = MicrogridVectorEnv(3, grid=name, scenario="random_train")
    vec.reset(seed=[0, 1, 2])
    _, rew, term, trunc, _ = vec.step(np.zeros((3, n), np.float32))
    assert rew.shape[0] == 3 and not np.any(term)


@pytest.mark.parametrize("name", ["synthetic_feeder_10", "synthetic_ring_12_seed3"])
def test_synthetic_grids_by_name(name):
    grid = load_grid(name)
    assert grid.n_inverters == int(name.split("_")[2]) and grid.n_buses == 2 * grid.n_inverters
    env = microgrid_v0.parallel_env(grid=name, scenario="random_train")
    env.reset(seed=0)
    env.step({a: np.zeros(1, np.float32) for a in env.agents})
    assert len(env.agents) == grid.n_inverters


def test_paper_grid_keeps_its_presets_and_scenarios():
    grid = load_grid()
    assert get_preset(None, grid).name == "paper" and get_preset("stressed", grid).name == "stressed"
    assert load_scenario("load_step", grid) == load_scenario("load_step")
    assert "load_step" in shipped_scenarios(grid) and "load_step" in shipped_scenarios()


def test_presets_and_scenarios_belong_to_their_grid():
    ieee33 = load_grid("ieee33")
    with pytest.raises(PresetError, match=r"preset 'paper' is made for the paper's 120 V grid; grid 'ieee33' carries its own presets \['nominal'\]"):
        get_preset("paper", ieee33)
    with pytest.raises(PresetError, match=r"unknown preset 'nominl' \(did you mean 'nominal'\?\); expected one of \['nominal'\]"):
        get_preset("nominl", ieee33)
    with pytest.raises(ScenarioError, match=r"scenario 'nmpc_compare' is written for grid 'ieee14_paper'; grid 'ieee33' has no scenario of that name"):
        load_scenario("nmpc_compare", ieee33)
    with pytest.raises(ScenarioError, match=r"the scenario is written for grid 'ieee33' \(its 'grid' field\)"):
        microgrid_v0.parallel_env(scenario="ieee33/load_step")
    with pytest.raises(PresetError, match=r"preset 'nominal': p_ref_w has 12 values, expected 1 or 5 \(one per inverter\)"):
        microgrid_v0.parallel_env(preset=get_preset(None, ieee33), scenario="load_step")
    other = get_preset(None, ieee33).with_overrides(p_ref_w=1e4, q_ref_var=0.0, m_rad_s_per_w=1e-4, n_v_per_var=1e-4,
                                                       s_rated_va=1e4)
    with pytest.raises(ScenarioError, match=r"base_load_p_w has 45 values, expected 1 or 14 \(one per bus of the grid\)"):
        microgrid_v0.parallel_env(preset=other, scenario="load_step")


def test_lossy_network_power_balance():
    """On resistive lines the inverters supply the loads plus the I^2 R losses of every line, and
    the Kron reduction, exact for constant-impedance loads, gives the same injections as the
    full network: S_inv = E conj(Y_red E) = V conj(Y V) at the inverter buses."""
    grid = load_grid("cigre_lv")
    preset = get_preset(None, grid)
    p, q = base_loads(grid, preset)
    closed = grid.normally_closed()
    red = reduce_network(grid, closed, p, q, preset.v_ref_v).y_red
    rng = np.random.default_rng(0)
    e = preset.v_ref_v * (1 + 0.02 * rng.standard_normal(grid.n_inverters)) * np.exp(1j * 0.01 * rng.standard_normal(grid.n_inverters))
    s_inv = e * np.conj(red @ e)
    v = bus_voltages(grid, e, p, q, preset.v_ref_v)
    y = admittance_matrix(grid, closed, load_admittances(p, q, preset.v_ref_v))
    s_bus = v * np.conj(y @ v)
    inv = np.array(grid.inverter_buses) - 1
    assert np.allclose(s_bus[inv], s_inv, rtol=0, atol=1e-6 * np.abs(s_inv).max())
    assert np.abs(np.delete(s_bus, inv)).max() < 1e-6 * np.abs(s_inv).max()     # no injection elsewhere
    losses = 0.0
    w = 2 * math.pi * grid.f0_hz
    for k, ln in enumerate(grid.lines):
        if closed[k]:
            i = (v[ln.from_bus - 1] - v[ln.to_bus - 1]) / complex(ln.r_ohm, w * ln.l_mh * 1e-3)
            losses += abs(i) ** 2 * ln.r_ohm
    load = np.sum(p * np.abs(v) ** 2 / preset.v_ref_v**2)
    assert s_inv.real.sum() == pytest.approx(load + losses, rel=1e-9)
    assert losses > 0.005 * load                                                  # lossy indeed


# --------------------------------------------------------------------------- bad grid files
def _small6():
    return json.loads(SMALL6.read_text())


BAD_GRIDS = [
    ("string_bus", lambda g: g["lines"][0].update(from_bus="1"), r"lines\[0\]\.from_bus='1'; expected an integer"),
    ("fractional_bus", lambda g: g["lines"][1].update(to_bus=2.5), r"lines\[1\]\.to_bus=2\.5; expected an integer"),
    ("negative_r", lambda g: g["lines"][2].update(r_ohm=-0.1), r"line L34 has r_ohm=-0\.1; expected a resistance >= 0"),
    ("string_l", lambda g: g["lines"][2].update(l_mh="1.0"), r"lines\[2\]\.l_mh='1\.0'; expected a finite number"),
    ("unknown_line_key", lambda g: g["lines"][0].update(r_ohms=0.1), r"lines\[0\]: unknown key 'r_ohms' \(did you mean 'r_ohm'\?\)"),
    ("missing_l", lambda g: g["lines"][0].pop("l_mh"), r"lines\[0\] is missing field 'l_mh'"),
    ("unknown_load_bus", lambda g: g.update(load_buses=[2, 4, 9]), r"load_buses: bus 9 is outside 1\.\.6"),
    ("open_flag", lambda g: g["lines"][0].update(normally_open="yes"), r"lines\[0\]\.normally_open='yes'; expected true or false"),
    ("graph_type", lambda g: g.update(comm_graphs={"line": [[1, 2, 3]]}), r"comm_graphs\.line\[0\]=\[1, 2, 3\]; expected an \[inverter, inverter\] pair"),
    ("preset_key", lambda g: g.update(presets={"p": {"n_v_per_vr": 1.0}}), r"presets\.p: unknown key 'n_v_per_vr' \(did you mean 'n_v_per_var'\?\)"),
    ("preset_loads", lambda g: g.update(presets={"p": {"base_load_p_w": [1.0, 2.0]}}),
     r"presets\.p: base_load_p_w has 2 values, expected 1 or 6 \(one per bus of the grid\)"),
    ("preset_ratings", lambda g: g.update(presets={"p": {"p_ref_w": [1.0, 2.0]}}), r"p_ref_w has 2 values, expected 1 or 3 \(one per inverter\)"),
    ("default_preset", lambda g: g.update(default_preset="nominal"), r"default_preset 'nominal' is not one of the grid's presets \[\]"),
    ("switchable", lambda g: g.update(switchable_lines=["L13"]), r"grid 'small6' has no line 'L13' \(did you mean 'L61'\?\); lines are \['L12'"),
    ("v_base", lambda g: g.update(v_base_v=-400.0), r"v_base_v=-400\.0; expected a positive voltage in V"),
]


@pytest.mark.parametrize("fn, pattern", [pytest.param(f, p, id=i) for i, f, p in BAD_GRIDS])
def test_bad_grid_file_names_the_field(tmp_path, fn, pattern):
    data = _small6()
    fn(data)
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(data))
    with pytest.raises(GridError, match=pattern) as info:
        load_grid(path)
    assert str(path) in str(info.value)


def test_unknown_grid_names_the_choices():
    with pytest.raises(GridError, match=r"unknown grid 'ieee34' \(did you mean 'ieee33'\?\).*'synthetic_feeder_100'"):
        load_grid("ieee34")
    with pytest.raises(GridError, match=r"synthetic grid feeder 2 seed 0: n_inverters=2: expected an integer >= 3"):
        load_grid("synthetic_feeder_2")
    assert isinstance(load_grid("small6"), Grid)


# --------------------------------------------------------------------------- grids built in Python
def _two_bus(**changes):
    fields = dict(name="two", n_buses=2, lines=(Line("a", 1, 2, 1.0),), inverter_buses=(1, 2), load_buses=(2,),
                  comm_graphs={"pair": ((1, 2),)}, default_comm_graph="pair")
    fields.update(changes)
    return Grid(**fields)


def test_a_grid_built_in_python_is_checked_as_a_grid_file_is():
    grid = _two_bus(lines=[Line("a", np.int64(1), 2.0, np.float32(1.0))], inverter_buses=[np.int32(1), 2],
                    comm_graphs={"pair": [[np.int64(2), 1]]})
    # the canonical immutable form: tuples of Python ints and floats
    assert grid.inverter_buses == (1, 2) and type(grid.inverter_buses[0]) is int
    assert type(grid.lines[0].from_bus) is int and grid.lines[0].to_bus == 2 and type(grid.lines[0].l_mh) is float
    assert grid.comm_graphs["pair"] == ((1, 2),) and type(grid.comm_graphs["pair"][0][0]) is int  # low first
    assert grid == grid_from_dict(grid_to_dict(grid))
    bad = [
        (lambda: Line("a", 1.5, 2, 1.0), r"line 'a': from_bus=1\.5; expected an integer bus number"),
        (lambda: Line("a", True, 2, 1.0), r"line 'a': from_bus=True; expected an integer bus number"),
        (lambda: Line("a", 1, "2", 1.0), r"line 'a': to_bus='2'; expected an integer bus number"),
        (lambda: Line("a", 1, 2, "1.0"), r"line 'a': l_mh='1\.0'; expected a finite number"),
        (lambda: Line("a", 1, 2, 1.0, r_ohm=True), r"line 'a': r_ohm=True; expected a finite number"),
        (lambda: Line("a", 1, 2, 1.0, r_ohm=float("nan")), r"line 'a': r_ohm=nan; expected a finite number"),
        (lambda: Line("a", 1, 2, 1.0, normally_open="no"), r"line 'a': normally_open='no'; expected true or false"),
        (lambda: Line(3, 1, 2, 1.0), r"line name=3; expected a non-empty string"),
        (lambda: _two_bus(n_buses="2"), r"grid 'two': n_buses='2'; expected an integer"),
        (lambda: _two_bus(n_buses=2.5), r"grid 'two': n_buses=2\.5; expected an integer"),
        (lambda: _two_bus(inverter_buses=(1, 1.5)), r"grid 'two': inverter_buses\[1\]=1\.5; expected an integer bus number in 1\.\.2"),
        (lambda: _two_bus(inverter_buses=(True, 2)), r"inverter_buses\[0\]=True; expected an integer bus number in 1\.\.2"),
        (lambda: _two_bus(inverter_buses=(1, 3)), r"grid 'two': inverter_buses: bus 3 is outside 1\.\.2"),
        (lambda: _two_bus(load_buses="2"), r"grid 'two': load_buses='2'; expected a list"),
        (lambda: _two_bus(lines=(("a", 1, 2, 1.0),)), r"grid 'two': lines\[0\]=\('a', 1, 2, 1\.0\); expected a Line"),
        (lambda: _two_bus(comm_graphs={"pair": ((1, 2.5),)}), r"comm_graphs\.pair\[0\]\[1\]=2\.5; expected an integer"),
        (lambda: _two_bus(comm_graphs={"pair": ((1, 2, 3),)}), r"comm_graphs\.pair\[0\]=\(1, 2, 3\); expected an \[inverter, inverter\] pair"),
        (lambda: _two_bus(comm_graphs=[(1, 2)]), r"comm_graphs=\[\(1, 2\)\]; expected a mapping of named edge lists"),
        (lambda: _two_bus(f0_hz="60"), r"grid 'two': f0_hz='60'; expected a finite number"),
        (lambda: _two_bus(f0_hz=0.0), r"f0_hz=0\.0; expected a frequency in \[1, 1000\] Hz"),
        (lambda: _two_bus(v_base_v=True), r"grid 'two': v_base_v=True; expected a finite number"),
        (lambda: _two_bus(bus_names=("a", 2)), r"grid 'two': bus_names\[1\]=2; expected a string"),
        (lambda: _two_bus(presets={"p": {"v_ref_v": 1.0}}), r"presets\.p=\{'v_ref_v': 1\.0\}; expected a Preset"),
        (lambda: _two_bus(description=None), r"grid 'two': description=None; expected a string"),
        (lambda: _two_bus(switchable_lines="a"), r"grid 'two': switchable_lines='a'; expected a list"),
    ]
    for make, pattern in bad:
        with pytest.raises(GridError, match=pattern):
            make()


@pytest.mark.parametrize("name", ["/tmp/x", "../ieee14_paper", "..", ".", ".hidden", "a/b", "a\\b", "", "a b", "x" * 101,
                                  "é", "name\x00", "C:", 7, None])
def test_a_grid_name_is_an_identifier_never_a_path(name):
    with pytest.raises(GridError, match=r"grid name[ =].*(is not an identifier; expected 1-100 letters, digits, '_', '-' "
                                        r"or '\.', starting with a letter or digit|expected a string)"):
        _two_bus(name=name)
    data = grid_to_dict(_two_bus())
    data["name"] = name
    with pytest.raises(GridError, match=r"<dict>: (grid )?name"):
        grid_from_dict(data)


def test_grid_names_that_are_identifiers_are_accepted():
    for name in ("a", "ieee14_paper", "synthetic_feeder_100_seed3", "my-grid.v2", "X" * 100, "9bus"):
        assert _two_bus(name=name).name == name
    for name in ("ieee14_paper", "small6", "cigre_lv", "ieee33", "cigre_mv", "synthetic_meshed_20_seed4"):
        assert load_grid(name).name.startswith(name.split("_seed")[0])


# --------------------------------------------------------------------------- shipped grids are immutable
@pytest.mark.parametrize("name", [None, "small6", "cigre_mv", "synthetic_ring_12"])
def test_a_shipped_grid_cannot_be_changed_through_one_env(name):
    import copy
    import dataclasses
    import pickle

    def trajectory():
        env = MicrogridEnv(grid=name, scenario="random_train", max_cycles=60)
        obs, _ = env.reset(seed=0)
        out = [obs]
        for _ in range(60):
            out.append(env.step(np.full(env.core.n_inv, 0.2, np.float32))[0])
        return env, np.array(out)

    env, before = trajectory()
    grid = env.core.grid
    assert grid is load_grid(name)  # shared: the cache hands out one object, so it must not change
    attempts = [
        lambda: grid.comm_graphs.__setitem__("x", ((1, 2),)),
        lambda: grid.comm_graphs.pop(grid.default_comm_graph),
        lambda: setattr(grid.comm_graphs, "_items", {}),
        lambda: grid.presets.clear() if grid.presets else grid.comm_graphs.clear(),
        lambda: setattr(grid, "n_buses", 3),
        lambda: setattr(grid.lines[0], "l_mh", 1e3),
        lambda: grid.lines.__setitem__(0, None),
        lambda: grid.inverter_buses.__setitem__(0, 2),
    ]
    if grid.presets:
        preset = next(iter(grid.presets.values()))
        attempts += [lambda: setattr(preset, "v_ref_v", 1.0), lambda: preset.base_load_p_w.__setitem__(0, 1e9)]
    for attempt in attempts:
        with pytest.raises((TypeError, AttributeError, dataclasses.FrozenInstanceError)):
            attempt()
    # the env's own arrays are its own: changing them leaves the next env alone
    env.core.v_ref[:] = 1.0
    env.core.adjacency[:] = 0.0
    env.core.compiled[0].initial.load_p_w[:] = 1e9
    assert np.array_equal(trajectory()[1], before)
    assert pickle.loads(pickle.dumps(grid)) == grid == copy.deepcopy(grid)


def test_a_preset_keeps_no_reference_to_the_callers_array():
    from mg_envs.grids.presets import Preset

    ratings = np.array([1e4, 2e4])
    loads = [1e3, 2e3, 3e3]
    preset = Preset(name="p", p_ref_w=ratings, base_load_p_w=loads)
    ratings[:] = 0.0
    loads[0] = 0.0
    assert preset.p_ref_w == (1e4, 2e4) and preset.base_load_p_w == (1e3, 2e3, 3e3)


def test_a_line_checks_its_own_ranges_with_the_messages_of_a_grid_file():
    for kwargs, pattern in (({"to_bus": 1}, r"^line a joins bus 1 to itself$"),
                            ({"l_mh": -1.0}, r"^line a has l_mh=-1\.0; expected a positive inductance$"),
                            ({"l_mh": 1e-9}, r"^line a has l_mh=1e-09; expected an inductance in \[1e-06, 1e\+06\] mH"),
                            ({"r_ohm": -0.5}, r"^line a has r_ohm=-0\.5; expected a resistance >= 0$"),
                            ({"r_ohm": 1e7}, r"^line a has r_ohm=10000000\.0; expected a resistance <= 1e\+06 ohm$")):
        with pytest.raises(GridError, match=pattern):
            Line(**{"name": "a", "from_bus": 1, "to_bus": 2, "l_mh": 1.0, **kwargs})
    data = json.loads(SMALL6.read_text())
    data["lines"][1]["l_mh"] = -1.0
    with pytest.raises(GridError, match=r"^fuzzed: lines\[1\]: line L23 has l_mh=-1\.0; expected a positive inductance$"):
        grid_from_dict(data, "fuzzed")


def test_pi_model_two_buses_and_the_line_charging_switch():
    """A line with shunt admittance y_sh: half of it at each end of the bus admittance matrix; with
    ``line_charging=False`` the series branch only; the sparse matrix equals the dense one."""
    from dataclasses import replace

    from mg_envs.grids.network import admittance_matrix_sparse

    ln = Line("L1", 1, 2, l_mh=10.0, r_ohm=1.0, g_shunt_us=4.0, b_shunt_us=300.0)
    grid = Grid(name="two", n_buses=2, lines=(ln,), inverter_buses=(1,), load_buses=(2,),
                comm_graphs={"none": ()}, default_comm_graph="none", f0_hz=50.0)
    y_s = 1 / complex(1.0, 2 * np.pi * 50.0 * 10e-3)
    half = 0.5 * complex(4e-6, 300e-6)
    y = admittance_matrix(grid, np.array([True]), np.zeros(2))
    assert y == pytest.approx(np.array([[y_s + half, -y_s], [-y_s, y_s + half]]), abs=1e-15)
    assert admittance_matrix_sparse(grid, np.array([True]), np.zeros(2)).toarray() == pytest.approx(y, abs=1e-18)
    bare = admittance_matrix(replace(grid, line_charging=False), np.array([True]), np.zeros(2))
    assert bare == pytest.approx(np.array([[y_s, -y_s], [-y_s, y_s]]), abs=1e-15)
    # open at its "to" end, the line hangs from bus 1: y/2 + (y/2) / (1 + z y/2) there, nothing at bus 2
    hanging = replace(grid, lines=(replace(ln, open_at="to"),))
    y_open = admittance_matrix(hanging, np.array([False]), np.zeros(2))
    assert y_open[0, 0] == pytest.approx(half + half / (1 + half / y_s)) and y_open[1, 1] == 0
    assert admittance_matrix(grid, np.array([False]), np.zeros(2)) == pytest.approx(np.zeros((2, 2)))
    # the grid file keeps all of it
    data = grid_to_dict(replace(hanging, line_charging=False))
    assert data["line_charging"] is False and data["lines"][0]["open_at"] == "to"
    assert grid_from_dict(data) == replace(hanging, line_charging=False)


@pytest.mark.parametrize("change, pattern", [
    ({"g_shunt_us": -1.0}, r"line L1 has g_shunt_us=-1\.0; expected a shunt conductance in \[0, 1e\+09\] microsiemens"),
    ({"b_shunt_us": 2e9}, r"line L1 has b_shunt_us=2000000000\.0; expected a shunt susceptance in \[-1e\+09, 1e\+09\]"),
    ({"open_at": "middle"}, r"line 'L1': open_at='middle'; expected one of \['both', 'from', 'to'\]"),
])
def test_bad_shunts_are_named(change, pattern):
    with pytest.raises(GridError, match=pattern):
        Line("L1", 1, 2, l_mh=1.0, **change)


def test_the_shipped_cigre_mv_carries_its_line_charging_and_sparse_equals_dense():
    from mg_envs.grids.sparse_network import sparse_network

    grid = load_grid("cigre_mv")
    assert grid.has_shunts and sum(ln.b_shunt_us for ln in grid.lines) > 0
    preset = get_preset(None, grid)
    p, q = base_loads(grid, preset)
    closed = grid.normally_closed()
    dense = reduce_network(grid, closed, p, q, preset.v_ref_v).y_red
    sparse = sparse_network(grid, closed, p, q, preset.v_ref_v).dense()
    assert np.max(np.abs(sparse - dense)) < 1e-12 * np.max(np.abs(dense))
    from dataclasses import replace
    bare = reduce_network(replace(grid, line_charging=False), closed, p, q, preset.v_ref_v).y_red
    assert np.max(np.abs(bare - dense)) > 1e-6 * np.max(np.abs(dense))

"""The shipped scenarios say what the paper says; the random splits behave as advertised."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mg_envs import microgrid_v0
from mg_envs.sim.core import MicrogridCore
from mg_envs.grids.grid import adjacency_from_edges
from mg_envs.grids.grid_io import load_grid
from mg_envs.grids.network import laplacian
from mg_envs.grids.presets import get_preset
from mg_envs.errors import ScenarioError
from mg_envs.scenarios import Scenario, load_scenario, scenario_from_dict, scenario_path, shipped_scenarios
from mg_envs.scenarios.schedule import apply_event, compile_scenario

GRID = load_grid()
PAPER_SCENARIOS = {"load_step", "line_switch", "comm_change", "identification", "nmpc_compare"}
SPLITS = ("train", "test", "ood")
L1 = np.array([[2, -1, 0, -1, 0], [-1, 2, -1, 0, 0], [0, -1, 3, -1, -1], [-1, 0, -1, 2, 0], [0, 0, -1, 0, 1]])
L2 = np.array([[4, -1, -1, -1, -1], [-1, 1, 0, 0, 0], [-1, 0, 1, 0, 0], [-1, 0, 0, 1, 0], [-1, 0, 0, 0, 1]])


def after_events(compiled, preset):
    """The network configuration after every timed event of a compiled scenario."""
    config = compiled.initial
    for k in sorted(compiled.events_by_step):
        for ev in compiled.events_by_step[k]:
            config = apply_event(config, ev, GRID, preset)
    return config


def connected(adjacency: np.ndarray) -> bool:
    seen, stack = {0}, [0]
    while stack:
        i = stack.pop()
        for j in np.flatnonzero(adjacency[i]):
            if int(j) not in seen:
                seen.add(int(j))
                stack.append(int(j))
    return len(seen) == adjacency.shape[0]


# --------------------------------------------------------------------------- every shipped file
FAULT_SCENARIOS = {f"faults/{n}" for n in ("comm_delay", "link_loss", "measurement_delay", "no_spanning_tree",
                                             "noise", "packet_drop", "trip", "random_train", "random_test")}
STANDARD = {"load_step", "line_switch", "comm_change", "random_train", "random_test", "random_ood"}


def test_the_shipped_set():
    names = set(shipped_scenarios())
    assert PAPER_SCENARIOS | {"random_train", "random_test", "random_ood"} | FAULT_SCENARIOS == names
    assert scenario_path("random") == scenario_path("random_train")


@pytest.mark.parametrize("grid", ["ieee14_paper", "small6", "ieee33", "cigre_lv", "cigre_mv"])
def test_every_shipped_grid_has_the_standard_and_the_fault_scenarios(grid):
    names = set(shipped_scenarios(grid))
    assert STANDARD | FAULT_SCENARIOS <= names
    g = load_grid(grid)
    for name in sorted(STANDARD | FAULT_SCENARIOS):
        sc = load_scenario(name, grid)
        assert sc.name == name and sc.grid in (None, grid)
        if sc.random is None:  # every reference (buses, lines, links, inverters) checked against the grid
            compiled = compile_scenario(sc, g, get_preset(None, g))
            assert compiled.n_steps == 100


def test_the_other_grids_fault_files_are_what_their_generator_writes():
    from mg_envs.scenarios import fault_files

    for grid in fault_files.generated_grids():
        for stem, data in fault_files.fault_scenarios(grid).items():
            assert scenario_path(f"faults/{stem}", grid).read_text() == fault_files.render(data), (grid, stem)
    assert fault_files.main(["--check"]) == 0


def test_a_generated_fault_scenario_picks_its_links_on_the_grids_graph():
    # small6: graph 'line' 1-2, 2-3; the last inverter (3) hears nobody while 2-3 and 1-2 are down
    sc = load_scenario("faults/link_loss", "small6")
    down = [ev for ev in sc.events if ev.kind == "link" and not ev.closed]
    assert [tuple(map(tuple, ev.edges)) for ev in down] == [((1, 2), (2, 3))]
    split = load_scenario("faults/no_spanning_tree", "cigre_mv")
    g = load_grid("cigre_mv")
    kept = {tuple(e) for e in split.events[-1].edges}
    graph = {tuple(sorted(e)) for e in g.comm_graphs[g.default_comm_graph]}
    assert kept == {e for e in graph if g.n_inverters not in e} and kept < graph
    # the paper grid's own files are the reference: inverter 2 trips at 3 s and reconnects at 7 s everywhere
    for grid in ("ieee14_paper", "ieee33", "small6"):
        trip = [(ev.t_s, ev.kind, ev.inverters) for ev in load_scenario("faults/trip", grid).events if ev.inverters]
        assert trip == [(3.0, "trip", (2,)), (7.0, "reconnect", (2,))]


def test_small6_load_step_is_the_one_generated_for_a_grid_without_scenarios():
    from dataclasses import replace

    from baselines.reports.grids import generated_load_step

    g = load_grid("small6")
    shipped = load_scenario("load_step", g)
    generated = scenario_from_dict(generated_load_step(g))
    assert replace(shipped, description="", grid=None) == replace(generated, description="")


def test_names_are_never_paths(tmp_path):
    # a grid whose name is a folder holding a load_step.json: the short name still finds the shipped file
    evil = tmp_path / "evil"
    evil.mkdir()
    data = json.loads(scenario_path("random_train").read_text())
    data["name"] = "load_step"
    data["duration_s"] = 1.0
    (evil / "load_step.json").write_text(json.dumps(data))
    (evil / "random_train.json").write_text(json.dumps({**data, "name": "random_train"}))
    grid = load_grid()
    from dataclasses import replace
    from types import SimpleNamespace

    from mg_envs.errors import GridError

    # a Grid refuses such a name outright ...
    with pytest.raises(GridError, match="is not an identifier.*a grid's name is never a path"):
        replace(grid, name=str(evil))
    # ... and the scenario lookup never turns a name into a path either (an object with that name)
    impostor = SimpleNamespace(name=str(evil))
    assert load_scenario("random_train", impostor).duration_s == 10.0
    assert scenario_path("random_train", impostor) == scenario_path("random_train")
    with pytest.raises(ScenarioError, match="written for grid 'ieee14_paper'; grid '.*evil' has no scenario"):
        load_scenario("load_step", impostor)
    with pytest.raises(ScenarioError, match="written for grid 'ieee14_paper'"):
        load_scenario("load_step", str(evil))
    # "<folder>/<name>" is no lookup either
    with pytest.raises(ScenarioError, match="unknown scenario"):
        scenario_path(f"{evil}/load_step")
    # names the file system refuses are named errors, not OSError
    with pytest.raises(ScenarioError, match=r"unknown scenario 'x{77}\.\.\.'"):
        load_scenario("x" * 300)
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("x" * 300, impostor)
    with pytest.raises(ScenarioError, match="File name too long; expected a readable JSON file"):
        load_scenario("x" * 300 + ".json")
    with pytest.raises(ScenarioError, match="scenario name 5; expected a string"):
        scenario_path(5)


def test_a_shipped_name_wins_over_a_file_of_that_name_in_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "load_step").write_text("not json")
    assert load_scenario("load_step").name == "load_step"
    data = json.loads(scenario_path("load_step").read_text())
    (tmp_path / "mine").write_text(json.dumps({**data, "name": "mine"}))
    assert load_scenario("mine").name == "mine"  # a file that is no shipped name is read


def test_unknown_scenarios_list_every_scenario_of_the_grid_faults_included():
    with pytest.raises(ScenarioError, match=r"unknown scenario 'faults/trap'.*did you mean 'faults/trip'.*"
                                            r"'faults/comm_delay'.*'faults/trip'.*'load_step'"):
        load_scenario("faults/trap")
    with pytest.raises(ScenarioError, match=r"scenarios are \[.*'faults/link_loss'.*'load_step'.*\] \(on grid 'ieee33'\)"):
        load_scenario("no_such", "ieee33")
    # a synthetic grid runs the generic scenarios only, and the error lists them
    with pytest.raises(ScenarioError, match=r"written for grid 'ieee14_paper'.*'faults/random_test'"):
        load_scenario("faults/trip", "synthetic_feeder_12")


@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("name", sorted(shipped_scenarios()))
def test_every_shipped_scenario_loads_compiles_and_runs(name, preset):
    sc = load_scenario(name)
    assert isinstance(sc, Scenario) and sc.name == name
    assert load_scenario(sc) is sc
    # the file and the same structure as a Python dict give the same object
    assert scenario_from_dict(json.loads(scenario_path(name).read_text())) == sc
    p = get_preset(preset)
    if sc.random is None:
        compiled = compile_scenario(sc, GRID, p)
        assert compiled.n_steps == round(sc.duration_s / sc.control_period_s)
    core = MicrogridCore(1, scenario=name, preset=preset)
    core.reset_row(0, seed=0)
    for _ in range(3):
        core.step(np.zeros((1, 5)))
    assert np.all(np.isfinite(core.v)) and core.failure[0] is None


# --------------------------------------------------------------------------- the paper's three
@pytest.mark.parametrize("preset, step_p, step_q, base_p, base_q", [
    ("paper", 1000.0, 1000.0, 1000.0, 0.0),
    ("stressed", 3000.0, 1500.0, 3000.0, 1500.0),
])
def test_load_step_is_the_papers_section_4_3(preset, step_p, step_q, base_p, base_q):
    p = get_preset(preset)
    compiled = compile_scenario(load_scenario("load_step"), GRID, p)
    off = [3, 5, 6, 9, 14]
    base = [2, 4, 10, 11, 12, 13]
    init = compiled.initial
    for bus in off:
        assert (init.load_p_w[bus - 1], init.load_q_var[bus - 1]) == (0.0, 0.0)
    for bus in base:
        assert (init.load_p_w[bus - 1], init.load_q_var[bus - 1]) == (base_p, base_q)
    assert sorted(np.flatnonzero(init.load_p_w) + 1) == base  # nothing at buses 1, 7, 8
    assert list(compiled.events_by_step) == [50]  # t = 5 s at T_s = 0.1 s
    final = after_events(compiled, p)
    for bus in off:
        assert (final.load_p_w[bus - 1], final.load_q_var[bus - 1]) == (step_p, step_q)
    for bus in base:
        assert (final.load_p_w[bus - 1], final.load_q_var[bus - 1]) == (base_p, base_q)
    assert init.line_closed.all() and final.line_closed.all()
    assert np.array_equal(laplacian(init.adjacency), L1)


def test_line_switch_is_the_papers_section_4_4():
    p = get_preset("paper")
    compiled = compile_scenario(load_scenario("line_switch"), GRID, p)
    init = compiled.initial
    names = [ln.name for ln in GRID.lines]
    assert [names[k] for k in np.flatnonzero(~init.line_closed)] == ["B4", "B17"]
    assert (GRID.lines[names.index("B4")].from_bus, GRID.lines[names.index("B4")].to_bus) == (2, 4)
    assert (GRID.lines[names.index("B17")].from_bus, GRID.lines[names.index("B17")].to_bus) == (9, 14)
    assert compiled.initial_labels == ("lines ['B4', 'B17'] opened",)
    assert list(compiled.events_by_step) == [50]
    assert after_events(compiled, p).line_closed.all()
    for bus in GRID.load_buses:  # base load everywhere
        assert init.load_p_w[bus - 1] == p.base_load_p_w


def test_comm_change_is_the_papers_section_4_5():
    p = get_preset("paper")
    compiled = compile_scenario(load_scenario("comm_change"), GRID, p)
    assert np.array_equal(laplacian(compiled.initial.adjacency), L1)
    assert list(compiled.events_by_step) == [50]
    final = after_events(compiled, p)
    assert np.array_equal(laplacian(final.adjacency), L2)
    assert final.comm_graph == "L2"
    assert compiled.initial.line_closed.all()
    assert np.array_equal(compiled.initial.load_p_w, final.load_p_w)  # only the graph changes


def test_identification_and_nmpc_compare_settings():
    ident = load_scenario("identification")
    assert ident.control_period_s == 0.001 and ident.duration_s == 10.0
    assert ident.initial_voltage == "uniform" and ident.initial_voltage_frac == (0.0, 1.0)
    assert ident.excitation.hold_s == 1.7
    assert (ident.excitation.low_v, ident.excitation.high_v) == (-1.0, 1.0)
    assert ident.failure_band_frac is None
    nmpc = load_scenario("nmpc_compare")
    assert nmpc.control_period_s == 0.01
    c = nmpc.controller
    assert c["horizon"] == 10 and c["q_weight"] == c["r_weight"] == 1.0
    assert (c["v_min_v"], c["v_max_v"]) == (170.0, 171.0)
    assert get_preset("paper").v_ref_v < c["v_min_v"]  # the box lies above V_ref (the paper's setting)


# --------------------------------------------------------------------------- random splits
@pytest.fixture(scope="module")
def draws():
    """{split: [compiled scenario for seeds 0..39]} drawn through the env's reset path."""
    out = {}
    for split in SPLITS:
        core = MicrogridCore(1, scenario=f"random_{split}")
        out[split] = []
        for seed in range(40):
            core.reset_row(0, seed=seed)
            out[split].append(core.compiled[0])
    return out


def test_the_same_seed_gives_the_same_scenario_within_a_split(draws):
    for split in SPLITS:
        core = MicrogridCore(1, scenario=f"random_{split}", preset="stressed")
        for seed in (0, 7, 39):
            core.reset_row(0, seed=seed)
            assert core.compiled[0].scenario == draws[split][seed].scenario
    scs = [c.scenario for c in draws["train"]]
    assert len({(s.bus_loads, s.events) for s in scs}) == len(scs)  # and different seeds differ


def test_splits_differ_for_the_same_seed(draws):
    for seed in range(40):
        contents = {split: (draws[split][seed].scenario.bus_loads, draws[split][seed].scenario.events)
                    for split in SPLITS}
        assert contents["train"] != contents["test"]
        assert contents["train"] != contents["ood"]
        assert contents["test"] != contents["ood"]


def test_every_drawn_communication_graph_is_connected(draws):
    n_custom = 0
    for split in SPLITS:
        for compiled in draws[split]:
            assert connected(compiled.initial.adjacency)
            for evs in compiled.events_by_step.values():
                for ev in evs:
                    if ev.kind == "comm":
                        n_custom += 1
                        assert connected(adjacency_from_edges(5, ev.edges))
    assert n_custom > 10  # the draws really contain random graphs


def test_random_events_lie_on_the_control_grid_inside_the_window(draws):
    for split in SPLITS:
        spec = load_scenario(f"random_{split}").random
        for compiled in draws[split]:
            steps = list(compiled.events_by_step)
            assert all(isinstance(k, int) and k > 0 for k in steps)
            times = [k * 0.1 for k in steps]
            assert all(spec.event_time_s[0] - 1e-9 <= t <= spec.event_time_s[1] + 1e-9 for t in times)
            assert sum(len(v) for v in compiled.events_by_step.values()) <= spec.n_events[1]


def test_ood_loads_are_heavier_than_train(draws):
    mean = {s: np.mean([c.initial.load_p_w.sum() for c in draws[s]]) for s in SPLITS}
    assert mean["ood"] > 1.3 * mean["train"]
    assert mean["ood"] > 1.3 * mean["test"]
    assert 0.7 < mean["test"] / mean["train"] < 1.4  # train and test share the distribution
    n_load_buses = len(GRID.load_buses)
    assert mean["train"] < 1.1 * n_load_buses * 1000.0  # about 0.8 x base on average


# --------------------------------------------------------------------------- a user's copy
def test_an_edited_copy_of_a_shipped_file_works(tmp_path):
    data = json.loads(scenario_path("load_step").read_text())
    data["name"] = "my_load_step"
    data["duration_s"] = 4.0
    data["events"][0]["t_s"] = 2.0
    data["events"][0]["level"] = {"p_w": 2000.0, "q_var": 500.0}
    path = tmp_path / "my_load_step.json"
    path.write_text(json.dumps(data))
    env = microgrid_v0.parallel_env(scenario=str(path))
    env.reset(seed=0)
    assert env.max_cycles == 40
    fired = []
    for k in range(40):
        _, _, _, trunc, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
        if infos["inverter_1"]["event_fired"]:
            fired.append((k + 1, env.last_events()))
    assert fired == [(21, ["load {'p_w': 2000.0, 'q_var': 500.0} at buses [3, 5, 6, 9, 14]"])]
    assert all(trunc.values())
    cfg = env.core.config[0]
    assert (cfg.load_p_w[13], cfg.load_q_var[13]) == (2000.0, 500.0)
    assert load_scenario(path).name == "my_load_step"


def test_a_load_event_may_sit_at_any_bus_even_an_inverter_bus():
    """A load may change at any bus. Bus 8 holds inverter 5 and no load on the paper grid; a
    load switched on there is drawn by the network: the inverters' total P rises by about its
    rating (lossless lines, voltages near V_ref)."""
    from mg_envs.sim.core import MicrogridCore

    sc = {"name": "bus8", "duration_s": 20.0, "initial": {"loads": {"default": "base"}},
          "events": [{"t_s": 10.0, "kind": "load", "buses": [8], "level": {"p_w": 2000.0, "q_var": 0.0}}]}
    core = MicrogridCore(1, scenario=sc, preset="paper")
    core.reset_row(0, 0)
    zero = np.zeros((1, core.n_inv))
    for _ in range(100):
        core.step(zero)
    before = core.p[0].sum()
    for _ in range(100):
        core.step(zero)
    assert core.p[0].sum() - before == pytest.approx(2000.0, rel=0.02)

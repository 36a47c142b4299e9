"""Every misuse is a clear error: what, where, expected, got (messages pinned with match=)."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded

import mg_envs  # noqa: F401 - registers the env ids
from mg_envs import microgrid_v0
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ActionError, GridError, PresetError, ScenarioError
from mg_envs.grids.grid_io import load_grid
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.scenarios import load_scenario, scenario_path
from mg_envs.envs.vector_env import MicrogridVectorEnv

ENV_ID = "mg_envs/Microgrid-v0"
AGENTS = [f"inverter_{k}" for k in range(1, 6)]
SMALL6 = Path(mg_envs.__file__).parent / "data" / "grids" / "small6.json"


def zeros():
    return {a: np.zeros(1, np.float32) for a in AGENTS}


@pytest.fixture
def par():
    env = microgrid_v0.parallel_env()
    env.reset(seed=0)
    return env


# --------------------------------------------------------------------------- actions
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_names_the_agent(par, bad):
    acts = zeros()
    acts["inverter_3"] = np.array([bad], np.float32)
    with pytest.raises(ActionError, match=r"action for agent 'inverter_3' is .*(nan|inf).*expected a finite number in \[-1, 1\]"):
        par.step(acts)


def test_a_rejected_action_leaves_the_state_untouched(par):
    acts = zeros()
    acts["inverter_2"] = np.array([np.nan], np.float32)
    with pytest.raises(ActionError, match=r"agent 'inverter_2' is nan"):
        par.step(acts)
    obs, *_ = par.step(zeros())
    fresh = microgrid_v0.parallel_env()
    fresh.reset(seed=0)
    ref, *_ = fresh.step(zeros())
    assert all(np.array_equal(obs[a], ref[a]) for a in AGENTS)


def test_gym_and_vector_non_finite_actions_name_the_agent():
    env = MicrogridEnv()
    env.reset(seed=0)
    with pytest.raises(ActionError, match=r"agent 'inverter_4' is .*nan"):
        env.step(np.array([0, 0, 0, np.nan, 0], np.float32))
    vec = MicrogridVectorEnv(3)
    vec.reset(seed=0)
    a = np.zeros((3, 5))
    a[2, 0] = np.inf
    with pytest.raises(ActionError, match=r"action for row 2, agent 'inverter_1' is .*inf"):
        vec.step(a)


def test_wrong_action_shapes():
    env = microgrid_v0.parallel_env()
    env.reset(seed=0)
    acts = zeros()
    acts["inverter_2"] = np.zeros(2, np.float32)
    with pytest.raises(ActionError, match=re.escape("action for agent 'inverter_2' has shape (2,); expected shape (1,)")):
        env.step(acts)
    with pytest.raises(ActionError, match=r"expected a dict \{agent: action\}.*got ndarray"):
        env.step(np.zeros(5))
    genv = MicrogridEnv()
    genv.reset(seed=0)
    with pytest.raises(ActionError, match=re.escape("expected an action of shape (5,) (one per inverter) but found (4,)")):
        genv.step(np.zeros(4, np.float32))
    vec = MicrogridVectorEnv(3)
    vec.reset(seed=0)
    with pytest.raises(ActionError, match=re.escape("expected actions of shape (3, 5) (num_envs, n_inverters) but found (3, 4)")):
        vec.step(np.zeros((3, 4)))


def test_missing_and_unknown_agents(par):
    acts = zeros()
    del acts["inverter_4"]
    with pytest.raises(ActionError, match=r"missing action for agent 'inverter_4'; expected one action for each of"):
        par.step(acts)
    acts = zeros()
    acts["invertr_2"] = np.zeros(1, np.float32)
    with pytest.raises(ActionError, match=r"unknown agent 'invertr_2' \(did you mean 'inverter_2'\?\); agents are \['inverter_1'"):
        par.step(acts)


def test_out_of_range_actions_are_clipped_and_counted():
    env = microgrid_v0.parallel_env()
    env.reset(seed=0)
    ref = microgrid_v0.parallel_env()
    ref.reset(seed=0)
    u_max = 0.1 * env.core.v_ref[0]
    acts = zeros()
    acts["inverter_1"] = np.array([3.0], np.float32)
    obs, _, _, _, infos = env.step(acts)
    acts1 = zeros()
    acts1["inverter_1"] = np.array([1.0], np.float32)
    ref_obs, *_ = ref.step(acts1)
    assert all(np.array_equal(obs[a], ref_obs[a]) for a in AGENTS)  # clipped to exactly +1
    assert infos["inverter_1"]["clipped"] is True and infos["inverter_1"]["clip_count"] == 1
    assert infos["inverter_1"]["u"] == pytest.approx(u_max)
    assert infos["inverter_2"]["clipped"] is False and infos["inverter_2"]["clip_count"] == 0
    acts["inverter_1"] = np.array([-1.5], np.float32)
    _, _, _, _, infos = env.step(acts)
    assert infos["inverter_1"]["clip_count"] == 2 and infos["inverter_1"]["u"] == pytest.approx(-u_max)
    _, _, _, _, infos = env.step(zeros())
    assert infos["inverter_1"]["clipped"] is False and infos["inverter_1"]["clip_count"] == 2
    genv = MicrogridEnv()
    genv.reset(seed=0)
    _, _, _, _, info = genv.step(np.array([0, 2, 0, 0, -2], np.float32))
    assert info["clip_count"].tolist() == [0, 1, 0, 0, 1]
    vec = MicrogridVectorEnv(2)
    vec.reset(seed=0)
    _, _, _, _, info = vec.step(np.array([[1.01, 0, 0, 0, 0], [0] * 5]))
    assert info["clip_count"].tolist() == [[1, 0, 0, 0, 0], [0] * 5]


# --------------------------------------------------------------------------- API order
def test_step_before_reset():
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before step\(\)"):
        microgrid_v0.parallel_env().step(zeros())
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before step\(\)"):
        MicrogridEnv().step(np.zeros(5, np.float32))
    with pytest.raises(ResetNeeded, match=r"\(vector\): call reset\(\) before step\(\)"):
        MicrogridVectorEnv(2).step(np.zeros((2, 5)))


def test_step_after_the_episode_ended():
    env = microgrid_v0.parallel_env(max_cycles=2)
    env.reset(seed=0)
    env.step(zeros())
    _, _, _, trunc, _ = env.step(zeros())
    assert all(trunc.values()) and env.agents == []
    with pytest.raises(ResetNeeded, match="the episode has ended or not started"):
        env.step(zeros())
    genv = MicrogridEnv(max_cycles=1)
    genv.reset(seed=0)
    assert genv.step(np.zeros(5, np.float32))[3] is True
    with pytest.raises(ResetNeeded, match="the episode has ended or not started"):
        genv.step(np.zeros(5, np.float32))
    genv.reset(seed=0)  # and a reset makes it usable again
    genv.step(np.zeros(5, np.float32))


# --------------------------------------------------------------------------- constructor
SCENARO = r"unknown keyword 'scenaro' \(did you mean 'scenario'\?\); accepted keywords are \["


@pytest.mark.parametrize("factory", [
    microgrid_v0.parallel_env, microgrid_v0.env, MicrogridEnv,
    lambda **kw: MicrogridVectorEnv(2, **kw),
    lambda **kw: gym.make(ENV_ID, **kw),
    lambda **kw: gym.make_vec(ENV_ID, num_envs=2, **kw),
], ids=["parallel", "aec", "gym", "vector", "gym.make", "gym.make_vec"])
def test_misspelled_keyword_is_an_error_with_did_you_mean(factory):
    with pytest.raises(TypeError, match=SCENARO):
        factory(scenaro="load_step")


def test_unknown_preset_physics_scenario_names():
    with pytest.raises(PresetError, match=r"unknown preset 'papr' \(did you mean 'paper'\?\); expected one of \['paper', 'stressed'\]"):
        microgrid_v0.parallel_env(preset="papr")
    with pytest.raises(ValueError, match=r"physics='phasr' \(did you mean 'phasor'\?\); expected one of \('phasor', 'paper'\)"):
        microgrid_v0.parallel_env(physics="phasr")
    with pytest.raises(ScenarioError, match=r"unknown scenario 'load_stp' \(did you mean 'load_step'\?\); shipped scenarios are"):
        microgrid_v0.parallel_env(scenario="load_stp")
    with pytest.raises(GridError, match=r"unknown grid 'small7' \(did you mean 'small6'\?\)"):
        microgrid_v0.parallel_env(grid="small7")


def test_other_bad_keyword_values():
    with pytest.raises(ValueError, match=r"max_cycles=0: expected an integer >= 1"):
        microgrid_v0.parallel_env(max_cycles=0)
    with pytest.raises(ValueError, match=r"reward_weights: unknown key 'input_trm' \(did you mean 'input_term'\?\)"):
        MicrogridCore(1, reward_weights={"input_trm": "u"})
    with pytest.raises(PresetError, match=r"preset 'paper' override: unknown key 'n_v_per_vr' \(did you mean 'n_v_per_var'\?\)"):
        MicrogridCore(1, preset={"base": "paper", "n_v_per_vr": 1e-3})
    with pytest.raises(ValueError, match=r"max_substep_s=-0.001: expected .*a positive number of seconds"):
        MicrogridCore(1, max_substep_s=-0.001)
    vec = MicrogridVectorEnv(3)
    with pytest.raises(ValueError, match="expected 3 seeds .one per row. but found 2"):
        vec.reset(seed=[1, 2])


# --------------------------------------------------------------------------- scenario files
def _load_step():
    return json.loads(scenario_path("load_step").read_text())


def _write(tmp_path, data, name="bad.json", raw=None):
    path = tmp_path / name
    path.write_text(raw if raw is not None else json.dumps(data))
    return path


def _edit(fn):
    data = _load_step()
    fn(data)
    return data


SCENARIO_FILE_ERRORS = [
    ("unknown_top_key", lambda d: d.update(duraton_s=3.0),
     r"unknown key 'duraton_s' \(did you mean 'duration_s'\?\)"),
    ("off_grid_event", lambda d: d["events"][0].update(t_s=5.05),
     r"events\[0\]\.t_s=5\.05 is not on the control grid .*control_period_s=0\.1.*move it to 5"),
    ("kind_typo", lambda d: d["events"][0].update(kind="lod"),
     r"events\[0\]\.kind='lod' \(did you mean 'load'\?\); expected one of \('load', 'line', 'comm'\)"),
    ("level_typo", lambda d: d["events"][0].update(level="stp"),
     r"events\[0\]\.level='stp' \(did you mean 'step'\?\)"),
    ("negative_duration", lambda d: d.update(duration_s=-1),
     r"duration_s=-1\.0; expected a positive number of seconds"),
    ("zero_duration", lambda d: d.update(duration_s=0),
     r"duration_s=0\.0; expected a positive number of seconds"),
    ("missing_name", lambda d: d.pop("name"), r"missing required field 'name'"),
    ("format_version", lambda d: d.update(format_version=2), r"format_version=2; expected 1"),
    ("event_after_end", lambda d: d["events"][0].update(t_s=12.0),
     r"events\[0\]\.t_s=12\.0; expected 0 <= t_s < duration_s=10\.0"),
    ("unknown_initial_key", lambda d: d["initial"].update(open_line=["B4"]),
     r"initial: unknown key 'open_line' \(did you mean 'open_lines'\?\)"),
]


@pytest.mark.parametrize("fn, pattern", [pytest.param(f, p, id=i) for i, f, p in SCENARIO_FILE_ERRORS])
def test_invalid_scenario_file(tmp_path, fn, pattern):
    path = _write(tmp_path, _edit(fn))
    with pytest.raises(ScenarioError, match=pattern) as info:
        load_scenario(path)
    assert str(path) in str(info.value)  # the message says which file
    with pytest.raises(ScenarioError, match=pattern):
        microgrid_v0.parallel_env(scenario=str(path))


def test_scenario_file_that_is_not_json(tmp_path):
    path = _write(tmp_path, None, raw='{"name": "x", ')
    with pytest.raises(ScenarioError, match=rf"scenario file {re.escape(str(path))} is not valid JSON: .*line 1 column"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match=r"scenario file .*missing\.json does not exist"):
        load_scenario(tmp_path / "missing.json")


GRID_REF_ERRORS = [
    ("unknown_line", lambda d: d["events"].__setitem__(0, {"t_s": 5.0, "kind": "line", "lines": ["B44"], "status": "open"}),
     r"events\[0\]\.lines: grid 'ieee14_paper' has no line 'B44' \(did you mean 'B4'\?\)"),
    ("unknown_open_line", lambda d: d["initial"].update(open_lines=["B4x"]),
     r"initial\.open_lines: grid 'ieee14_paper' has no line 'B4x' \(did you mean 'B4'\?\)"),
    ("bus_outside_the_grid", lambda d: d["events"][0].update(buses=[3, 15]),
     r"events\[0\]\.buses names bus 15; the grid's buses are 1\.\.14"),
    ("initial_bus_outside_the_grid", lambda d: d["initial"]["loads"]["buses"].update({"0": "off"}),
     r"initial\.loads\.buses names bus 0; the grid's buses are 1\.\.14"),
    ("unknown_graph", lambda d: d["initial"].update(comm_graph="L3"),
     r"initial\.comm_graph: grid 'ieee14_paper' has no communication graph 'L3' \(did you mean 'L[12]'\?\)"),
]


@pytest.mark.parametrize("fn, pattern", [pytest.param(f, p, id=i) for i, f, p in GRID_REF_ERRORS])
def test_scenario_referring_to_what_the_grid_lacks(tmp_path, fn, pattern):
    path = _write(tmp_path, _edit(fn))
    with pytest.raises(ScenarioError, match=pattern):
        microgrid_v0.parallel_env(scenario=str(path))
    with pytest.raises(ScenarioError, match=pattern):
        MicrogridEnv(scenario=str(path))


# --------------------------------------------------------------------------- grid files
GRID_ERRORS = [
    ("line_to_itself", lambda g: g["lines"][0].update(to_bus=1), r"line L12 joins bus 1 to itself"),
    ("unknown_default_graph", lambda g: g.update(default_comm_graph="rng"),
     r"default_comm_graph 'rng' is not one of \['line', 'ring'\] \(did you mean 'ring'\?\)"),
    ("inverter_bus_outside", lambda g: g.update(inverter_buses=[1, 3, 7]), r"bus 7 is outside 1\.\.6"),
    ("line_bus_outside", lambda g: g["lines"][2].update(to_bus=9), r"line L34 joins buses 3-9, expected buses in 1\.\.6"),
    ("negative_inductance", lambda g: g["lines"][0].update(l_mh=-1.0), r"line L12 has l_mh=-1\.0; expected a positive inductance"),
    ("unknown_key", lambda g: g.update(n_bus=6), r"unknown key 'n_bus' \(did you mean 'n_buses'\?\)"),
    ("bad_comm_edge", lambda g: g["comm_graphs"].update(ring=[[1, 4]]),
     r"communication graph 'ring' has edge \(1, 4\); expected two different inverters in 1\.\.3"),
]


@pytest.mark.parametrize("fn, pattern", [pytest.param(f, p, id=i) for i, f, p in GRID_ERRORS])
def test_invalid_grid_file(tmp_path, fn, pattern):
    data = json.loads(SMALL6.read_text())
    fn(data)
    path = _write(tmp_path, data, name="grid.json")
    with pytest.raises(GridError, match=pattern):
        load_grid(path)
    with pytest.raises(GridError, match=pattern):
        microgrid_v0.parallel_env(grid=str(path))


def test_grid_file_that_is_not_json(tmp_path):
    path = _write(tmp_path, None, name="grid.json", raw="{")
    with pytest.raises(GridError, match=rf"grid file {re.escape(str(path))} is not valid JSON"):
        load_grid(path)


def test_a_valid_edited_grid_copy_loads(tmp_path):
    data = json.loads(SMALL6.read_text())
    data["lines"][0]["l_mh"] = 0.9
    grid = load_grid(_write(tmp_path, copy.deepcopy(data), name="grid.json"))
    assert grid.lines[0].l_mh == 0.9 and grid.n_inverters == 3


# --------------------------------------------------------------------------- regressions: hangs
def test_a_configuration_needing_unbounded_substeps_is_refused_naming_the_parameter():
    with pytest.raises(PresetError, match=r"preset 'stressed': tau_s=1e-09; expected a number in \[1e-06, 1000\] s"):
        MicrogridCore(1, preset={"base": "stressed", "tau_s": 1e-9})
    # inside the preset's range but still too stiff for a bounded step: refused before any step
    with pytest.raises(ValueError, match=r"too stiff to simulate: their fastest mode is .* 1/s, which needs .* RK4 "
                                         r"substeps .*at most 10000.*tau_s"):
        MicrogridCore(1, preset={"base": "stressed", "tau_s": 2e-6})
    with pytest.raises(ValueError, match=r"max_substep_s=1e-09: 1e\+08 RK4 substeps per control step of 0\.1 s; "
                                         r"expected at most 10000 \(max_substep_s >= 1e-05 s\)"):
        MicrogridCore(1, max_substep_s=1e-9)


def test_a_grid_with_vanishing_line_inductance_is_refused(tmp_path):
    data = json.loads(SMALL6.read_text())
    data["lines"][0]["l_mh"] = 1e-9
    with pytest.raises(GridError, match=r"line L12 has l_mh=1e-09; expected an inductance in \[1e-06, 1e\+06\] mH"):
        load_grid(_write(tmp_path, data, name="grid.json"))
    data["lines"][0]["l_mh"] = 1.0
    data["n_buses"] = 10**6  # would allocate terabytes
    with pytest.raises(GridError, match=r"n_buses=1000000 but bus 7 \(999994 buses in all\) has no line and no inverter"):
        load_grid(_write(tmp_path, data, name="grid.json"))
    with pytest.raises(GridError, match=r"asks for 999999999 inverters; synthetic grids by name have at most 5000"):
        load_grid("synthetic_ring_999999999")
    for name in ("synthetic_feeder_5001", "synthetic_meshed_10000_seed2", "synthetic-ring-100000"):
        with pytest.raises(GridError, match=rf"grid '{name}' asks for \d+ inverters; synthetic grids by name have at "
                                            r"most 5000 \(beyond it the env's dense communication-graph matrices"):
            load_grid(name)


# --------------------------------------------------------------------------- regressions: nonsense accepted
@pytest.mark.parametrize("kwargs, pattern", [
    (dict(u_max_frac=True), r"u_max_frac=True; expected a finite number in \(0, 1\] x V_ref"),
    (dict(u_max_frac=1.5), r"u_max_frac=1\.5; expected a number in \(0, 1\] x V_ref"),
    (dict(max_substep_s=True), r"max_substep_s=True: expected 'auto' or a positive number of seconds"),
    (dict(n_envs=True), r"n_envs=True: expected an integer >= 1"),
    (dict(preset={"base": "paper", "base_load_p_w": -1000.0}),
     r"preset 'paper': base_load_p_w=-1000\.0; expected a number in \[0, 1e\+12\] W"),
    (dict(preset={"base": "paper", "step_load_p_w": [1.0, -1.0]}), r"step_load_p_w\[1\]=-1\.0"),
    (dict(preset={"base": "paper", "tau_s": "0.1"}), r"tau_s='0\.1'; expected a finite number"),
    (dict(preset={"base": "paper", "n_v_per_var": True}), r"n_v_per_var=True; expected a finite number"),
    (dict(preset=["paper"]), r"preset=\['paper'\]; expected a preset name, a dict of overrides or a Preset"),
    (dict(reward_weights={"q": "1"}), r"reward_weights\.q='1'; expected a finite number in \[0, 1e\+12\]"),
    (dict(reward_weights={"r": [1, 2]}), r"reward_weights\.r=\[1, 2\]; expected a finite number"),
    (dict(scenario=5), r"scenario=5; expected a shipped scenario name, a path to a JSON file"),
    (dict(grid=3.5), r"grid=3\.5; expected a shipped or synthetic grid name"),
    (dict(network=np.array(["dense"])), r"network=array\(\['dense'\].*; expected a string"),
    (dict(physics=["phasor"]), r"physics=\['phasor'\]; expected a string"),
])
def test_nonsense_keywords_are_refused(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        MicrogridCore(**{"n_envs": 1, **kwargs})


SCENARIO_REGRESSIONS = [
    ("negative_random_load_scale", "random_train", lambda d: d["random"].update(load_scale=[-1.0, -0.5]),
     r"random\.load_scale\[0\]=-1\.0; expected a number in \[0, 1e\+06\]"),
    ("negative_step_scale", "random_train", lambda d: d["random"].update(step_scale=[-2.0, 1.0]),
     r"random\.step_scale\[0\]=-2\.0"),
    ("initial_number", "load_step", lambda d: d.update(initial=5), r"initial=5; expected an object like"),
    ("events_object", "load_step", lambda d: d.update(events={"t_s": 5.0}), r"events=\{'t_s': 5\.0\}; expected a list"),
    ("buses_list", "load_step", lambda d: d["initial"]["loads"].update(buses=[3, 5]),
     r"initial\.loads\.buses=\[3, 5\]; expected an object like"),
    ("comm_graph_list", "load_step", lambda d: d["initial"].update(comm_graph=["L1"]),
     r"initial\.comm_graph=\['L1'\]; expected a string"),
    ("open_lines_string", "load_step", lambda d: d["initial"].update(open_lines="B4"),
     r"initial\.open_lines='B4'; expected a list like \['B4'\]"),
    ("voltage_list", "load_step", lambda d: d["initial"].update(voltage=["flat"]), r"initial\.voltage=\['flat'\]"),
    ("event_kinds_list", "random_train", lambda d: d["random"].update(event_kinds=["load"]),
     r"random\.event_kinds=\['load'\]; expected an object"),
    ("random_string", "random_train", lambda d: d.update(random="yes"), r"random='yes'; expected an object"),
    ("salt_negative", "random_train", lambda d: d["random"].update(salt=-1), r"random\.salt=-1; expected an integer"),
    ("salt_fraction", "random_train", lambda d: d["random"].update(salt=0.5), r"random\.salt=0\.5; expected an integer"),
    ("n_events_huge", "random_train", lambda d: d["random"].update(n_events=[0, 1e30]),
     r"random\.n_events\[1\]=1e\+30; expected an integer in \[0, 10000\]"),
    ("event_time_huge", "random_train", lambda d: d["random"].update(event_time_s=[0.0, 1e308]),
     r"random\.event_time_s\[1\]=1e\+308; expected a number in \[0, 10\]"),
    ("duration_huge", "load_step", lambda d: d.update(duration_s=1e308),
     r"duration_s=1e\+308 is inf control periods of 0\.1 s; expected at most 1000000000 control steps"),
    ("period_denormal", "load_step", lambda d: d.update(control_period_s=5e-324), r"expected at most 1000000000 control steps"),
    ("integer_too_big_for_a_float", "load_step", lambda d: d["events"][0].update(t_s=10**400),
     r"events\[0\]\.t_s=1000000.*; expected a finite number"),
    ("bus_bool", "load_step", lambda d: d["events"][0].update(buses=[True]), r"events\[0\]\.buses\[0\]=True; expected an integer"),
    ("line_names_numbers", "line_switch", lambda d: d["events"][0].update(lines=[4]), r"events\[0\]\.lines\[0\]=4; expected a string"),
    ("comm_graph_null", "comm_change", lambda d: d["events"][0].update(graph=None),
     r"events\[0\]: a comm event needs 'graph' .* or 'edges'"),
    ("huge_load", "load_step", lambda d: d["events"][0].update(level={"p_w": 1e300}),
     r"events\[0\]\.level\.p_w=1e\+300; expected a number in \[0, 1e\+12\] W"),
    ("controller_horizon_huge", "nmpc_compare", lambda d: d["controller"].update(horizon=10**9),
     r"controller\.horizon=1000000000; expected an integer in \[1, 1000\]"),
    ("controller_weight_bool", "nmpc_compare", lambda d: d["controller"].update(q_weight=True),
     r"controller\.q_weight=True; expected a finite number"),
    ("controller_box_reversed", "nmpc_compare", lambda d: d["controller"].update(v_min_v=180.0),
     r"controller: v_min_v=180\.0 > v_max_v=171\.0; expected v_min_v <= v_max_v"),
    ("controller_typo", "nmpc_compare", lambda d: d["controller"].update(horizn=3),
     r"controller: unknown key 'horizn' \(did you mean 'horizon'\?\)"),
    ("voltage_huge", "load_step", lambda d: d["initial"].update(voltage={"kind": "uniform", "high_frac": 1e300}),
     r"initial\.voltage\.high_frac=1e\+300; expected a number in \[0, 10\] x V_ref"),
]


@pytest.mark.parametrize("name, fn, pattern", [pytest.param(n, f, p, id=i) for i, n, f, p in SCENARIO_REGRESSIONS])
def test_scenario_values_of_the_wrong_type_or_size_are_named(tmp_path, name, fn, pattern):
    data = json.loads(scenario_path(name).read_text())
    fn(data)
    path = _write(tmp_path, data)
    with pytest.raises(ScenarioError, match=pattern) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"scenario file {path}")


@pytest.mark.parametrize("raw, pattern", [
    (b"\x89PNG\r\n\x1a\n\x00\x00", r"is not a text file \(byte 0 is not UTF-8\); expected JSON"),
    ("[" * 100_000 + "]" * 100_000, r"is nested too deeply"),
])
def test_binary_and_deeply_nested_input_files_are_named(tmp_path, raw, pattern):
    path = tmp_path / "bad.json"
    path.write_bytes(raw if isinstance(raw, bytes) else raw.encode())
    with pytest.raises(ScenarioError, match=rf"scenario file .*bad\.json {pattern}"):
        load_scenario(path)
    with pytest.raises(GridError, match=rf"grid file .*bad\.json {pattern}"):
        load_grid(path)
    with pytest.raises(ScenarioError, match=r"scenario file .* is not a file"):
        load_scenario(tmp_path)  # a folder


# --------------------------------------------------------------------------- regressions: model files
def _bundle_text(**changes) -> str:
    from baselines.koopman import load_bundle

    data = load_bundle("paper", grid="small6").to_dict()
    data.update(changes)
    return json.dumps(data)


@pytest.mark.parametrize("text, pattern", [
    (_bundle_text().replace('"control_period_s": 0.1', '"control_period_s": NaN'),
     r"control_period_s=nan; expected a finite number > 0 s"),
    (_bundle_text(control_period_s=-0.1), r"control_period_s=-0\.1; expected a number > 0 s"),
    (_bundle_text(seed="x"), r"seed='x'; expected an integer"),
    (_bundle_text(models={}), r"models=\{\}; expected a non-empty list"),
    (_bundle_text(physics="quantum"), r"physics='quantum'; expected one of \('phasor', 'paper'\)"),
    (_bundle_text(comm_edges=[[1]]), r"comm_edges\[0\]=\[1\]; expected a \[low, high\] pair"),
    (_bundle_text(validation=[]), r"validation=\[\]; expected an object"),
    (_bundle_text(format_version=True), r"format_version True; this mg-envs reads 1"),
])
def test_koopman_model_files_with_wrong_values_are_named(tmp_path, text, pattern):
    from baselines.edmd import ModelFormatError
    from baselines.koopman import load_bundle

    path = tmp_path / "model.json"
    path.write_text(text)
    with pytest.raises(ModelFormatError, match=rf"{re.escape(str(path))}: .*{pattern}"):
        load_bundle(str(path))


def test_koopman_model_file_with_binary_content_or_boolean_matrix_entries(tmp_path):
    from baselines.edmd import ModelFormatError
    from baselines.koopman import load_bundle

    path = tmp_path / "model.json"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(ModelFormatError, match=r"Koopman model file .*model\.json is not a text file"):
        load_bundle(str(path))
    data = json.loads(_bundle_text())
    data["models"][0]["A"][0][0] = True
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFormatError, match=r"models\[0\] \(inverter_1\): saved EDMDc model: A\[0\]\[0\]=True; "
                                               r"expected a finite number"):
        load_bundle(str(path))


# --------------------------------------------------------------------------- regressions: CLI
def test_cli_input_files_that_used_to_raise_tracebacks_end_in_one_line(tmp_path, capsys):
    from mg_envs.evaluation.cli import main

    nested = tmp_path / "nested.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)
    assert main(["run", "droop", "--scenario", str(nested), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == f"mg-eval run: error: scenario file {nested} is nested too deeply to be a scenario file"


def test_a_koopman_model_of_the_wrong_size_for_an_inverter_is_named(tmp_path):
    from baselines.edmd import ModelFormatError
    from baselines.koopman import load_bundle

    data = json.loads(_bundle_text())
    data["models"][1]["B"] = [row + [0.0] for row in data["models"][1]["B"]]  # two inputs
    path = tmp_path / "model.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFormatError, match=r"models\[1\] \(inverter_2\) has n_x=2, n_u=2; expected n_x=2 "
                                               r"\(V_i and the neighbour mean\) and n_u=1"):
        load_bundle(str(path))


def test_random_scenarios_on_grids_with_few_or_no_load_buses(tmp_path):
    data = json.loads(SMALL6.read_text())
    data["load_buses"] = []
    core = MicrogridCore(1, grid=_write(tmp_path, data, name="grid.json"), scenario="random_train")
    for seed in range(5):  # load events are skipped: there is no load to change
        core.reset_row(0, seed=seed)
        assert all(ev.kind != "load" for ev in core.compiled[0].scenario.events)
    scenario = json.loads(scenario_path("random_train").read_text())
    scenario["random"].update(load_event_buses=[5, 5], event_kinds={"load": 1.0})
    core = MicrogridCore(1, grid="small6", scenario=scenario)
    core.reset_row(0, seed=0)
    loads = [ev for ev in core.compiled[0].scenario.events if ev.kind == "load"]
    assert loads and all(sorted(ev.buses) == sorted(core.grid.load_buses) for ev in loads)  # all 3 of 3


def test_cli_refuses_a_horizon_no_qp_could_hold(capsys):
    from mg_envs.evaluation.cli import main

    assert main(["run", "koopman-dmpc", "--horizon", "1000000000"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "mg-eval run: error: argument --horizon: expected a horizon of at most 1000 control steps but got 1000000000")


def test_a_trip_at_the_first_control_step_is_simulated():
    data = json.loads(scenario_path("faults/trip").read_text())
    data["events"][1]["t_s"] = 0.0  # inverter 2 trips at t = 0 (found by the scenario fuzz)
    core = MicrogridCore(1, scenario=data, network="dense")
    core.reset_row(0, seed=0)
    for _ in range(3):
        core.step(np.zeros((1, core.n_inv)))
    assert np.isfinite(core.observations()).all()

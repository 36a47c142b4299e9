"""pandapower, a tool no one here wrote, checks the grid converter and the simulator's equilibrium.

1. ``from_pandapower`` keeps the network: pandapower's own power flow of the original network and
   of ``to_pandapower(from_pandapower(net))`` agree bus by bus (same injections).
2. The simulator's droop equilibrium (u = 0, run to steady state) satisfies pandapower's AC power
   flow of the same network with the same injections: voltage magnitudes within 1e-6 p.u. at the
   inverter buses and at the load buses (rebuilt from the reduced network).
3. The same equilibrium of every shipped benchmark grid satisfies pandapower's power flow of
   pandapower's ORIGINAL network (its own lines with their capacitance, its transformers), with the
   island's loads as constant-impedance shunts and the power each inverter's coupling delivers
   injected at its bus: within 1e-6 p.u. at every bus.
"""

from __future__ import annotations

import copy
import math
import re
import warnings

import numpy as np
import pytest

pp = pytest.importorskip("pandapower")
pn = pytest.importorskip("pandapower.networks")

from mg_envs.sim.core import MicrogridCore  # noqa: E402
from mg_envs.errors import GridError  # noqa: E402
from mg_envs.grid import from_pandapower, to_pandapower  # noqa: E402 - the public face README names
from mg_envs.grids.pandapower_export import add_injections, bus_voltages  # noqa: E402
from mg_envs.grids.network import base_loads  # noqa: E402

warnings.filterwarnings("ignore", category=FutureWarning)


def hand_built():
    """20 kV bus - transformer - a 0.4 kV ring of three buses and a spur, a bus-bus breaker, a tie."""
    net = pp.create_empty_network(f_hz=50.0)
    mv = pp.create_bus(net, 20.0, name="MV")
    b = [pp.create_bus(net, 0.4, name=f"B{k}") for k in range(5)]
    pp.create_ext_grid(net, mv)
    pp.create_transformer_from_parameters(net, mv, b[0], sn_mva=0.25, vn_hv_kv=20.0, vn_lv_kv=0.4,
                                          vk_percent=4.0, vkr_percent=1.2, pfe_kw=0.0, i0_percent=0.0)
    for f, t, length in ((0, 1, 0.1), (1, 2, 0.15), (2, 0, 0.2)):
        pp.create_line_from_parameters(net, b[f], b[t], length, 0.2, 0.08, 0.0, 0.3)
    pp.create_switch(net, b[2], b[3], et="b", closed=True)     # B3 is B2
    tie = pp.create_line_from_parameters(net, b[3], b[4], 0.05, 0.4, 0.09, 0.0, 0.3)
    pp.create_line_from_parameters(net, b[1], b[4], 0.12, 0.3, 0.08, 0.0, 0.3)
    pp.create_switch(net, b[4], tie, et="l", closed=False)     # the tie is open
    pp.create_load(net, b[1], 0.03, 0.01)
    pp.create_load(net, b[3], 0.02, 0.005)
    pp.create_load(net, b[4], 0.01, 0.002)
    return net


def test_hand_built_network_converts_to_known_numbers():
    grid = from_pandapower(hand_built(), [1, 2, 5], coupling_x_pu=None, name="hand")
    # 6 pandapower buses, B2 and B3 joined by the breaker: 5 grid buses
    assert grid.n_buses == 5 and grid.v_base_v == 400.0 and grid.f0_hz == 50.0
    by_name = {ln.name: ln for ln in grid.lines}
    w = 2 * math.pi * 50.0
    assert by_name["L1"].r_ohm == pytest.approx(0.2 * 0.15) and by_name["L1"].l_mh == pytest.approx(0.08 * 0.15 / w * 1e3)
    assert by_name["L3"].normally_open and not by_name["L4"].normally_open
    # the transformer on the 0.4 kV side: |z| = vk V^2 / S, r = vkr V^2 / S
    z_base = 0.4**2 / 0.25
    t = by_name["T0"]
    assert t.r_ohm == pytest.approx(0.012 * z_base)
    assert math.hypot(t.r_ohm, w * t.l_mh * 1e-3) == pytest.approx(0.04 * z_base)
    p, q = base_loads(grid, grid.presets["nominal"])
    assert p.sum() == pytest.approx(60e3) and q.sum() == pytest.approx(17e3)
    assert p[grid.bus_names.index("B2")] == pytest.approx(20e3)     # the load of B3, merged into B2


def test_bad_pandapower_input_names_what_is_wrong():
    with pytest.raises(GridError, match=r"inverter_buses lie at several voltage levels \[0\.4, 20\.0\] kV"):
        from_pandapower(hand_built(), [0, 1])
    with pytest.raises(GridError, match=r"inverter_buses \(bus 42\) refers to bus 42, which is missing"):
        from_pandapower(hand_built(), [1, 42])
    with pytest.raises(GridError, match=r"ratings_va has 1 values \[1000\.0\]; expected 2 positive ratings"):
        from_pandapower(hand_built(), [1, 2], ratings_va=[1000.0])
    with pytest.raises(GridError, match=r"inverter_buses='sgen'; expected a list of bus indices or 'der'"):
        from_pandapower(hand_built(), "sgen")


def _same_flow(net, inverter_pp_buses, injections):
    """vm_pu of the original net and of its round trip, for one set of injections."""
    grid = from_pandapower(net, inverter_pp_buses, coupling_x_pu=None)
    orig = copy.deepcopy(net)
    orig.ext_grid.drop(orig.ext_grid.index, inplace=True)
    for _, ld in orig.load.iterrows():         # loads are constant impedance: shunts at vn_kv
        pp.create_shunt(orig, ld.bus, p_mw=ld.p_mw * ld.scaling, q_mvar=ld.q_mvar * ld.scaling)
    orig.load.drop(orig.load.index, inplace=True)
    for tab in ("sgen", "storage", "gen"):
        getattr(orig, tab).drop(getattr(orig, tab).index, inplace=True)
    pp.create_ext_grid(orig, inverter_pp_buses[0], vm_pu=1.01)
    for b, (p, q) in zip(inverter_pp_buses[1:], injections):
        pp.create_sgen(orig, b, p_mw=p, q_mvar=q)
    pp.runpp(orig, tolerance_mva=1e-11, max_iteration=30)
    back = to_pandapower(grid, v_nominal_v=grid.v_base_v)
    add_injections(back, grid, [0.0] + [p * 1e6 for p, _ in injections], [0.0] + [q * 1e6 for _, q in injections],
                   v_slack_v=1.01 * grid.v_base_v)
    pp.runpp(back, tolerance_mva=1e-11, max_iteration=30)
    return grid, orig, back


@pytest.mark.parametrize("case", ["hand", "case33bw", "cigre_lv", "cigre_mv"])
def test_round_trip_power_flow_matches_the_original_network(case):
    if case == "hand":
        net, inv = hand_built(), [1, 2, 5]
    elif case == "case33bw":
        net, inv = pn.case33bw(), [0, 13, 23, 29]
        net.bus["name"] = [f"bus {k}" for k in net.bus.index]
    elif case == "cigre_lv":
        net = pn.create_cigre_network_lv()
        inv = [list(net.bus.name).index(f"Bus {n}") for n in ("R11", "R18", "I2", "C12", "C20")]
    else:
        net, inv = pn.create_cigre_network_mv(with_der="all"), [3, 5, 7, 9, 10]
        net.load.drop(net.load.index[net.load.bus.isin([1, 12])], inplace=True)  # as the island does
    rng = np.random.default_rng(0)
    load = net.load.p_mw.sum()
    injections = [(float(x), float(y)) for x, y in rng.uniform(0.02, 0.08, (len(inv) - 1, 2)) * load]
    grid, orig, back = _same_flow(net, inv, injections)
    rep = {}
    for k, name in enumerate(grid.bus_names):
        rep[k] = list(orig.bus.name).index(name)
    vm_back = back.res_bus.vm_pu.to_numpy()
    vm_orig = np.array([orig.res_bus.vm_pu.at[rep[k]] for k in range(grid.n_buses)])
    assert 0.8 < vm_orig.min() and vm_orig.max() < 1.2      # a sensible operating point
    assert np.max(np.abs(vm_back - vm_orig)) < 1e-9
    # the slack supplies the same power in both
    assert back.res_ext_grid.p_mw.iat[0] == pytest.approx(orig.res_ext_grid.p_mw.iat[0], rel=1e-8)
    assert back.res_ext_grid.q_mvar.iat[0] == pytest.approx(orig.res_ext_grid.q_mvar.iat[0], rel=1e-8, abs=1e-12)


def _equilibrium(grid_name: str, physics: str):
    sc = {"name": "steady", "duration_s": 60.0, "initial": {"loads": {"default": "base"}}}
    core = MicrogridCore(1, grid=grid_name, scenario=sc, physics=physics)
    core.reset_row(0)
    u = np.zeros((1, core.n_inv))
    for _ in range(600):
        v_before = core.v.copy()
        core.step(u)
    return core, float(np.max(np.abs(core.v - v_before)))


@pytest.mark.parametrize("physics", ["phasor", "paper"])
@pytest.mark.parametrize("grid_name", ["ieee14_paper", "small6", "cigre_lv", "ieee33", "cigre_mv"])
def test_droop_equilibrium_satisfies_pandapowers_power_flow(grid_name, physics):
    """At the droop equilibrium every inverter injects (P_i, Q_i) at V_i e^{j theta_i}; pandapower,
    given inverter 1 as the reference (its V and theta) and the others' (P, Q), must find the same
    voltage magnitude at every bus. With physics="phasor" the angles are the simulator's (all
    rotating at the common frequency; only differences matter, so the reference takes theta_1);
    with physics="paper" every angle is zero. The network is evaluated at f0 in both tools: the
    simulator's reactances do not follow the frequency deviation."""
    core, last_change = _equilibrium(grid_name, physics)
    assert last_change < 1e-9 * float(np.mean(core.v_ref))          # converged
    grid = core.grid
    theta = np.arctan2(core.zi[0], core.zr[0])
    e = core.v[0] * np.exp(1j * theta)
    p_load, q_load = base_loads(grid, core.preset)
    v_bus = bus_voltages(grid, e, p_load, q_load, core.v_nominal)
    net = to_pandapower(grid, preset=core.preset)
    add_injections(net, grid, core.p[0], core.q[0], v_slack_v=core.v[0, 0], theta_slack_rad=theta[0])
    pp.runpp(net, tolerance_mva=1e-12 * max(1.0, core.v_nominal**2 / 1e6), max_iteration=50)
    vm = net.res_bus.vm_pu.to_numpy()
    assert np.max(np.abs(vm - np.abs(v_bus) / core.v_nominal)) < 1e-6
    inv = np.array(grid.inverter_buses) - 1
    assert np.max(np.abs(vm[inv] - core.v[0] / core.v_nominal)) < 1e-6
    loads = np.array(grid.load_buses) - 1
    assert np.max(np.abs(vm[loads] - np.abs(v_bus[loads]) / core.v_nominal)) < 1e-6
    # and the reference inverter's power is the simulator's P_1, Q_1
    s_1 = abs(complex(core.p[0, 0], core.q[0, 0]))
    assert net.res_ext_grid.p_mw.iat[0] * 1e6 == pytest.approx(core.p[0, 0], abs=1e-6 * s_1)
    assert net.res_ext_grid.q_mvar.iat[0] * 1e6 == pytest.approx(core.q[0, 0], abs=1e-6 * s_1)


# --------------------------------------------------------------------------- bad values, named in pandapower's numbering
def _edited(edit):
    net = hand_built()
    edit(net)
    return net


def _set(table, column, value, index=0):
    def edit(net):
        df = net[table]
        net[table] = df.assign(**{column: [value if k == index else v for k, v in enumerate(df[column])]})
    return edit


BAD_NETS = [
    (_set("line", "parallel", 0), r"pandapower net: line 0 has parallel=0; expected an integer >= 1"),
    (_set("line", "parallel", 1.5), r"line 0 has parallel=1\.5; expected an integer >= 1"),
    (_set("line", "r_ohm_per_km", float("nan")), r"pandapower net: line 0 has r_ohm_per_km=nan; expected a finite number >= 0"),
    (_set("line", "x_ohm_per_km", 0.0), r"line 0 has x_ohm_per_km=0\.0; expected a finite number > 0"),
    (_set("line", "length_km", float("inf"), 2), r"line 2 has length_km=inf; expected a finite number > 0"),
    (_set("line", "name", "feeder head"), None),  # valid: a named line
    (_set("trafo", "sn_mva", 0.0), r"pandapower net: trafo 0 has sn_mva=0\.0; expected a finite number > 0"),
    (_set("trafo", "vk_percent", float("nan")), r"trafo 0 has vk_percent=nan; expected a finite number > 0"),
    (_set("trafo", "vkr_percent", 5.0), r"trafo 0 has vkr_percent=5\.0; expected a finite number >= 0 and <= 4"),
    (_set("load", "p_mw", float("nan"), 1), r"pandapower net: load 1 has p_mw=nan; expected a finite number"),
    (_set("load", "scaling", -1.0), r"load 0 has scaling=-1\.0; expected a finite number >= 0"),
    (lambda net: setattr(net, "f_hz", 0.0), r"pandapower net: the network has f_hz=0\.0; expected a finite number >= 1 and <= 1000"),
    (lambda net: setattr(net, "f_hz", float("nan")), r"the network has f_hz=nan"),
    (lambda net: pp.create_impedance(net, 1, 2, 0.1, 0.1, 1.0, name="Z1"),
     r"pandapower net: 1 impedance element\(s\) in service \(impedance 0 \('Z1'\)\); only lines"),
]


@pytest.mark.parametrize("edit, pattern", BAD_NETS)
def test_bad_pandapower_values_are_named_in_pandapowers_numbering(edit, pattern):
    net = _edited(edit)
    if pattern is None:
        assert from_pandapower(net, [1, 2, 5]).n_inverters == 3
        return
    with pytest.raises(GridError, match=pattern):
        from_pandapower(net, [1, 2, 5])


@pytest.mark.parametrize("kwargs, pattern", [
    ({"inverter_buses": [1.5, 2, 5]}, r"inverter_buses\[0\]=1\.5; expected an integer pandapower index >= 0"),
    ({"inverter_buses": [True, 2, 5]}, r"inverter_buses\[0\]=True; expected an integer pandapower index >= 0"),
    ({"inverter_buses": [1, "2", 5]}, r"inverter_buses\[1\]='2'; expected an integer pandapower index"),
    ({"inverter_buses": [1, -2, 5]}, r"inverter_buses\[1\]=-2; expected an integer pandapower index"),
    ({"inverter_buses": 1}, r"inverter_buses=1; expected a list of bus indices or 'der'"),
    ({"inverter_buses": [1, 2, 2], "coupling_x_pu": None}, r"inverter_buses: bus 2 \('B1', 0\.4 kV\) is another inverter's bus"),
    ({"inverter_buses": [1, 3, 4], "coupling_x_pu": None},
     r"bus 4 \('B3', 0\.4 kV\) is joined by closed switches to bus 3 \('B2', 0\.4 kV\), which is another inverter's bus"),
    ({"ratings_va": ["1e4", 1e4, 1e4]}, r"ratings_va\[0\]='1e4'; expected a finite number > 0 VA"),
    ({"ratings_va": [float("nan")] * 3}, r"ratings_va\[0\]=nan; expected a finite number > 0 VA"),
    ({"drop_loads": [9]}, r"drop_loads names loads \[9\] that the net does not have; its loads are \[0, 1, 2\]"),
    ({"drop_loads": [0.5]}, r"drop_loads\[0\]=0\.5; expected an integer pandapower index"),
    ({"tau_s": 0.0}, r"tau_s=0\.0; expected a number > 0"),
    ({"coupling_x_pu": -0.05}, r"coupling_x_pu=-0\.05; expected a number > 0"),
    ({"load_scale": True}, r"load_scale=True; expected a finite number >= 0"),
    ({"name": "../grids/x"}, r"from_pandapower: the grid name '\.\./grids/x' is not an identifier"),
])
def test_bad_from_pandapower_arguments_are_named(kwargs, pattern):
    kwargs = {"inverter_buses": [1, 2, 5], **kwargs}
    with pytest.raises(GridError, match=pattern):
        from_pandapower(hand_built(), **kwargs)


def test_numpy_integer_inverter_buses_are_the_int_ones():
    assert from_pandapower(hand_built(), np.array([1, 2, 5])) == from_pandapower(hand_built(), [1, 2, 5])


# --------------------------------------------------------------------------- valid networks the converter once refused
def _assert_same_flow(net, inv):
    """The round trip's power flow equals pandapower's on the original network, bus by bus; buses
    pandapower leaves unsupplied (NaN) are unsupplied in both."""
    load = net.load.p_mw.sum()
    injections = [(float(x), float(y)) for x, y in np.random.default_rng(0).uniform(0.02, 0.08, (len(inv) - 1, 2)) * load]
    grid, orig, back = _same_flow(net, inv, injections)
    names = list(orig.bus.name)
    vm_back = back.res_bus.vm_pu.to_numpy()
    vm_orig = np.array([orig.res_bus.vm_pu.at[names.index(n)] for n in grid.bus_names])
    assert np.array_equal(np.isnan(vm_back), np.isnan(vm_orig))
    ok = ~np.isnan(vm_orig)
    assert ok.sum() >= 3 and np.max(np.abs(vm_back[ok] - vm_orig[ok])) < 1e-9
    return grid, orig


def test_an_open_bus_bus_switch_converts_and_keeps_pandapowers_power_flow():
    net = hand_built()
    net.switch.loc[net.switch.et == "b", "closed"] = False     # B3 is its own bus again
    grid, _ = _assert_same_flow(net, [1, 2, 5])
    assert grid.n_buses == 6 and "B3" in grid.bus_names
    # CIGRE LV with the three breakers at the 20 kV node open: its bus 0 has no branch left
    lv = pn.create_cigre_network_lv()
    lv.switch["closed"] = False
    inv = [list(lv.bus.name).index(f"Bus {n}") for n in ("R11", "R18", "R15", "R17")]
    grid, orig = _assert_same_flow(lv, inv)
    assert "Bus 0" not in grid.bus_names and len(grid.bus_names) == 43   # 44 buses, the isolated one dropped
    assert np.isnan(orig.res_bus.vm_pu.at[0])                            # as pandapower leaves it


def test_an_out_of_service_three_winding_transformer_and_its_buses_are_left_out():
    plain = from_pandapower(hand_built(), [1, 2, 5])
    net = hand_built()
    hv, mv = pp.create_bus(net, 110.0, name="HV"), pp.create_bus(net, 20.0, name="MV2")
    pp.create_transformer3w(net, hv, 0, mv, "63/25/38 MVA 110/20/10 kV", in_service=False, name="T3")
    assert from_pandapower(net, [1, 2, 5]) == plain
    net.trafo3w["in_service"] = True
    with pytest.raises(GridError, match=r"1 trafo3w element\(s\) in service \(trafo3w 0 \('T3'\)\); only lines, "
                                        r"2-winding transformers, switches, loads and DER are converted"):
        from_pandapower(net, [1, 2, 5])


def test_an_element_at_an_out_of_service_bus_is_out_of_service_as_in_pandapower():
    plain = from_pandapower(hand_built(), [1, 2, 5])
    net = hand_built()
    dead = pp.create_bus(net, 0.4, name="dead", in_service=False)
    pp.create_line_from_parameters(net, 5, dead, 0.1, 0.2, 0.08, 0.0, 0.3)
    pp.create_load(net, dead, 0.05, 0.01)
    assert from_pandapower(net, [1, 2, 5]) == plain
    with pytest.raises(GridError, match=r"inverter_buses \(bus 6\) refers to bus 6, which is missing or out of service"):
        from_pandapower(net, [1, 2, dead])


def test_a_transformer_bypassed_by_a_closed_switch_converts_and_keeps_pandapowers_power_flow():
    net = hand_built()
    pp.create_transformer_from_parameters(net, 2, 5, sn_mva=0.1, vn_hv_kv=0.4, vn_lv_kv=0.4, vk_percent=4.0,
                                          vkr_percent=1.0, pfe_kw=0.0, i0_percent=0.0, name="regulator")
    pp.create_switch(net, 2, 5, et="b", closed=True, name="bypass")
    grid, _ = _assert_same_flow(net, [1, 2, 4])
    assert "T1" not in {ln.name for ln in grid.lines}       # bypassed: both ends are one bus
    # across two voltage levels the switch short-circuits the transformer: refused in pandapower's terms
    net = hand_built()
    pp.create_switch(net, 0, 1, et="b", closed=True, name="bypass")
    with pytest.raises(GridError, match=r"pandapower net: closed switch 2 \('bypass'\) joins bus 0 \('MV', 20 kV\) and "
                                        r"bus 1 \('B0', 0\.4 kV\), two voltage levels"):
        from_pandapower(net, [1, 2, 5])


# --------------------------------------------------------------------------- python -m mg_envs.grid_convert
def test_grid_convert_refuses_an_out_that_is_not_a_folder_and_writes_the_shipped_files(tmp_path, capsys):
    from importlib import resources

    from mg_envs.grids.benchmark_grids import main

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "grids").write_text("x")
    for out, pattern in ((a_file, rf"--out {a_file}: {a_file} is a file; expected a folder"),
                         (a_file / "sub", rf"--out {a_file / 'sub'}: {a_file} is a file; expected a folder"),
                         (tmp_path / "out", rf"{tmp_path / 'out' / 'grids'} is a file; expected a folder")):
        with pytest.raises(SystemExit) as info:
            main(["--out", str(out)])
        assert info.value.code == 2 and re.search(pattern, capsys.readouterr().err)
    main(["--out", str(tmp_path / "new" / "data")])
    shipped = resources.files("mg_envs") / "data"
    for name in ("cigre_lv", "ieee33", "cigre_mv"):
        assert (tmp_path / "new" / "data" / "grids" / f"{name}.json").read_text() == \
            (shipped / "grids" / f"{name}.json").read_text()
        for sc in ("load_step", "line_switch", "comm_change", "identification"):
            assert (tmp_path / "new" / "data" / "scenarios" / name / f"{sc}.json").read_text() == \
                (shipped / "scenarios" / name / f"{sc}.json").read_text()


# --------------------------------------------------------------------------- pandapower's original networks
def _original_island(grid_name: str):
    """pandapower's original network of a shipped grid, islanded as its grid file says: the external
    grid and the DER removed, the shed loads dropped, the kept ones scaled and made constant-impedance
    shunts (the simulator's load model); the lines keep their capacitance, the transformers their
    pandapower model."""
    if grid_name == "cigre_mv":
        net, drop, scale = pn.create_cigre_network_mv(with_der="all"), [1, 12], 0.5
    elif grid_name == "cigre_lv":
        net, drop, scale = pn.create_cigre_network_lv(), [], 1.0
    else:
        net, drop, scale = pn.case33bw(), [], 1.0
    net.ext_grid.drop(net.ext_grid.index, inplace=True)
    for tab in ("sgen", "storage", "gen"):
        getattr(net, tab).drop(getattr(net, tab).index, inplace=True)
    for _, ld in net.load[~net.load.bus.isin(drop) & net.load.in_service.astype(bool)].iterrows():
        pp.create_shunt(net, ld.bus, p_mw=ld.p_mw * ld.scaling * scale, q_mvar=ld.q_mvar * ld.scaling * scale)
    net.load.drop(net.load.index, inplace=True)
    return net


def _pp_bus(net, name: str) -> int:
    names = list(net.bus.name)
    return names.index(name) if name in names else int(name.removeprefix("bus "))


@pytest.mark.parametrize("grid_name", ["cigre_mv", "cigre_lv", "ieee33"])
def test_droop_equilibrium_matches_pandapowers_original_network(grid_name):
    """Every bus of pandapower's own network (cigre_mv with its 2.4 uF of line charging) at the
    simulator's droop equilibrium: the reference inverter's network bus at the simulator's voltage,
    every other inverter injecting what its coupling line delivers there; pandapower's voltage
    magnitudes equal the simulator's to 1e-6 p.u."""
    core, last_change = _equilibrium(grid_name, "phasor")
    grid = core.grid
    assert last_change < 1e-9 * core.v_nominal
    theta = np.arctan2(core.zi[0], core.zr[0])
    p_load, q_load = base_loads(grid, core.preset)
    v_bus = bus_voltages(grid, core.v[0] * np.exp(1j * theta), p_load, q_load, core.v_nominal)
    couplings = [ln for ln in grid.lines if ln.name.startswith("C")]
    assert [ln.to_bus for ln in couplings] == list(grid.inverter_buses)
    w = 2 * math.pi * grid.f0_hz
    net = _original_island(grid_name)
    base = grid.v_base_v
    delivered: dict[int, complex] = {}
    for ln in couplings:
        at = v_bus[ln.from_bus - 1]
        s = at * np.conj((v_bus[ln.to_bus - 1] - at) / complex(ln.r_ohm, w * ln.l_mh * 1e-3))
        bus = _pp_bus(net, grid.bus_names[ln.from_bus - 1])
        delivered[bus] = delivered.get(bus, 0j) + s
    slack_bus = _pp_bus(net, grid.bus_names[couplings[0].from_bus - 1])
    v_slack = v_bus[couplings[0].from_bus - 1]
    pp.create_ext_grid(net, slack_bus, vm_pu=abs(v_slack) / base, va_degree=math.degrees(np.angle(v_slack)))
    for bus, s in delivered.items():
        if bus != slack_bus:
            pp.create_sgen(net, bus, p_mw=s.real / 1e6, q_mvar=s.imag / 1e6)
    pp.runpp(net, tolerance_mva=1e-10, max_iteration=50)
    assert net.converged
    n_net = grid.n_buses - grid.n_inverters
    sim = {}
    for k in range(n_net):
        sim[_pp_bus(net, grid.bus_names[k])] = abs(v_bus[k]) / base
    res = net.res_bus.vm_pu
    assert len(sim) == n_net        # one pandapower bus per network bus (CIGRE LV's 20 kV breakers: one node)
    err = max(abs(res.at[b] - sim[b]) for b in sim)
    assert err < 1e-6, f"{grid_name}: voltage magnitudes differ by {err:.3g} p.u."
    if grid_name == "cigre_mv":   # the check sees the line charging: without it the voltages move by far more
        bare = _original_island(grid_name)
        bare.line["c_nf_per_km"] = 0.0
        for tab in ("ext_grid", "sgen"):
            getattr(bare, tab).__init__(getattr(net, tab))
        pp.runpp(bare, tolerance_mva=1e-10, max_iteration=50)
        assert max(abs(bare.res_bus.vm_pu.at[b] - sim[b]) for b in sim) > 1e-3


def test_a_transformer_magnetising_branch_and_line_charging_keep_pandapowers_power_flow():
    """pandapower's T model of a transformer with iron losses and magnetising current, and lines with
    capacitance and conductance: the converter's pi models give pandapower's own power flow."""
    net = hand_built()
    net.trafo["pfe_kw"] = 1.5
    net.trafo["i0_percent"] = 2.0
    net.line["c_nf_per_km"] = 400.0
    net.line["g_us_per_km"] = 3.0
    grid, _ = _assert_same_flow(net, [1, 2, 5])
    t = {ln.name: ln for ln in grid.lines}["T0"]
    assert t.g_shunt_us > 0 and t.b_shunt_us < 0          # iron losses; inductive magnetising current
    line = {ln.name: ln for ln in grid.lines}["L1"]
    assert line.b_shunt_us == pytest.approx(2 * math.pi * 50.0 * 400e-9 * 0.15 * 1e6)
    assert line.g_shunt_us == pytest.approx(3.0 * 0.15)
    # the line open at one end (the tie, switched at B4) hangs from B3 with its charging
    assert {ln.name: ln for ln in grid.lines}["L3"].open_at == "to"
    with pytest.raises(GridError, match=r"trafo 0 has leakage_resistance_ratio_hv=0\.3; only the symmetric T model"):
        net["trafo"] = net.trafo.assign(leakage_resistance_ratio_hv=0.3)
        from_pandapower(net, [1, 2, 5])


def test_a_der_rated_below_its_active_power_is_rated_at_its_active_power():
    """CIGRE MV's Battery 1 has sn_mva 0.2 and p_mw 0.6: its inverter is rated 0.6 MVA."""
    net = pn.create_cigre_network_mv(with_der="all")
    grid = from_pandapower(net, "der")
    rated = grid.presets["nominal"].s_rated_va
    k = len(net.sgen)                                   # sgens first, then storage
    assert rated[k] == pytest.approx(0.6e6) and rated[k + 1] == pytest.approx(0.2e6)
    assert rated[:k] == pytest.approx(tuple(net.sgen.sn_mva * 1e6))

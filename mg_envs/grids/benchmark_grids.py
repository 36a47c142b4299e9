"""Write the shipped benchmark grids and their scenarios from pandapower's networks.

    python -m mg_envs.grid_convert [--out DIR]     # needs the pandapower extra

The numbers come from pandapower's copies of the published data (``pandapower.networks``);
this script only chooses what the data leave open (where the inverters sit, their ratings, the
island's load) and says so in each file's ``description``. Output: ``data/grids/<name>.json``
and ``data/scenarios/<name>/{load_step,line_switch,comm_change,identification}.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.grid_io import grid_to_dict
from mg_envs.grids.network import energized_buses
from mg_envs.grids.pandapower_import import from_pandapower, require_pandapower

HERE = Path(__file__).parents[1] / "data"

CIGRE_SOURCE = ("CIGRE Task Force C6.04.02, 'Benchmark Systems for Network Integration of Renewable and "
                "Distributed Energy Resources', CIGRE Technical Brochure 575, 2014; data as shipped in "
                "pandapower {version} (pandapower.networks.{function}).")
IEEE33_SOURCE = ("M. E. Baran and F. F. Wu, 'Network reconfiguration in distribution systems for loss "
                 "reduction and load balancing', IEEE Trans. Power Delivery 4(2), 1401-1407, 1989; data as "
                 "shipped in pandapower {version} (pandapower.networks.case33bw).")
COMMON = (" Islanded: the external grid is removed and grid-forming droop inverters hold voltage and "
          "frequency. Every impedance is referred to the {kv} kV level (voltages are line-to-line rms, "
          "powers three-phase); lines and transformers are pi models with the data's shunt admittances "
          "({shunts}); transformer phase shifts are dropped; loads are constant impedance at their rated power. Each inverter sits behind a "
          "coupling impedance of 0.05 p.u. on its rating (R/X 0.1). Droop gains are scaled to ratings "
          "(1 % frequency and 2 % voltage deviation at rated power); set points share the base load in "
          "proportion to the ratings.")

#: CIGRE LV: the customer connection points that are not transformer secondaries (no source of
#: DER sites for this network is in pandapower, and the sites of the Papathanassiou et al. (2005)
#: microgrid could not be checked here, so every such point holds a prosumer inverter)
CIGRE_LV_INVERTERS = ("R11", "R15", "R16", "R17", "R18", "I2", "C12", "C13", "C14", "C17", "C18", "C19", "C20")
#: IEEE 33: the substation bus (the former grid connection), the ends of the four laterals and
#: of the main feeder (18, 22, 25, 33), the DG sites most used in placement studies (14, 24, 30)
#: and the mid-points 6, 9, 12, 28
IEEE33_INVERTERS = (1, 6, 9, 12, 14, 18, 22, 24, 25, 28, 30, 33)


def cigre_lv(pp) -> Grid:
    import pandapower.networks as pn

    net = pn.create_cigre_network_lv()
    names = list(net.bus.name)
    buses = [names.index(f"Bus {n}") for n in CIGRE_LV_INVERTERS]
    site = net.load.groupby("bus").apply(lambda d: math.hypot(d.p_mw.sum(), d.q_mvar.sum()))
    total = math.hypot(net.load.p_mw.sum(), net.load.q_mvar.sum())
    share = np.array([site[b] for b in buses])
    ratings = share / share.sum() * 1.25 * total * 1e6
    desc = ("CIGRE European low-voltage benchmark network (residential, industrial and commercial feeders, "
            "44 pandapower buses; the four 20 kV buses joined by closed breakers are one node, so 41 network "
            f"buses) with {len(buses)} inverters at the customer connection points "
            f"{', '.join(CIGRE_LV_INVERTERS)}, rated in proportion to the load at their site (total 1.25 x the "
            "network's load). The DER sites of the Papathanassiou et al. (2005) benchmark microgrid are not in "
            "pandapower's data and could not be checked, so they are not used.")
    return from_pandapower(net, buses, name="cigre_lv", ratings_va=ratings,
                           description=desc + COMMON.format(kv=0.4, shunts=shunt_summary(net)),
                           source=CIGRE_SOURCE.format(version=pp.__version__, function="create_cigre_network_lv"))


def ieee33(pp) -> Grid:
    import pandapower.networks as pn

    net = pn.case33bw()
    desc = ("IEEE 33-bus radial distribution feeder (12.66 kV) with its five tie lines as normally open lines, "
            f"{len(IEEE33_INVERTERS)} inverters of equal rating (total 1.25 x the load) at buses "
            f"{', '.join(map(str, IEEE33_INVERTERS))} (Baran-Wu numbering: the substation, the ends of the "
            "feeder and laterals, the DG sites 14, 24, 30 common in placement studies, and mid-points).")
    return from_pandapower(net, [b - 1 for b in IEEE33_INVERTERS], name="ieee33",
                           description=desc + COMMON.format(kv=12.66, shunts=shunt_summary(net)),
                           source=IEEE33_SOURCE.format(version=pp.__version__))


def cigre_mv(pp) -> Grid:
    import pandapower.networks as pn

    net = pn.create_cigre_network_mv(with_der="all")
    heads = net.load.bus.isin([1, 12])
    bulk = [int(i) for i in net.load.index[heads]]
    kept = net.load[~heads]
    scale = 0.5
    grid = from_pandapower(net, "der", name="cigre_mv", drop_loads=bulk, load_scale=scale)
    preset = grid.presets[grid.default_preset]
    rated = sum(preset.s_rated_va) / 1e6
    desc = ("CIGRE European medium-voltage benchmark network (20 kV, two feeders, the 110 kV bus as the "
            "island's junction through the two HV/MV transformers) with its DER variant: "
            f"{len(net.sgen)} generators and {len(net.storage)} storage units, one inverter each, rated at the "
            f"DER's sn_mva, or at its rated active power where the data give more (Battery 1: sn_mva "
            f"{float(net.storage.sn_mva.iat[0]):g} MVA, p_mw {float(net.storage.p_mw.iat[0]):g} MW), "
            f"{rated:.3g} MVA in all. The island sheds the aggregate loads at the feeder heads (buses 1 and 12, "
            f"{net.load.p_mw[heads].sum():.1f} MW, an order of magnitude beyond the DER) and carries half of every "
            f"other load ({scale * (kept.p_mw * kept.scaling).sum():.3g} MW, "
            f"{scale * (kept.q_mvar * kept.scaling).sum():.3g} Mvar at nominal voltage). Switches S1-S3 stay open.")
    return from_pandapower(net, "der", name="cigre_mv", drop_loads=bulk, load_scale=scale,
                           description=desc + COMMON.format(kv=20.0, shunts=shunt_summary(net)),
                           source=CIGRE_SOURCE.format(version=pp.__version__, function="create_cigre_network_mv"))


def shunt_summary(net) -> str:
    """What the network's data give of shunt admittances, in words, from the data."""
    charging = float((net.line.c_nf_per_km * net.line.length_km * net.line.parallel).sum()) if len(net.line) else 0.0
    magnetising = bool(len(net.trafo)) and bool(((net.trafo.pfe_kw != 0) | (net.trafo.i0_percent != 0)).any())
    lines = (f"line charging {charging / 1e3:.3g} uF in all" if charging > 0 else "the lines have no capacitance")
    trafos = ("" if not len(net.trafo) else
              "; the transformers have a magnetising branch" if magnetising else
              "; the transformers have no magnetising branch")
    return lines + trafos


def splittable_lines(grid: Grid) -> list[str]:
    """Network lines (not inverter couplings) that can open without leaving a bus unsupplied."""
    normal = grid.normally_closed()
    out = []
    for k, ln in enumerate(grid.lines):
        if ln.name.startswith("C") or not normal[k]:
            continue
        closed = normal.copy()
        closed[k] = False
        if energized_buses(grid, closed).all():
            out.append(ln.name)
    return out


def scenarios(grid: Grid, switch: list[str]) -> dict[str, dict]:
    """The grid's load step, line switch, communication change and identification scenarios."""
    loads = list(grid.load_buses)
    stepped = loads[1::2]
    label = ", ".join(map(str, stepped))
    ends = {ln.name: f"{ln.name} (buses {ln.from_bus}-{ln.to_bus})" for ln in grid.lines}
    base = {"format_version": 1, "grid": grid.name, "duration_s": 10.0, "control_period_s": 0.1}
    v_ref = grid.presets[grid.default_preset].v_ref_v
    amp = round(0.006 * float(np.mean(v_ref)), 3)  # the paper's +-1 V is 0.6 % of its V_ref
    return {
        "load_step": {**base, "name": "load_step",
                      "description": f"Base load at every load bus but {label}, which are unloaded until t = 5 s "
                                     "and then take their step load (their nominal load).",
                      "initial": {"loads": {"default": "base", "buses": {str(b): "off" for b in stepped}},
                                  "voltage": {"kind": "flat"}},
                      "events": [{"t_s": 5.0, "kind": "load", "buses": stepped, "level": "step"}]},
        "line_switch": {**base, "name": "line_switch",
                        "description": f"Base load; lines {ends[switch[0]]} and {ends[switch[1]]} open at t = 0 (each part keeps "
                                       "an inverter) and close again at t = 5 s.",
                        "initial": {"loads": {"default": "base"}, "voltage": {"kind": "flat"}},
                        "events": [{"t_s": 0.0, "kind": "line", "lines": switch, "status": "open"},
                                   {"t_s": 5.0, "kind": "line", "lines": switch, "status": "closed"}]},
        "comm_change": {**base, "name": "comm_change",
                        "description": "Base load; the electrical-neighbour communication graph until t = 5 s, "
                                       "then the star around inverter 1.",
                        "initial": {"loads": {"default": "base"}, "comm_graph": "electrical",
                                    "voltage": {"kind": "flat"}},
                        "events": [{"t_s": 5.0, "kind": "comm", "graph": "star"}]},
        "identification": {**base, "name": "identification", "control_period_s": 0.001,
                           "description": f"Identification data: 10 s windows sampled at 1 ms; u_i piecewise constant, "
                                          f"redrawn uniformly in [-{amp}, {amp}] V (0.6 % of V_ref, as the paper's "
                                          "+-1 V on 169.7 V) every 1.7 s; initial V_i uniform in [0, V_ref]; no "
                                          "failure band.",
                           "initial": {"loads": {"default": "base"}, "comm_graph": "electrical",
                                       "voltage": {"kind": "uniform", "low_frac": 0.0, "high_frac": 1.0},
                                       "failure_band_frac": None},
                           "excitation": {"hold_s": 1.7, "low_v": -amp, "high_v": amp, "n_windows": 20,
                                          "validation_fraction": 0.25}},
    }


def _check_out(parser: argparse.ArgumentParser, out: Path) -> None:
    """Refuse, by name and before pandapower runs, an ``--out`` that cannot hold the output folders:
    a file, or a path through a file (exits with status 2, as every argparse error)."""
    for path in (out, out / "grids", out / "scenarios"):
        if path.exists() and not path.is_dir():
            parser.error(f"--out {out}: {path} is a file; expected a folder (it gets grids/ and scenarios/)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                parser.error(f"--out {out}: {parent} is a file; expected a folder")
            break


def _write(parser: argparse.ArgumentParser, path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        parser.error(f"--out: cannot write {path}: {exc.strerror or exc}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="data folder (default: the package's)")
    args = parser.parse_args(argv)
    _check_out(parser, args.out)
    pp = require_pandapower()
    warnings.filterwarnings("ignore", category=FutureWarning)
    for make in (cigre_lv, ieee33, cigre_mv):
        grid = make(pp)
        switch = splittable_lines(grid)
        picked = [switch[len(switch) // 3], switch[(2 * len(switch)) // 3]]
        normally_open = [ln.name for ln in grid.lines if ln.normally_open]
        data = grid_to_dict(grid)
        data["switchable_lines"] = switch + normally_open
        _write(parser, args.out / "grids" / f"{grid.name}.json", json.dumps(data, indent=1) + "\n")
        folder = args.out / "scenarios" / grid.name
        for name, sc in scenarios(grid, picked).items():
            _write(parser, folder / f"{name}.json", json.dumps(sc, indent=2) + "\n")
        print(f"{grid.name}: {grid.n_buses} buses, {grid.n_lines} lines, {grid.n_inverters} inverters, "
              f"{len(grid.load_buses)} load buses -> {args.out}")


if __name__ == "__main__":
    main()

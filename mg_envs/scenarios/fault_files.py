"""Write each shipped grid's fault scenarios (``<grid>/faults/*.json``) from its load step and graph.

    python -m mg_envs.scenarios.fault_files            # rewrite the files in mg_envs/data/scenarios/
    python -m mg_envs.scenarios.fault_files --check    # exit 1 if a shipped file differs

The paper grid's fault scenarios (``faults/*.json`` at the top of the scenario folder) are the
reference: each is that grid's ``load_step`` plus one fault. Every other shipped grid gets the
same seven with its own ``load_step`` and with the inverters and links chosen on the graph its
load step starts on (its default communication graph), n being the grid's last inverter:

* ``link_loss``: n's links and the link 1-2 lost from 4 s to 8 s (n hears nobody meanwhile; on
  the paper grid these are its links 3-5 and 1-2);
* ``trip``: inverter 2 trips at 3 s and reconnects at 7 s (as on the paper grid);
* ``no_spanning_tree``: from t = 0 the graph without n's links, n isolated (the paper grid's
  file keeps only 1-2 and 3-4, which isolates inverter 5 as well);
* ``packet_drop`` (0.3), ``comm_delay`` (2 steps), ``measurement_delay`` (2 steps): as given;
* ``noise``: the paper grid's 0.5 V, 50 W, 50 var, 0.01 rad/s in proportion to the grid:
  the voltage noise as a fraction of V_ref, the power noise as a fraction of the mean |P_ref|.

The generated files are ordinary scenario files (the test suite checks that they are what this
module writes); copy and edit one like any other.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mg_envs.grids.grid_io import load_grid, shipped_grids
from mg_envs.grids.presets import get_preset
from mg_envs.scenarios.shipped import scenario_path

DATA = Path(__file__).parents[1] / "data" / "scenarios"
#: The grid whose fault files are written by hand (the reference for the rules above).
REFERENCE_GRID = "ieee14_paper"
#: The paper grid's noise (V, W, var, rad/s) and its V_ref and P_ref, for the proportional noise.
PAPER_NOISE = {"v": 0.5, "p": 50.0, "q": 50.0, "omega": 0.01}
PAPER_V_REF_V, PAPER_P_REF_W = 120.0 * 2 ** 0.5, 10_000.0
FAULT_NAMES = ("comm_delay", "link_loss", "measurement_delay", "no_spanning_tree", "noise", "packet_drop", "trip")


def _sig(x: float, digits: int = 3) -> float:
    return float(f"{x:.{digits}g}")


def _edges(grid, graph: str | None = None) -> list[list[int]]:
    return sorted([min(a, b), max(a, b)] for a, b in grid.comm_graphs[graph or grid.default_comm_graph])


def fault_scenarios(grid_name: str) -> dict[str, dict]:
    """The fault scenarios of shipped grid ``grid_name`` as JSON structures, by file stem."""
    grid = load_grid(grid_name)
    base = json.loads(scenario_path("load_step", grid_name).read_text())
    preset = get_preset(None, grid)
    n = grid.n_inverters
    graph = base.get("initial", {}).get("comm_graph")
    edges = _edges(grid, graph)
    own = [e for e in edges if n in e]
    lost = sorted(own + ([[1, 2]] if [1, 2] in edges and n != 2 else []))
    kept = [e for e in edges if n not in e]
    step = base["events"][0]
    buses = step["buses"]
    what = (f"the load step of {grid_name}'s load_step ({'buses' if len(buses) > 1 else 'bus'} "
            f"{', '.join(map(str, buses))} switched on at t = {step['t_s']:g} s)")
    v_ref = float(np.mean(preset.v_ref_v))
    p_ref = float(np.mean(np.abs(preset.p_ref_w)))
    noise = {"v": _sig(PAPER_NOISE["v"] * v_ref / PAPER_V_REF_V), "p": _sig(PAPER_NOISE["p"] * p_ref / PAPER_P_REF_W),
             "q": _sig(PAPER_NOISE["q"] * p_ref / PAPER_P_REF_W), "omega": PAPER_NOISE["omega"]}

    def pairs(es):
        return ", ".join(f"{a}-{b}" for a, b in es)

    specs = {
        "comm_delay": ("every neighbour value arrives 2 control steps late.", [], {"comm_delay_steps": 2}),
        "measurement_delay": ("every measurement is 2 control steps old.", [], {"measurement_delay_steps": 2}),
        "packet_drop": ("every message on every link is dropped with probability 0.3 (a dropped neighbour value "
                        "is the last one received).", [], {"packet_drop_prob": 0.3}),
        "noise": (f"Gaussian measurement noise of {noise['v']:g} V, {noise['p']:g} W, {noise['q']:g} var and "
                  f"{noise['omega']:g} rad/s on every inverter's own signals (the paper grid's 0.5 V, 50 W, 50 var "
                  "in proportion to V_ref and the mean P_ref).", [], {"noise_std": noise}),
        "link_loss": (f"the communication links {pairs(lost)} are lost from t = 4 s to t = 8 s (inverter {n} hears "
                      "nobody), the neighbours keep the last values they received.",
                      [{"t_s": 4.0, "kind": "link", "edges": lost, "status": "down"},
                       {"t_s": 8.0, "kind": "link", "edges": lost, "status": "up"}], None),
        "trip": ("inverter 2 trips at t = 3 s (its bus becomes an ordinary bus, the others carry the load) and "
                 "reconnects at t = 7 s.",
                 [{"t_s": 3.0, "kind": "trip", "inverters": [2]}, {"t_s": 7.0, "kind": "reconnect", "inverters": [2]}],
                 None),
        "no_spanning_tree": (f"the communication graph is split from t = 0: the default graph without inverter {n}'s "
                             f"links ({pairs(own)}), inverter {n} isolated (no spanning tree; allowed and reported by "
                             "fault_status()).", [{"t_s": 0.0, "kind": "comm", "edges": kept}], None),
    }
    out = {}
    for stem, (text, events, faults) in specs.items():
        data = {"format_version": 1, "name": f"faults/{stem}", "grid": grid_name,
                "description": f"{what[0].upper()}{what[1:]}; {text}",
                "duration_s": base.get("duration_s", 10.0), "control_period_s": base.get("control_period_s", 0.1),
                "initial": base["initial"], "events": [*base["events"], *events]}
        if faults is not None:
            data["faults"] = faults
        out[stem] = data
    return out


def generated_grids() -> list[str]:
    """The shipped grids whose fault files this module writes (every one but the paper grid)."""
    return [g for g in shipped_grids() if g != REFERENCE_GRID]


def render(data: dict) -> str:
    return json.dumps(data, indent=2) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mg_envs.scenarios.fault_files", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a shipped file differs")
    args = parser.parse_args(argv)
    stale = []
    for grid in generated_grids():
        folder = DATA / grid / "faults"
        for stem, data in fault_scenarios(grid).items():
            path = folder / f"{stem}.json"
            text = render(data)
            if path.is_file() and path.read_text() == text:
                continue
            stale.append(path)
            if not args.check:
                folder.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
    if args.check and stale:
        print("out of date (python -m mg_envs.scenarios.fault_files rewrites them): " + ", ".join(map(str, stale)),
              file=sys.stderr)
        return 1
    print(f"{len(stale)} file(s) {'out of date' if args.check else 'written'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Report (j): closed-loop results on every shipped grid: Koopman-DMPC, the centralised MPC,
consensus and droop.

For each shipped grid, the paper's included (its scenarios also have their own sections of the
reproduction, with the paper's figures): the per-inverter Koopman models are fitted afresh from
the grid's identification data (its own ``identification`` scenario when it ships one, sampled
at T_s; the paper grid's as shipped; see :func:`baselines.koopman.grid_identification_options`),
then every controller runs each of the grid's shipped scenarios among ``load_step``,
``line_switch`` and ``comm_change`` on the grid's default preset. A grid that ships no
scenarios gets a generated load step (:func:`generated_load_step`; every shipped grid has its own).

:func:`grid_results_section` returns the report section and its numbers, so the paper report
(:mod:`baselines.reports.paper`) adds it as item (j) with one call; the figures and per-step
signals go where the caller says. ``mg-eval reproduce grids`` (:func:`grids_report`, an
``mg_envs.reports`` plugin) writes it on its own between ``<!-- grid-results -->`` markers.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from baselines.central_mpc import central_mpc_policy
from baselines.consensus import consensus_policy
from baselines.droop import droop_policy
from baselines.koopman import PAPER_GRID, grid_identification_options, identify
from baselines.koopman_dmpc import EXCHANGE_ROUNDS, koopman_dmpc_policy
from baselines.reports.markdown import Section, section_report
from mg_envs.evaluation.output import write_signals
from mg_envs.grids.grid_io import load_grid, shipped_grids
from mg_envs.grids.presets import get_preset
from mg_envs.scenarios import shipped_scenarios

SCENARIOS = ("load_step", "line_switch", "comm_change")
CONTROLLERS = ("koopman-dmpc", "koopman-dmpc-exchange", "central-mpc", "consensus", "droop")
#: Steps of a quick run: the shipped events sit at t = 0 and 5 s.
QUICK_CYCLES = 60
#: The section's block in a report: ``<!-- grid-results -->`` ... ``<!-- /grid-results -->``.
MARKER = "grid-results"


def generated_load_step(grid) -> dict:
    """A load step for a grid without scenarios: every third load bus off until t = 5 s, then
    the preset's step load there; base load elsewhere; the grid's default graph; 10 s."""
    buses = list(grid.load_buses[::3]) or list(grid.load_buses)
    return {"name": "load_step", "description": "generated: every third load bus steps on at t = 5 s",
            "duration_s": 10.0, "control_period_s": 0.1,
            "initial": {"loads": {"default": "base", "buses": {str(b): "off" for b in buses}}},
            "events": [{"t_s": 5.0, "kind": "load", "buses": buses, "level": "step"}]}


def grid_scenarios(grid) -> list:
    """The grid's own scenarios among :data:`SCENARIOS`, or :func:`generated_load_step`."""
    own = [s for s in SCENARIOS if s in shipped_scenarios(grid.name)]
    return own or [generated_load_step(grid)]


def _policies(bundle) -> dict[str, Callable[[], object]]:
    return {"koopman-dmpc": lambda: koopman_dmpc_policy(bundle),
            "koopman-dmpc-exchange": lambda: koopman_dmpc_policy(bundle, exchange_rounds=EXCHANGE_ROUNDS),
            "central-mpc": lambda: central_mpc_policy(bundle), "consensus": consensus_policy, "droop": droop_policy}


def _stats(traj) -> dict:
    m = traj.metrics()
    dev = np.abs(traj.v[-1] - traj.v_ref_v) / traj.v_ref_v * 100.0
    return {"final_max_dev_pct": float(np.max(dev)), "v_max_dev_pct": m["v_max_dev_pct"],
            "v_rms_dev_pct": m["v_rms_dev_pct"], "settling_time_max_s": m["settling_time_max_s"],
            "q_sharing_err_rel": m["q_sharing_err_rel"], "failure": traj.failure}


def run_grid(grid_name: str, *, seed: int = 0, quick: bool = False, signals_dir: Path | None = None,
             figure: Path | None = None) -> dict:
    """Fit the grid's models and run every controller on each of its scenarios.

    Returns the numbers; writes each run's signals into ``signals_dir`` and the load step's
    comparison plot to ``figure`` when given.
    """
    from mg_envs.policy import rollout

    grid = load_grid(grid_name)
    preset = get_preset(None, grid).name
    options = grid_identification_options(grid, 0.1)
    if quick:
        options["n_windows"] = 4
    bundle = identify(preset, seed=seed, **options)
    err = [inv["multi_step_mean_rel_pct"][-1] for inv in bundle.validation["inverters"]]
    out = {"grid": grid.name, "n_inverters": grid.n_inverters, "n_buses": grid.n_buses, "preset": preset,
           "identification_windows": bundle.n_windows, "prediction_error_0_5s_pct_max": float(max(err)),
           "scenarios": {}}
    first = {}
    for k, scenario in enumerate(grid_scenarios(grid)):
        name = scenario if isinstance(scenario, str) else scenario["name"]
        rows = {}
        for label, make in _policies(bundle).items():
            traj = rollout(make(), seed=seed, scenario=scenario, grid=grid.name, preset=preset,
                           max_cycles=QUICK_CYCLES if quick else None)
            rows[label] = _stats(traj)
            if signals_dir is not None:
                path = signals_dir / f"grid_{grid.name}_{name}_{label}.csv"
                write_signals(traj, path)
                rows[label]["signals"] = path
            if k == 0:  # the load step: the figure
                first[label] = traj
        out["scenarios"][name] = rows
    if figure is not None and first:
        from mg_envs.evaluation.plots import plot_comparison

        plot_comparison(first, figure, title=f"{grid.name} ({grid.n_inverters} inverters, preset {preset}): load step")
        out["figure"] = figure
    return out


def _cell(x) -> str:
    if isinstance(x, float):
        if math.isnan(x):
            return "-"
        if math.isinf(x):
            return "never"
        return f"{x:.3g}"
    return str(x)


def grid_results_section(figures_dir: Path, signals_dir: Path, report_dir: Path, *, seed: int = 0,
                         quick: bool = False, grids: list[str] | None = None,
                         log: Callable[[str], None] = lambda msg: None, plots: bool = True) -> tuple[Section, dict]:
    """The report section "results on every shipped grid" and its numbers (for the results file).

    Figures go to ``figures_dir``, per-step signals to ``signals_dir``; the section's links are
    relative to ``report_dir``. ``grids`` defaults to every shipped grid, the paper's first;
    ``plots=False`` draws no figures.
    """
    grids = sorted(shipped_grids(), key=lambda g: g != PAPER_GRID) if grids is None else list(grids)
    figures_dir, signals_dir = Path(figures_dir), Path(signals_dir)

    def rel(path: Path) -> str:
        return Path(os.path.relpath(path, report_dir)).as_posix()

    results, figures = {}, []
    body = [
        "Every shipped grid on its default preset: the per-inverter Koopman models are fitted afresh in "
        "this run from the grid's identification data (the paper grid's as in section (a); every other "
        "grid's with its own excitation, sampled at T_s = 0.1 s), then Koopman-DMPC (offset-free, H_p = 3, Q = 1, R = 5, S = 0.2), "
        f"the same with {EXCHANGE_ROUNDS} round of plan exchange per step (`koopman-dmpc-exchange`), the centralised "
        "MPC on the same models and cost, consensus and droop run each scenario the grid ships (a grid without "
        "scenarios gets a generated load step: every third load bus switches its step load on at t = 5 s). "
        "Deviations are |V_i - V_ref,i| in % of V_ref; \"final\" is the worst inverter at the end of the "
        "episode, where droop keeps its steady offset and the integrating controllers remove it.", "",
    ]
    summary = []
    for name in grids:
        log(f"grid results: {name}")
        fig = figures_dir / f"grid_{name}_load_step.png"
        r = run_grid(name, seed=seed, quick=quick, signals_dir=signals_dir, figure=fig if plots else None)
        if plots:
            figures.append(rel(fig))
        for scenario, rows in r["scenarios"].items():
            summary.append([name, r["n_inverters"], scenario,
                            *[_cell(rows[c]["final_max_dev_pct"]) for c in CONTROLLERS]])
            for row in rows.values():
                if "signals" in row:
                    row["signals"] = rel(row["signals"])
        r["figure"] = rel(fig) if plots else None
        results[name] = r
    body += ["| grid | inverters | scenario | " + " | ".join(f"final max dev, {c} (%)" for c in CONTROLLERS) + " |",
             "|" + "---|" * (3 + len(CONTROLLERS))]
    body += ["| " + " | ".join(str(c) for c in row) + " |" for row in summary]
    for name, r in results.items():
        body += ["", f"### {name} ({r['n_inverters']} inverters, {r['n_buses']} buses, preset `{r['preset']}`)", "",
                 f"Models from {r['identification_windows']} identification windows; worst mean prediction error "
                 f"0.5 s ahead on held-out windows {r['prediction_error_0_5s_pct_max']:.3g} %.", "",
                 "| scenario | controller | final max dev (%) | max dev (%) | RMS dev (%) | settling (s, ±0.5 %) "
                 "| Q sharing error (rel.) | failure | signals |", "|---|---|---|---|---|---|---|---|---|"]
        for scenario, rows in r["scenarios"].items():
            for c in CONTROLLERS:
                row = rows[c]
                body.append(f"| {scenario} | {c} | {_cell(row['final_max_dev_pct'])} | {_cell(row['v_max_dev_pct'])} | "
                            f"{_cell(row['v_rms_dev_pct'])} | {_cell(row['settling_time_max_s'])} | "
                            f"{_cell(row['q_sharing_err_rel'])} | {row['failure'] or 'no'} | "
                            f"[csv]({row.get('signals', '')}) |")
        if plots:
            body += ["", f"![{name} load step]({r['figure']})"]
    section = Section("j", "(j) Results on every shipped grid (not in the paper)",
                      "The paper has one grid (IEEE 14-bus, five inverters); these grids are ours.",
                      body, figures, marker=MARKER)
    return section, results


def grids_report(request) -> Path:
    """Koopman-DMPC, central MPC, consensus and droop on every shipped grid (item (j) of ``paper``).

    The ``mg_envs.reports`` entry point ``grids`` (``mg-eval reproduce grids``): fits every grid's
    models afresh and writes the section between ``<!-- grid-results -->`` markers of the report
    (default ``OUT/grids.md``; with ``--report docs/results.md`` it replaces that block of the paper
    report), its figures, per-step signals and ``OUT/grids.json``. ``--quick`` runs fewer
    identification windows and shorter episodes.
    """
    return section_report(request, "grids", grid_results_section,
                          what="every shipped grid on its own default preset with the phasor physics")

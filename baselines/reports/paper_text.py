"""The paper report's text: one section per item, the summary table and the report file.

Each ``*_section`` function turns the facts an item's computing function returned
(:mod:`baselines.reports.paper_models`, :mod:`baselines.reports.paper_closed_loop`) into a
:class:`~baselines.reports.markdown.Section` beside the paper's claim; :func:`summary_table` reads
this run's results or a ``results.json`` read back; :func:`write_report` writes ``report.md``.
Nothing here runs a simulation or draws a figure.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

from baselines.koopman_dmpc import EXCHANGE_ROUNDS
from baselines.reports.markdown import Section, md_table
from baselines.reports.settings import (
    CLOSED_LOOP_PERIOD_S, DATA_PERIOD_S, EIG_NEAR_ONE, EIG_ONE, EIG_UNIT_TOL, EIG_ZERO, HORIZON_TIE_FRAC, PAPER,
    TIGHT_BAND_FRAC, ReproduceSettings, fit_label,
)
from mg_envs.evaluation.metrics import format_table

PAPER_CLAIMS = {"load_step": "regulated after almost 5 s", "line_switch": "regulated in less than 5 s",
                "comm_change": "no significant voltage change at the switch"}
#: Title and the paper's claim of items (e), (f), (g), by scenario.
SCENARIO_TEXT = {
    "load_step": ("(e) Load step (paper Figs. loadchangeallvoltages, loadchangealMPC, loadchangealReactivePowerAll)",
                  "Loads at nodes 3, 5, 6, 9, 14 go from 0 to 1 kW + 1 kvar at t = 5 s; \"the controller regulates "
                  "the voltage after almost five seconds with some little oscillations\" while keeping power sharing."),
    "line_switch": ("(f) Line switching (paper Figs. 2linechangeallvoltages, 2linechangeMPC2, 2linechangeReactivePowerAll)",
                    "B4 (2-4) and B17 (9-14) open at t = 0 and close at t = 5 s; \"voltages stay around the reference "
                    "value keeping the power-sharing condition\", the controller \"takes less than 5 seconds\"."),
    "comm_change": ("(g) Communication-graph change (paper Figs. 3graphchangeMPC, 3graphchangevoltages, 3graphchangeReactivePower)",
                    "The communication graph changes from L1 to L2 (star around inverter 1) at t = 5 s; \"voltage "
                    "variations are not significative\", the MPC signals of inverters 1 and 3 change, the reactive "
                    "power does not."),
}


# ------------------------------------------------------------------------ (a)-(d): the models
def identification_section(f: dict) -> Section:
    """(a) from :func:`baselines.reports.paper_models.item_identification`."""
    lo, hi = f["input_range_v"]
    v1_min, v1_max = f["v1_range_v"]
    body = [
        f"Ours: {f['n_windows']} windows of {f['window_s']:g} s sampled at {f['sampling_s'] * 1e3:g} ms, "
        f"u_i piecewise constant, redrawn uniformly in [{lo:g}, {hi:g}] V every {f['hold_s']} s, "
        f"initial V_i uniform in [0, V_ref]; {f['n_fit']} windows fit the models and {f['n_validation']} validate "
        f"them. Inverter 1's voltage spans {v1_min:.1f} to {v1_max:.1f} V.",
        "", f"![identification data]({f['figure']})",
    ]
    return Section("a", "(a) Identification data (paper Fig. DataInverterOne)",
                   "10 s windows sampled at 1 ms; the input varies every 1.7 s randomly in [-1, 1] V; several "
                   "initial conditions; the data are split into a fitting and a validation set.", body, [f["figure"]])


def fit_section(f: dict) -> Section:
    """(b) from :func:`baselines.reports.paper_models.item_fit`."""
    body = [
        f"Ours: one EDMDc model per inverter at the controller's T_s = {f['control_period_s']:g} s, fitted on the "
        "fitting windows and run open loop from the first sample of the first held-out window with the measured "
        "inputs (no correction from the measurements afterwards). RMSE over the validation windows "
        "(one step ahead) and over the whole held-out window (open loop), in V:", "",
        *md_table(["inverter", "paper basis: 1-step RMSE", "paper basis: open-loop RMSE",
                   "+ constant: 1-step RMSE", "+ constant: open-loop RMSE"], f["rows"]),
        "", f"![Koopman fit per inverter]({f['figure']})",
    ]
    return Section("b", "(b) Koopman fit per inverter (paper Fig. Koopmaneachinverter)",
                   "Trajectories of the Koopman representation compared with the measured voltage of each "
                   "inverter: \"the approximation is good enough in the first steps, which makes it suitable "
                   "for MPC\".", body, [f["figure"]])


def eigenvalues_section(f: dict) -> Section:
    """(c) from :func:`baselines.reports.paper_models.item_eigenvalues`."""
    body = [
        f"Ours: eigenvalues of every inverter's A for each fit. Classes: zero |λ| < {EIG_ZERO:g}; outside the "
        f"unit circle |λ| > 1 + {EIG_UNIT_TOL:g}; at one |λ - 1| <= {EIG_ONE:g} (the paper prints A_1 to four "
        f"decimals) and not outside; close to one {EIG_NEAR_ONE:g} <= |λ|, neither at one nor outside. The "
        "paper's own A_1 (printed in its appendix) is included and drawn beside our paper-basis 1 ms fit only: its "
        "eigenvalues near 1 show it was identified at the data's 1 ms sampling (the plain pseudo-inverse, "
        "`EDMDc(method=\"pinv\")`, at 1 ms reproduces its C_1 = [2/3, 1/3, 1/3, 0] exactly), which is why the "
        "1 ms fits are shown first. At T_s = 0.1 s a stable mode e^(-T_s/τ) with τ = 0.1 s is about 0.37, "
        "not close to one. The constant observable adds an eigenvalue at one to rounding; without it the "
        "fit puts a mode just outside the unit circle instead.", "",
        *md_table(["fit", "inverter", "|λ| (sorted)", "zero", "close to one", "at one", "outside the unit circle"],
                  f["rows"]),
        "", f"![eigenvalues]({f['figure']})",
    ]
    return Section("c", "(c) Eigenvalues of every A in the unit circle (paper Fig. unitcircle)",
                   "\"There is a zero eigenvalue, two eigenvalues close to one, and one eigenvalue exactly in "
                   "one\" (4 observables per inverter).", body, [f["figure"]])


def prediction_error_section(f: dict) -> Section:
    """(d) from :func:`baselines.reports.paper_models.item_prediction_error`."""
    w = f["window_start"]
    body = [
        "Ours: open-loop predictions over 0.5 s started at every sample of the held-out windows "
        "(stride half the horizon; from baselines.koopman.validation_report). Relative error of V_i in %, "
        "worst inverter. The starts include each window's start-up from V_i(0) in [0, V_ref], where the "
        "relative error has a small denominator.", "",
        *md_table(["fit", "mean error (max over 0.5 s)", "max error over all starts", "mean < 1 %", "max < 1 %"],
                  f["rows"]),
        "", f"Inverter 1, open loop from the first held-out window's start ({w['fit']}; V_1(0) = "
        f"{w['v1_at_start_v']:.1f} V): max error over the first 0.5 s = {w['max_pct_first_0.5s']:.3g} %.",
        "", f"![prediction error]({f['figure']})",
    ]
    return Section("d", "(d) Prediction error over the first 0.5 s (paper Fig. errorgenerator1)",
                   "\"The error is inferior to 1 percent in the first 0.5 seconds\" (inverter 1).", body, [f["figure"]])


# ------------------------------------------------------------------------ (e)-(i): closed loop
def scenario_section(key: str, f: dict) -> Section:
    """(e), (f), (g) from :func:`baselines.reports.paper_closed_loop.item_scenario`."""
    title, paper = SCENARIO_TEXT[f["scenario"]]
    metrics, extra, files = f["metrics"], f["extra"], f["signals"]
    rows = [[name, m["settling_time_max_s"], extra[name]["settling_tight_s"], m["v_max_dev_pct"], m["v_rms_dev_pct"],
             extra[name]["final_max_dev_pct"],
             extra[name].get("max_change_1s_after_event_v", math.nan), m["q_sharing_err_rel"]]
            for name, m in metrics.items()]
    body = [
        f"Ours: Koopman-DMPC with the freshly fitted models (paper basis + constant, H_p = 3, Q = 1, R = 5, "
        f"S = 0.2; `koopman-dmpc` is our offset-free formulation, `koopman-dmpc-paper` the paper's R u^2), "
        f"droop alone as reference; {f['duration_s']:g} s, preset {f['preset']}, physics {f['physics']}.", "",
        *md_table(["policy", "settling after event (s, ±0.5 %)", f"settling (s, ±{TIGHT_BAND_FRAC * 100:g} %)",
                   "max |dev| (%)", "RMS dev (%)",
                   "final max |dev| (%)", "max ΔV within 1 s of the event (V)", "Q sharing error (rel.)"], rows),
        "", "All metrics:", "", "```", format_table(metrics), "```",
        "", f"![{f['scenario']}]({f['figure']})", "",
        "Signals: " + ", ".join(f"[{n}]({link})" for n, link in files.items()),
    ]
    return Section(key, title, paper, body, [f["figure"]])


def nmpc_section(f: dict) -> Section:
    """(h) from :func:`baselines.reports.paper_closed_loop.item_nmpc`."""
    labels, held, stats, ratios, notes = f["labels"], f["held"], f["stats"], f["ratios"], f["notes"]
    nmpc_dt, kw = f["control_period_s"], f["settings"]
    header = ["", "paper: Koopman", "paper: NMPC", *[f"ours: {lab}" for lab in labels]]

    def row(name, paper_k, paper_n, fn):
        return [name, paper_k, paper_n, *[fn(lab) for lab in labels]]

    rows = [
        row("sampling time (s)", 0.01, 0.01, lambda lab: nmpc_dt),
        row("prediction horizon", 10, 10, lambda lab: held[lab]["horizon"]),
        row("Q, R, S", "1, 1, -", "1, 1, -",
            lambda lab: ", ".join(f"{held[lab][k]:g}" for k in ("q_weight", "r_weight", "s_weight"))),
        row("input term", "R u^2", "R u^2", lambda lab: "R u^2" if lab.endswith("-paper") else "R Δu + disturbance estimate"),
        row("plan exchange rounds per step", "-", "-", lambda lab: EXCHANGE_ROUNDS if lab.endswith("-exchange") else 0),
        row("solver", "fmincon", "fmincon", lambda lab: stats[lab]["solver"]),
        row("V box (V)", "[170, 171]", "[170, 171]", lambda lab: f"[{held[lab]['v_min_v']:g}, {held[lab]['v_max_v']:g}]"),
        row("time per cycle (s): median per controller", PAPER["koopman_cycle_s"], PAPER["nmpc_cycle_s"],
            lambda lab: stats[lab]["cycle_median_s"]),
        row("time per cycle (s): p99 per controller", "-", "-", lambda lab: stats[lab]["cycle_p99_s"]),
        row("solver only (s): median / p99", "-", "-",
            lambda lab: f"{stats[lab]['solver_median_s']:.3g} / {stats[lab]['solver_p99_s']:.3g}"),
        row("act() of the whole fleet, median (s)", "-", "-", lambda lab: stats[lab]["fleet_act_median_s"]),
        row("episode cost", "-", "-", lambda lab: stats[lab]["episode_cost"]),
        row("RMS dev (%)", "-", "-", lambda lab: stats[lab]["v_rms_dev_pct"]),
        row("V_1 at the end (V)", "-", "-", lambda lab: stats[lab]["v1_final_v"]),
    ]
    paper_ratio = PAPER["nmpc_cycle_s"] / PAPER["koopman_cycle_s"]
    speed = [f"Matched pair {pair}, median time per cycle: ours {r['cycle_median_s']:.3g}x "
             f"(solver only {r['solver_median_s']:.3g}x); paper {paper_ratio:.3g}x (\"about 271.69 percent "
             "faster\")." for pair, r in ratios.items()] or ["No matched pair ran: " + " ".join(notes)]
    fig = f["figure"]
    body = [
        f"Ours: `nmpc_compare` ({f['duration_s']:g} s at T_s = {nmpc_dt:g} s) with the "
        f"scenario's controller block (H_p = {f['horizon']}, {', '.join(f'{k} = {v:g}' for k, v in kw.items())}); "
        f"Koopman models fitted afresh at {nmpc_dt:g} s. Every controller reads the block itself, as it does "
        "through the Python API and mg-eval (the table gives the settings each one was held to). Matched "
        "pairs: each NMPC uses the cost, weights, horizon, bounds and input term of the Koopman-DMPC it is "
        "compared with; only the prediction model differs (`nmpc` against `koopman-dmpc`, `nmpc-paper` "
        "against `koopman-dmpc-paper`). `koopman-dmpc-exchange` is `koopman-dmpc` with "
        f"{EXCHANGE_ROUNDS} round of plan exchange per step: each inverter re-solves once on its "
        "neighbours' predicted voltages; its times include that round (plan and re-solve). Times per "
        "local controller and step (each of the 5 inverters solves its own problem), and act() of the "
        "whole fleet with every exchange round, on this machine; the timing benchmark `benchmarks/bench_controllers.py` times every "
        "controller and NMPC solver in one process. The box lies above V_ref = "
        f"{f['v_ref_v']:.2f} V, so the controllers ride its lower edge (expected).", "",
        *md_table(header, rows), "", *speed, *(["", *notes] if notes else []),
        *(["", f"![Koopman vs NMPC]({fig})"] if fig is not None else []),
    ]
    return Section("h", "(h) Koopman-DMPC vs NMPC (paper Table algorithmcompa, Figs. mpcComparisonNL, comparisonKNL)",
                   f"Koopman-based 0.2098 s vs nonlinear 0.5700 s per cycle (both with fmincon, T_s = 0.01 s, "
                   f"H_p = 10, Q = R = 1, box [170, 171] V): {paper_ratio:.3g}x.", body,
                   [fig] if fig is not None else [])


def horizons_section(f: dict) -> Section:
    """(i) from :func:`baselines.reports.paper_closed_loop.item_horizons`."""
    best = f["best"]
    body = [
        f"Ours: `{f['scenario']}` at T_s = 0.1 s (the paper does not say which experiment its sweep uses), "
        f"Koopman-DMPC with H_p in {f['horizons']}, both formulations. \"Final error\" is the mean |V_1 - V_ref| / "
        f"V_ref over the last second. Best H_p (the shortest within {HORIZON_TIE_FRAC:.0%} of the smallest error): "
        f"paper formulation {best.get('paper')}, offset-free {best.get('offset_free')} (paper: "
        f"{PAPER['best_horizon']}).", "",
        *md_table(["formulation", "H_p", "V_1 final error (%)", "RMS dev (%)", "settling (s)", "cycle median (s)"],
                  f["rows"]),
        "", f"![horizon sweep]({f['figure']})",
    ]
    return Section("i", "(i) Prediction-horizon sweep (paper Fig. differenthorizon)",
                   "H_p = 2, 5, 10, 15, 20, voltage of inverter 1: \"the prediction horizon that best approximate "
                   "to the reference value is H_p = 10\".", body, [f["figure"]])


# ------------------------------------------------------------------------ summary and report
def _seconds(x: float, never: bool = False) -> str:
    if never or math.isinf(x):
        return "never"
    return "-" if math.isnan(x) else f"{x:.3g} s"


def _from_json(obj):
    """Undo :func:`mg_envs.evaluation.output.json_safe` for numbers: None -> NaN ("inf" / "-inf", as files
    written before infinities became null hold them, -> +-inf)."""
    if isinstance(obj, dict):
        return {k: _from_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_json(v) for v in obj]
    if obj is None:
        return math.nan
    if obj in ("inf", "-inf"):
        return float(obj)
    return obj


def summary_table(results: dict) -> list[str]:
    """The report's summary (item, paper, ours) as Markdown table lines.

    ``results`` is this run's dict or a ``results.json`` read back (its NaN and inf written as
    JSON null; ``never_settled_tight`` says which settling times never came).
    """
    return md_table(["item", "paper", "ours"], _summary_rows(_from_json(results)))


def _summary_rows(r: dict) -> list[list]:
    rows = []
    a = r.get("a_identification", {})
    rows.append(["(a) identification data", "10 s windows at 1 ms, u in [-1, 1] V every 1.7 s",
                 f"{a.get('n_windows')} windows, u in {a.get('input_range_v')} V"])
    d = r.get("d_prediction_error", {})
    pc = d.get(fit_label("paper+const", CLOSED_LOOP_PERIOD_S), {})
    if pc:
        rows.append(["(d) prediction error over 0.5 s", "< 1 %",
                     f"mean {max(pc['mean_pct_at_horizon']):.3g} %, max {max(pc['max_pct_within_horizon']):.3g} % "
                     "(paper basis + constant, 0.1 s)"])
    c = r.get("c_eigenvalues", {})
    fits = c.get("fits", {})
    f1 = fits.get(fit_label("paper", DATA_PERIOD_S))
    if f1:
        c1 = f1[0]
        outside = (f", {c1['n_outside']} outside the unit circle (|λ| = {c1['spectral_radius']:.6g})"
                   if c1.get("n_outside") else "")
        rows.append(["(c) eigenvalues (paper basis, 1 ms)", "one zero, two close to one, one at one",
                     f"inverter 1: {c1['n_zero']} zero, {c1['n_near_one']} close to one, {c1['n_at_one']} at one"
                     f"{outside}"])
    for key in ("e_load_step", "f_line_switch", "g_comm_change"):
        if key in r:
            ex = r[key]["extra"]
            settling = _seconds(ex["koopman-dmpc"]["settling_tight_s"], ex["koopman-dmpc"].get("never_settled_tight", False))
            rows.append([f"({key[0]}) {key[2:]}", PAPER_CLAIMS[key[2:]],
                         f"Koopman-DMPC: settling to ±{TIGHT_BAND_FRAC * 100:g} % {settling}, final max |dev| "
                         f"{ex['koopman-dmpc']['final_max_dev_pct']:.3g} % (paper formulation "
                         f"{ex['koopman-dmpc-paper']['final_max_dev_pct']:.3g} %, droop "
                         f"{ex['droop']['final_max_dev_pct']:.3g} %)"])
    h = r.get("h_nmpc_compare", {})
    for pair, ratio in h.get("ratios", {}).items():
        nmpc, dmpc = pair.split("/")
        rows.append([f"(h) time per cycle, {dmpc} vs {nmpc}", "0.2098 s vs 0.5700 s (2.72x, fmincon)",
                     f"{h['stats'][dmpc]['cycle_median_s'] * 1e6:.3g} µs vs {h['stats'][nmpc]['cycle_median_s'] * 1e6:.3g} µs "
                     f"({ratio['cycle_median_s']:.3g}x; NMPC solver {h['stats'][nmpc]['solver']}, median per "
                     "inverter and step)"])
    i = r.get("i_horizon_sweep", {})
    if i:
        rows.append(["(i) best horizon", "H_p = 10", f"paper formulation {i['best_horizon'].get('paper')}, "
                     f"offset-free {i['best_horizon'].get('offset_free')}"])
    return rows


def write_report(path: Path, settings: ReproduceSettings, results: dict, sections: list[Section],
                 elapsed_s: float, *, plots: bool = True) -> Path:
    """Write ``report.md`` to ``path``: the heading, the summary and every section (without figure
    links when ``plots`` is False); returns ``path``."""
    from mg_envs import __version__

    s = settings
    lines = [
        f"# Reproduction of Toro et al., Koopman-based distributed voltage control (preset `{s.preset}`)", "",
        f"Generated by `mg-eval reproduce` (mg-envs {__version__}) on "
        f"{_dt.datetime.now().isoformat(timespec='seconds')} in {elapsed_s:.1f} s; physics `{s.physics}`, "
        f"seed {s.seed}. Every Koopman model was fitted afresh from simulated identification data in this run. "
        "All numbers are in `results.json`; per-step signals of the closed-loop runs in `runs/`.", "",
    ]
    if s.quick:
        lines += ["> **Quick mode**: fewer identification windows, shorter episodes and fewer horizons; the "
                  "numbers are not comparable with the paper's. Run without `--quick` for the reproduction.", ""]
    lines += ["## Summary", "", *summary_table(results), ""]
    for sec in sections:
        lines += [*sec.lines(plots=plots), ""]
    path.write_text("\n".join(lines) + "\n")
    return path

"""The controller comparison's Markdown (README and docs/results.md): time per step and
closed-loop cost of every controller in one process, from ``benchmarks/results_controllers.json``
(written by ``bench_controllers.py``); :mod:`benchmarks.update_docs` places it.
"""

from __future__ import annotations

import math

from benchmarks.docs_text import box_text as _box
from benchmarks.docs_text import held_to_text
from benchmarks.docs_text import weights_text as _weights

def _num(x, fmt: str = ".3g") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if x == "inf" or (isinstance(x, float) and math.isinf(x)):
        return "never"
    return format(float(x), fmt)


def _us(x) -> str:
    """A time in µs: three significant digits, whole microseconds from 100 µs on."""
    return _num(x, ".0f") if x is not None and abs(float(x)) >= 100 else _num(x)


def _pair(stats: dict) -> str:
    return f"{_us(stats['median_us'])} / {_us(stats['p99_us'])}" if stats.get("n") else "-"


def _span(values, fmt: str = ".0f") -> str:
    lo, hi = format(min(values), fmt), format(max(values), fmt)
    return lo if lo == hi else f"{lo}–{hi}"


def why_costs_differ(case: dict) -> str:
    """One generated paragraph: what the common cost charges and who is held to the box."""
    rows = {n: r for n, r in case["controllers"].items() if r["available"]}
    boxed = {n: r for n, r in rows.items() if (r.get("held_to") or {}).get("box_v") is not None}
    free = {n: r for n, r in rows.items() if n not in boxed}
    box, ref, cw = case["box_v"], case["v_ref_v"], case["cost_weights"]
    text = (f"Why the costs differ: every controller is charged one common cost ({_weights(cw)}, around "
            f"V_ref = {ref:.2f} V, no box); only the MPCs are held to the {_box(box)} box")
    if box[0] > ref or box[1] < ref:
        text += (f", which lies {'above' if box[0] > ref else 'below'} V_ref, so staying inside it is charged to "
                 "them as voltage error")
    mpc_w = next(iter(boxed.values()))["held_to"]["weights"] if boxed else None
    if mpc_w and (mpc_w["q"], mpc_w["r"], mpc_w["s"]) != (cw["q"], cw["r"], cw["s"]):
        shares = [100 * r["cost_terms"]["input"] / r["episode_cost"] for r in boxed.values() if r["episode_cost"]]
        text += f"; they minimise their own weights ({_weights(mpc_w)})"
        if shares:
            text += f", and under the common cost's weights their input moves are {_span(shares)} % of their cost"
    times = [r["time_outside_box_s"] for r in rows.values()]
    if all(t == 0 for t in times):
        return text + ". Every controller stays inside the box throughout, so the costs compare like for like on it."
    length = next(iter(rows.values()))["episode_s"]
    return (text + f". Seconds outside the box (any inverter more than {case['box_tol_v']:g} V past it, of "
            f"{_num(length)} s), not held to it: "
            + ", ".join(f"{n} {_num(r['time_outside_box_s'])}" for n, r in free.items())
            + "; held to it: " + ", ".join(f"{n} {_num(r['time_outside_box_s'])}" for n, r in boxed.items()) + ".")


def timing_markdown(bench: dict) -> list[str]:
    """The timing block's lines from a ``bench_controllers.py`` JSON dict."""
    m = bench["machine"]
    lines = [f"Generated from `benchmarks/results_controllers.json` ({bench['generated']}; {m['cpu']}, "
             f"{m['n_cpus']} CPUs, load average {bench['load_average_before'][0]} before and "
             f"{bench['load_average_after'][0]} after; {bench['wall_time_s']} s)."]
    if bench["quick"]:
        lines += ["", "> **Quick run**: a few steps to check that the benchmark runs, not a measurement."]
    crit = bench["competence_criteria"]
    tol = ", ".join(f"±{100 * v:g} % ({k})" for k, v in crit["settle_tol_frac"].items())
    repeats = bench["cases"][0]["repeats"]
    lines += ["", f"Times per control step in µs, median / p99 over every step of {repeats} "
              f"episode{'s' if repeats != 1 else ''}: *solver* as the local controller reports it, *cycle* one inverter's whole controller "
              "(where each inverter's controller runs separately), *fleet* `act()` for all five inverters (every "
              f"controller). *Competent*: {crit['settle_after_s']:g} s after each event every inverter within {tol} "
              f"of V_ref, inside {100 * (1 - crit['band_frac']):g}–{100 * (1 + crit['band_frac']):g} % V_ref "
              f"throughout, finite cost, at most {100 * crit['max_failure_frac']:g} % failed solves."]
    for case in bench["cases"]:
        box = _box(case["box_v"])
        lines += ["", f"**{case['scenario']}** (preset {case['preset']}, T_s = {case['control_period_s']:g} s, "
                  f"{case['steps_per_episode']} steps). *Held to*: what each controller optimises or obeys. "
                  f"*Episode cost*: the common cost ({_weights(case['cost_weights'])}), total = voltage + input + "
                  f"consensus terms. *Outside {box}*: seconds in which any inverter is more than "
                  f"{case['box_tol_v']:g} V outside the MPCs' box (`mg_envs.evaluation.metrics.time_outside_box_s`).", "",
                  "| controller | held to | solver (µs) | cycle per inverter (µs) | fleet act() (µs) "
                  f"| episode cost (V²) | RMS dev (%) | outside {box} (s) | settling (s) | competent |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in case["controllers"].items():
            if not r["available"]:
                lines.append(f"| {name} | {held_to_text(r.get('held_to'))} | not available: {r['unavailable']} "
                             "| | | | | | | |")
                continue
            competent = "yes" if r["competent"] else "no: " + "; ".join(r["reasons"])
            t = r["cost_terms"]
            cost = f"{_num(r['episode_cost'], '.4g')} = " + " + ".join(
                _num(t[k], ".0f" if abs(t[k]) >= 1000 else ".3g") for k in ("voltage", "input", "consensus"))
            lines.append(f"| {name} | {held_to_text(r['held_to'])} | {_pair(r['solver_per_inverter'])} | "
                         f"{_pair(r['cycle_per_inverter'])} | {_pair(r['fleet_act'])} | {cost} | "
                         f"{_num(r['v_rms_dev_pct'])} | {_num(r['time_outside_box_s'])} | "
                         f"{_num(r['settling_time_max_s'])} | {competent.replace('|', '/')} |")
        lines += ["", why_costs_differ(case)]
        sp = case["speedup"]
        paper = (f"paper: {sp['paper_nmpc_cycle_s']:.4f} s / {sp['paper_koopman_cycle_s']:.4f} s = "
                 f"{sp['paper_ratio']:.3g}x (fmincon, per cycle)")
        if sp.get("fastest_competent_nmpc"):
            lines += ["", f"Speed-up: the fastest competent NMPC, `{sp['fastest_competent_nmpc']}`, takes "
                      f"{_num(sp['cycle_per_inverter_ratio'])}x Koopman-DMPC's time per inverter cycle (solver "
                      f"{_num(sp['solver_per_inverter_ratio'])}x, fleet act() {_num(sp['fleet_act_ratio'])}x); "
                      f"{paper}."]
        else:
            lines += ["", f"No competent NMPC on this case, so no speed-up is stated; {paper}."]
    return lines

"""The generated blocks of docs/baselines.md, written from ``benchmarks/results_baselines.json``.

``benchmarks/make_baseline_figures.py --out benchmarks/results_baselines.json`` computes the
results; this module turns them into the page's blocks (keys in :data:`BLOCKS`), each between
``<!-- generated:KEY -->`` and ``<!-- /generated -->``. It imports nothing of the package, so
``benchmarks/update_docs.py --check`` reads the results file and nothing else (run with the
repository root on ``sys.path``). Every figure of a
block comes from the file; the page's own prose around the blocks carries none.
"""

from __future__ import annotations

from benchmarks.docs_text import held_to_text

#: block keys of docs/baselines.md, in page order
BLOCKS = ("baselines-rank", "baselines-validation", "baselines-closed-loop", "baselines-locality",
          "baselines-exchange", "baselines-consensus", "baselines-droop", "baselines-nmpc")
SOURCE = "benchmarks/results_baselines.json"
#: the lifting functions of the observable sets (definitions, not results)
PSI = {"paper": "[V_i, V̄, V_i − V̄, (V_i − V̄)²] (the paper's exact set)", "paper+const": "paper + [1]",
       "rich": "paper + [1, (V_i − V̄)³]"}


def _g(x, digits: int = 3) -> str:
    """``x`` with ``digits`` significant digits (whole numbers from 10**digits on)."""
    x = float(x)
    return f"{x:.{digits}g}" if abs(x) < 10 ** digits else f"{x:,.0f}"


def _span(values, fmt=None) -> str:
    """"a–b" of the values (one value when both ends print alike)."""
    fmt = fmt or _g
    lo, hi = fmt(min(values)), fmt(max(values))
    return lo if lo == hi else f"{lo}–{hi}"


def _pct_span(values) -> str:
    return _span(values, lambda x: f"{x:.2g}")


def _header(res: dict, what: str, load: tuple | None = None) -> str:
    la = load or (res["load_average_start"], res["load_average_end"])
    quick = " **Quick run**: a check that the script runs, not the page's numbers." if res.get("quick") else ""
    return (f"Generated from `{SOURCE}` (`benchmarks/make_baseline_figures.py`, {res['generated']}; "
            f"{res['machine']['cpu']}, {res['machine']['n_cpus']} CPUs, load average {la[0][0]:g} before and "
            f"{la[1][0]:g} after): {what}.{quick}")


# --- section 1 ----------------------------------------------------------------------------------

def rank(res: dict) -> list[str]:
    lines = ["| name | Ψ | n_lift | numerical rank of Ψ(X) | shipped |", "|---|---|---|---|---|"]
    for r in res["rank"]:
        name = f"`{r['observables']}`" + (" (**default**)" if r["observables"] == "paper+const" else "")
        lines.append(f"| {name} | {PSI.get(r['observables'], '')} | {r['n_lift']} | "
                     f"{', '.join(map(str, r['ranks']))} | {'yes' if r['shipped'] else 'no'} |")
    return lines


# --- section 2 ----------------------------------------------------------------------------------

def validation(res: dict) -> list[str]:
    v = res["validation"]
    h = f"{v['horizon_s']:g} s"
    lines = [f"From the shipped bundles' validation blocks (`{SOURCE}`, `validation`).", "",
             f"| preset | observables | inverter | one-step RMSE (V) | one-step max (%) | mean error at {h} (%) | "
             f"worst error within {h} (%) | spectral radius |", "|---|---|---|---|---|---|---|---|"]
    for r in v["rows"]:
        lines.append(f"| {r['preset']} | {r['observables']} | {r['agent']} | {r['one_step_rmse_v']:.4f} | "
                     f"{r['one_step_max_rel_pct']:.3f} | {r['multi_step_mean_rel_pct_at_horizon']:.4f} | "
                     f"{r['multi_step_max_rel_pct']:.3f} | {r['spectral_radius']:.6f} |")

    def rows(obs, preset=None):
        return [r for r in v["rows"] if r["observables"] == obs and (preset is None or r["preset"] == preset)]

    const = {p: rows("paper+const", p) for p in ("paper", "stressed")}
    exact = rows("paper")
    lines += ["", f"- **paper+const**: mean error after {h} at most "
              + " and ".join(f"{max(r['multi_step_mean_rel_pct_at_horizon'] for r in rs):.2g} % ({p} preset)"
                             for p, rs in const.items())
              + "; the worst single start "
              + " and ".join(f"{max(r['multi_step_max_rel_pct'] for r in rs):.2g} % ({p})" for p, rs in const.items())
              + f". Spectral radius 1 to {max(abs(r['spectral_radius'] - 1) for r in rows('paper+const')):.0e}; "
              f"largest imaginary part of an eigenvalue {max(r['max_abs_imag_eig'] for r in rows('paper+const')):.1g}; "
              f"smallest modulus at most {max(r['smallest_abs_eig'] for r in rows('paper+const')):.1g}; the largest "
              "modulus below 1 "
              + " and ".join(f"{_span([r['second_largest_abs_eig'] for r in rs], lambda x: f'{x:.3f}')} ({p})"
                             for p, rs in const.items()) + ".",
              f"- **paper** (the exact set): spectral radius {_span([r['spectral_radius'] for r in exact], lambda x: f'{x:.4f}')} "
              f"on every inverter of both presets; one-step RMSE {_span([r['one_step_rmse_v'] for r in exact], lambda x: f'{x:.2g}')} V."]
    return lines


# --- section 4 ----------------------------------------------------------------------------------

def closed_loop(res: dict) -> list[str]:
    c = res["closed_loop"]
    after, episode = c["worst_dev_pct_5s_after_event"], c["worst_dev_pct_over_episode"]
    presets = list(next(iter(after.values())))
    scenarios = list(next(iter(after.values()))[presets[0]])
    lines = [_header(res, f"worst |V − V_ref| / V_ref in % over the inverters 5 s after the event "
                          f"(t = {c['check_t_s']:g} s); shipped paper+const models, seed 0"), "",
             "| policy | held to | " + " | ".join(f"{p}: {s}" for p in presets for s in scenarios) + " |",
             "|---|---|" + "---|" * (len(presets) * len(scenarios))]
    for name in c["policies"]:
        lines.append(f"| {name} | {held_to_text(c['held_to'][name])} | "
                     + " | ".join(f"{after[name][p][s]:.3f}" for p in presets for s in scenarios) + " |")

    def ratio(h, p):
        return [after[f"koopman-dmpc paper, H_p = {h}"][p][s] / after[f"koopman-dmpc offset_free, H_p = {h}"][p][s]
                for s in scenarios]

    of3, of10 = "koopman-dmpc offset_free, H_p = 3", "koopman-dmpc offset_free, H_p = 10"
    band = 100 * c["band_frac"]
    inside = all(episode[n][p][s] <= band for n in c["policies"] if n.startswith("koopman") for p in presets
                 for s in scenarios)
    better10 = sum(after[of10][p][s] < after[of3][p][s] for p in presets for s in scenarios)
    mpcs = [n for n in c["policies"] if n.startswith("koopman")]
    kq0 = sum(after["consensus (k_q = 0)"][p][s] < min(after[n][p][s] for n in mpcs) for p in presets for s in scenarios)
    n_cases = len(presets) * len(scenarios)
    lines += ["", "- paper / offset_free, 5 s after the event: "
              + "; ".join(f"H_p = {h}: {_span(ratio(h, 'paper'), lambda x: f'{x:.0f}')} times (paper preset), "
                          f"{_span(ratio(h, 'stressed'), lambda x: f'{x:.0f}')} times (stressed)" for h in (3, 10)) + ".",
              f"- Stressed preset, paper formulation against droop: "
              f"{_pct_span([after[f'koopman-dmpc paper, H_p = {h}']['stressed'][s] for h in (3, 10) for s in scenarios])} % "
              f"against {_pct_span([after['droop']['stressed'][s] for s in scenarios])} %.",
              f"- offset_free, H_p = 3, worst over the whole episode: "
              + "; ".join(f"{p} " + " / ".join(f"{episode[of3][p][s]:.2f}" for s in scenarios) + " % "
                          f"({' / '.join(scenarios)})" for p in presets)
              + f". Every Koopman-DMPC run stays inside {100 - band:g}–{100 + band:g} % V_ref: "
              f"{'yes' if inside else 'no'}.",
              "- The offset left on the stressed preset by offset_free: "
              + ", ".join(f"{_pct_span([after[n]['stressed'][s] for s in scenarios])} % at H_p = {h}"
                          for h, n in ((3, of3), (10, of10))) + ".",
              f"- H_p = 10 ends closer to V_ref than H_p = 3 (offset_free) in {better10} of {n_cases} cases; consensus "
              f"with k_q = 0 ends closer than every Koopman-DMPC in {kq0} of {n_cases}."]
    return lines


# --- section 5 ----------------------------------------------------------------------------------

def locality(res: dict) -> list[str]:
    loc = res["locality"]
    out = [f"Measured with that test's forgery ({loc['scenario']}, {loc['preset']} preset, {loc['agent']}, whose "
           f"non-neighbours' observations ({', '.join(loc['forged'])}) are forged):", ""]
    for r in loc["rows"]:
        what = ("the action never changes" if r["first_change_step"] is None else
                f"it changes from step {r['first_change_step']} on (largest change of the normalised action "
                f"{r['max_abs_action_change']:.1e} over {r['steps']} steps)")
        out.append(f"- exchange_rounds = {r['exchange_rounds']}: {what}.")
    return out


def exchange(res: dict) -> list[str]:
    x = res["exchange"]
    rows = x["rows"]
    lines = [_header(res, f"offset-free Koopman-DMPC held to {held_to_text(x['held_to'])}, shipped paper+const "
                          f"models, seed 0; the cycle is the whole local controller per inverter and step, the "
                          f"rounds' re-solves included, median over {x['timing_repeats']} identical episodes; the "
                          "exchange is in-process and costs no communication time",
                     (x["load_average_before"], x["load_average_after"])), "",
             "| preset | scenario | exchange_rounds | worst \\|V − V_ref\\| / V_ref at the end (%) | RMS consensus error (V) "
             "| worst over the episode (%) | cycle median (µs) | failures |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['preset']} | {r['scenario']} | {r['exchange_rounds']} | {r['final_dev_pct']:.4f} | "
                     f"{r['consensus_err_rms_v']:.4f} | {r['episode_worst_dev_pct']:.3f} | "
                     f"{r['cycle_median_us']:.0f} | {r['failures']} |")
    lines.append("")
    by = {(r["preset"], r["scenario"], r["exchange_rounds"]): r for r in rows}
    for preset, sc in dict.fromkeys((r["preset"], r["scenario"]) for r in rows):
        r0, r1, r2 = (by.get((preset, sc, k)) for k in (0, 1, 2))
        if r0 is None or r1 is None:
            continue
        better = (r1["final_dev_pct"] < r0["final_dev_pct"], r1["consensus_err_rms_v"] < r0["consensus_err_rms_v"])
        verdict = "helps" if all(better) else "does not help" if not any(better) else "helps in part"
        change = 100 * (r1["consensus_err_rms_v"] / r0["consensus_err_rms_v"] - 1)
        text = (f"- **{preset}, {sc}**: one round {verdict}: final deviation {r0['final_dev_pct']:.3f} → "
                f"{r1['final_dev_pct']:.3f} %, consensus error {r0['consensus_err_rms_v']:.3f} → "
                f"{r1['consensus_err_rms_v']:.3f} V ({change:+.0f} %)")
        if r2 is not None:
            text += f"; two rounds: {r2['final_dev_pct']:.3f} %, {r2['consensus_err_rms_v']:.3f} V"
        lines.append(text + ".")
    worst = {k: [r["episode_worst_dev_pct"] for r in rows if r["exchange_rounds"] == k] for k in (0, 1, 2)}
    lines.append(f"- Worst deviation over the episode: {_pct_span(worst[0])} % without exchange, "
                 f"{_pct_span(worst[1])} % with one round, {_pct_span(worst[2])} % with two; solver failures "
                 f"{sum(r['failures'] for r in rows)}; every voltage inside the band: "
                 f"{'yes' if not any(r['left_band'] for r in rows) else 'no'}.")
    cyc = {k: [r["cycle_median_us"] for r in rows if r["exchange_rounds"] == k] for k in (0, 1, 2)}
    lines.append(f"- Cycle, median per inverter and step: {_span(cyc[0], lambda v: f'{v:.0f}')} µs without exchange, "
                 f"{_span(cyc[1], lambda v: f'{v:.0f}')} µs with one round, {_span(cyc[2], lambda v: f'{v:.0f}')} µs "
                 "with two (the spread over the four cases of the table).")
    return lines


# --- sections 6 and 7 ---------------------------------------------------------------------------

def consensus(res: dict) -> list[str]:
    c = res["consensus"]
    k0 = c["k_q0"]
    lines = [_header(res, f"consensus with k_v = {c['k_v']:g} 1/s on load_step, longer runs"), ""]
    lines.append("- **k_q = 0**, worst |V_i − V_ref|: "
                 + "; ".join(f"{p}: " + ", ".join(f"{e['worst_abs_dev_v']:.1e} V at t = {e['t_s']:g} s" for e in rows)
                             for p, rows in k0.items()) + ".")
    k5 = c["k_q05"]
    lines.append(f"- **k_q = {c['k_q']:g}**, after {c['long_run_s']:g} s: |mean(V − V_ref)| "
                 + ", ".join(f"{r['abs_mean_dev_v']:.0e} V ({p})" for p, r in k5.items())
                 + "; single voltages up to " + ", ".join(f"{r['max_abs_dev_v']:.2g} V ({p})" for p, r in k5.items())
                 + f" off V_ref; the sharing error (`mg_envs.evaluation.metrics.q_sharing_error`, last {c['sharing_window_s']:g} s) "
                 + ", ".join(f"{r['sharing_err_kq0_v']:.3g} V → {r['sharing_err_kq05_v']:.3g} V ({p})"
                             for p, r in k5.items()) + " from k_q = 0 to k_q = 0.5.")
    lines.append("- Largest |u| in these runs: " + ", ".join(f"{u:.2g} V ({p})" for p, u in c["largest_u_v"].items())
                 + f"; u_max = {c['u_max_v']:.3g} V"
                 + (", so no input saturates." if max(c["largest_u_v"].values()) < c["u_max_v"] else "."))
    return lines


def droop(res: dict) -> list[str]:
    d = res["closed_loop"]["droop"]
    band = 100 * res["closed_loop"]["band_frac"]
    parts = []
    for preset, by in d.items():
        r = by["load_step"]
        parts.append(f"{preset} preset {r['final_min_pct']:+.2f} to {r['final_max_pct']:+.2f} % "
                     f"(farthest from V_ref: {r['final_worst_agent']})")
    ls = d["stressed"]["line_switch"]
    worst = ls["before_event_min_pct"] if abs(ls["before_event_min_pct"]) > abs(ls["before_event_max_pct"]) \
        else ls["before_event_max_pct"]
    return [_header(res, "droop alone (u = 0), shipped presets, seed 0"), "",
            f"(V − V_ref) / V_ref of every inverter at the end of load_step, all loads on: {'; '.join(parts)}. "
            f"While line_switch has its lines open (t = 1–5 s), the stressed preset reaches {worst:+.2f} % "
            f"({ls['before_event_worst_agent']})"
            + (f", outside the {100 - band:g}–{100 + band:g} % V_ref band." if abs(worst) > band else ".")]


# --- section 8 ----------------------------------------------------------------------------------

def nmpc(res: dict) -> list[str]:
    n = res["nmpc"]
    rows = n["rows"]
    lines = [_header(res, "seed 0, physics phasor; solver times per inverter and step, so on a shared machine "
                          "only their ratios mean much (the controlled timing comparison is "
                          "`benchmarks/bench_controllers.py`'s, in the README and docs/results.md)",
                     (n["load_average_before"], n["load_average_after"])), "",
             "| scenario | preset | policy | held to | worst dev. at the end (%) | max dev. (%) | RMS dev. (%) "
             "| episode cost (V²) | solver median (µs) | failures |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        label = f"{r['policy']} ({r['solver']})" if r["policy"] == "nmpc" else r["policy"]
        solve = "-" if r["solver_median_us"] is None else f"{r['solver_median_us']:.0f}"
        lines.append(f"| {r['scenario']} | {r['preset']} | {label} | {held_to_text(r['held_to'])} | "
                     f"{r['final_dev_pct']:.3f} | {r['max_dev_pct']:.2f} | {r['rms_dev_pct']:.3f} | "
                     f"{r['episode_cost']:.1f} | {solve} | {r['failures']} |")
    by = {(r["scenario"], r["preset"], r["policy"]): r for r in rows}
    lines.append("")
    d, m = by.get(("load_step", "stressed", "koopman-dmpc")), by.get(("load_step", "stressed", "nmpc"))
    if d and m:
        lines.append(f"- Stressed load step, nmpc against koopman-dmpc: RMS {m['rms_dev_pct']:.3f} % against "
                     f"{d['rms_dev_pct']:.3f} %, episode cost {m['episode_cost']:.1f} against {d['episode_cost']:.1f}, "
                     f"worst deviation at the end {m['final_dev_pct']:.2f} % against {d['final_dev_pct']:.2f} %.")
    solvers = [r for r in rows if r["policy"] == "nmpc" or r["policy"].startswith("nmpc-") and r["policy"] != "nmpc-paper"]
    spread = {}
    for r in solvers:
        spread.setdefault((r["scenario"], r["preset"]), []).append(r["episode_cost"])
    if any(len(v) > 1 for v in spread.values()):
        lines.append("- The NMPC solvers' episode costs differ by at most "
                     f"{_g(max(max(v) - min(v) for v in spread.values()), 2)} V² within a case.")
    sqp = {(r["scenario"], r["preset"]): r["solver_median_us"] for r in rows if r["policy"] == "nmpc"}
    hs = {(r["scenario"], r["preset"]): r["held_to"]["horizon"] for r in rows if r["policy"] == "nmpc"}
    others = [f"{r['policy']} {_g(r['solver_median_us'])} µs ({r['scenario']}, {r['preset']})"
              for r in rows if r["policy"] in ("nmpc-ipopt", "nmpc-slsqp") and r["solver_median_us"]]
    lines.append("- Solver median of the default NMPC: " + ", ".join(
        f"{us:.0f} µs at H_p = {hs[k]} ({k[0]}, {k[1]})" for k, us in sqp.items() if us is not None)
        + (f"; the other solvers: {', '.join(others)}" if others else "") + ".")
    paper = [(k, r) for k, r in by.items() if k[2].endswith("-paper")]
    if paper:
        lines.append("- The paper formulations end at " + ", ".join(
            f"{r['final_dev_pct']:.2f} % ({k[2]}, {k[1]})" for k, r in paper) + ".")
    cmp_ = [r for r in rows if r["scenario"] == "nmpc_compare"]
    if cmp_:
        box = next((r["held_to"]["box_v"] for r in cmp_ if r["held_to"].get("box_v")), None)
        mpc_v = [v for r in cmp_ if r["policy"] != "droop" for v in (r["final_v_min_v"], r["final_v_max_v"])]
        dr = next((r for r in cmp_ if r["policy"] == "droop"), None)
        text = (f"- nmpc_compare (box {box[0]:g}–{box[1]:g} V, V_ref = {cmp_[0]['v_ref_v']:.2f} V): every NMPC ends at "
                f"{_span(mpc_v, lambda v: f'{v:.2f}')} V")
        if dr:
            text += f", droop alone at {dr['final_v_min_v']:.2f}–{dr['final_v_max_v']:.2f} V"
        lines.append(text + ".")
    return lines


def blocks(res: dict) -> dict[str, list[str]]:
    """Every block's lines, by key (:data:`BLOCKS`)."""
    return {"baselines-rank": rank(res), "baselines-validation": validation(res),
            "baselines-closed-loop": closed_loop(res), "baselines-locality": locality(res),
            "baselines-exchange": exchange(res), "baselines-consensus": consensus(res),
            "baselines-droop": droop(res), "baselines-nmpc": nmpc(res)}

"""Items (e)-(i) of the paper report, computed: the closed-loop scenarios, Koopman-DMPC vs NMPC,
and the horizon sweep.

Each ``item_*`` function runs its episodes with the freshly fitted models, writes their per-step
signals, draws its figure (:mod:`baselines.reports.plots`), stores its numbers in ``ctx.results``
and returns the facts its text needs (:mod:`baselines.reports.paper_text` writes that text).
"""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np

from baselines.droop import droop_policy
from baselines.koopman_dmpc import EXCHANGE_ROUNDS, koopman_dmpc_policy
from baselines.nmpc import nmpc_policy
from baselines.reports.paper_run import RunContext
from baselines.reports.settings import HORIZON_TIE_FRAC, NMPC_PAIRS, SCENARIO_KEYS, TIGHT_BAND_FRAC

NMPC_SOLVER_NAMES = {"sqp": "CasADi sqpmethod", "ipopt": "CasADi IPOPT", "slsqp": "SciPy SLSQP"}


def after_event_stats(traj, window_s: float = 1.0) -> dict:
    """Largest voltage change within ``window_s`` after the first event after t = 0, and the final error."""
    from mg_envs.evaluation.metrics import settling_times_s

    ref = traj.v_ref_v
    out = {"final_max_dev_pct": float(np.max(np.abs(traj.v[-1] - ref) / ref) * 100.0)}
    times = traj.event_times_s
    # the paper preset's deviations stay inside the metrics' +-0.5 % band, so also a tighter one
    tight = settling_times_s(traj.t_s[1:], traj.v[1:], ref, times, tol_frac=TIGHT_BAND_FRAC)
    out["settling_tight_s"] = float(np.max(tight)) if tight.size else math.nan
    # JSON writes an infinite settling time as null (as NaN): the flag keeps "never" apart
    out["never_settled_tight"] = bool(np.isposinf(tight).any())
    if times:
        te = times[0]
        k0 = int(np.searchsorted(traj.t_s, te - 1e-9))
        k1 = int(np.searchsorted(traj.t_s, te + window_s + 1e-9))
        seg = traj.v[k0:k1]
        out["max_change_1s_after_event_v"] = float(np.max(np.abs(seg - traj.v[k0]))) if len(seg) else math.nan
    return out


def item_scenario(ctx: RunContext, scenario: str, bundle) -> dict:
    """(e), (f), (g): Koopman-DMPC in both formulations and droop on ``scenario``."""
    from mg_envs.evaluation.plots import plot_trajectory

    key = SCENARIO_KEYS[scenario]
    s = ctx.settings
    trajs = {
        "koopman-dmpc": ctx.rollout(koopman_dmpc_policy(bundle), scenario, s.scenario_cycles),
        "koopman-dmpc-paper": ctx.rollout(koopman_dmpc_policy(bundle, formulation="paper"), scenario,
                                          s.scenario_cycles),
        "droop": ctx.rollout(droop_policy(), scenario, s.scenario_cycles),
    }
    metrics = {name: tr.metrics() for name, tr in trajs.items()}
    extra = {name: after_event_stats(tr) for name, tr in trajs.items()}
    files = {name: ctx.save_run(tr, f"{key}_{scenario}_{name}") for name, tr in trajs.items()}
    path, rel = ctx.fig(f"{key}_{scenario}.png")
    ctx.plot(plot_trajectory, trajs["koopman-dmpc"], path, reference=trajs["droop"],
             title=f"{scenario} ({s.preset}): Koopman-DMPC (solid) vs droop (dashed)")
    ctx.results[f"{key}_{scenario}"] = {"metrics": metrics, "extra": extra, "signals": files}
    return {"scenario": scenario, "metrics": metrics, "extra": extra, "signals": files,
            "duration_s": float(trajs["droop"].t_s[-1]), "preset": s.preset, "physics": s.physics, "figure": rel}


def finite_stats(times_s) -> dict:
    """Median and p99 (s) of the finite entries of a timing array (NaN: not reported)."""
    x = np.asarray([] if times_s is None else times_s, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median_s": math.nan, "p99_s": math.nan}
    return {"median_s": float(np.median(x)), "p99_s": float(np.percentile(x, 99))}


def item_nmpc(ctx: RunContext, bundle, nmpc_dt: float) -> dict:
    """(h): the matched pairs of :data:`~baselines.reports.settings.NMPC_PAIRS` and
    ``koopman-dmpc-exchange`` on ``nmpc_compare``; a controller that fails is noted, not fatal."""
    from baselines.reports.plots import plot_mpc_comparison
    from mg_envs.scenarios import load_scenario

    s = ctx.settings
    sc = load_scenario("nmpc_compare")
    # every MPC reads the scenario's controller block itself (baselines.mpc_settings)
    makers = {
        "koopman-dmpc": lambda: koopman_dmpc_policy(bundle, formulation="offset_free"),
        "koopman-dmpc-paper": lambda: koopman_dmpc_policy(bundle, formulation="paper"),
        "koopman-dmpc-exchange": lambda: koopman_dmpc_policy(bundle, formulation="offset_free",
                                                             exchange_rounds=EXCHANGE_ROUNDS),
        "nmpc": lambda: nmpc_policy(),
        "nmpc-paper": lambda: nmpc_policy(formulation="paper"),
    }
    trajs, notes, solvers, held = {}, [], {}, {}
    for name, make in makers.items():
        try:
            policy = make()
            trajs[name] = ctx.rollout(policy, sc, s.nmpc_cycles, progress=name.startswith("nmpc"))
        except Exception as exc:  # noqa: BLE001 - report a failing baseline, keep the rest of the report
            notes.append(f"{name} failed: {type(exc).__name__}: {exc}")
            continue
        solvers[name] = "OSQP (condensed QP)" if name.startswith("koopman") else NMPC_SOLVER_NAMES.get(
            policy.solver, policy.solver)
        held[name] = asdict(policy.locals[0].settings)  # what it was held to (inverter 1; the block's, for all)
    stats = {}
    for name, tr in trajs.items():
        m = tr.metrics()
        solver, cycle = finite_stats(tr.solver_time_s), finite_stats(tr.cycle_time_s)
        fleet = finite_stats(getattr(tr, "act_time_fleet_s", None))
        stats[name] = {
            "solver": solvers[name],
            "solver_median_s": solver["median_s"], "solver_p99_s": solver["p99_s"],
            "cycle_median_s": cycle["median_s"], "cycle_p99_s": cycle["p99_s"],
            "fleet_act_median_s": fleet["median_s"],
            "episode_cost": m["episode_cost"], "v_rms_dev_pct": m["v_rms_dev_pct"],
            "v1_final_v": float(tr.v[-1, 0]), "v_final_range_v": [float(tr.v[-1].min()), float(tr.v[-1].max())],
            "u_final_v": tr.u[-1].tolist(), "metrics": m,
            "signals": ctx.save_run(tr, f"h_nmpc_compare_{name}"),
        }
    ratios = {}
    for dmpc, nmpc in NMPC_PAIRS:
        if dmpc in stats and nmpc in stats:
            ratios[f"{nmpc}/{dmpc}"] = {what: stats[nmpc][what] / stats[dmpc][what]
                                       for what in ("cycle_median_s", "solver_median_s", "fleet_act_median_s")}
    first = next(iter(trajs.values()), None)
    block = dict(sc.controller)
    horizon = next(iter(held.values()))["horizon"] if held else block.get("horizon")
    kw = {k: v for k, v in block.items() if k != "horizon"}
    ctx.results["h_nmpc_compare"] = {"horizon": horizon, "settings": kw, "held_to": held, "control_period_s": nmpc_dt,
                                     "steps": int(first.actions.shape[0]) if first is not None else 0,
                                     "pairs": [list(p) for p in NMPC_PAIRS], "stats": stats, "ratios": ratios,
                                     "notes": notes}
    path, rel = ctx.fig("h_koopman_vs_nmpc.png")
    box = (kw.get("v_min_v"), kw.get("v_max_v")) if "v_min_v" in kw and "v_max_v" in kw else None
    if trajs:
        ctx.plot(plot_mpc_comparison, trajs, path, box_v=box,
                 title=f"nmpc_compare ({s.preset}): MPC signals u_i and inverter 1's voltage")
    return {"control_period_s": nmpc_dt, "labels": list(trajs), "held": held, "stats": stats, "ratios": ratios,
            "notes": notes, "horizon": horizon, "settings": kw,
            "duration_s": first.t_s[-1] if first is not None else 0,
            "v_ref_v": float(first.v_ref_v[0]) if first is not None else math.nan,
            "figure": rel if trajs else None}


def item_horizons(ctx: RunContext, bundle) -> dict:
    """(i): Koopman-DMPC in both formulations on ``load_step`` for every horizon of the settings."""
    from baselines.reports.plots import plot_horizon_sweep

    s = ctx.settings
    scenario = "load_step"
    sweeps: dict[str, dict[int, object]] = {}
    rows, numbers = [], {}
    jobs = [(form, h) for form in ("paper", "offset_free") for h in s.horizons]
    for form, h in ctx.bar(jobs, "horizon sweep"):
        tr = ctx.rollout(koopman_dmpc_policy(bundle, horizon=h, formulation=form), scenario, s.scenario_cycles)
        label = "paper formulation (R u^2)" if form == "paper" else "offset-free formulation (default)"
        sweeps.setdefault(label, {})[h] = tr
        m = tr.metrics()
        ref = float(tr.v_ref_v[0])
        last = tr.t_s >= tr.t_s[-1] - 1.0 + 1e-9
        final_err = float(np.mean(np.abs(tr.v[last, 0] - ref)) / ref * 100.0)
        numbers.setdefault(form, {})[h] = {"v1_final_err_pct": final_err, "v_rms_dev_pct": m["v_rms_dev_pct"],
                                           "settling_time_max_s": m["settling_time_max_s"],
                                           "cycle_median_s": m["cycle_time_per_inverter_us_median"] * 1e-6}
        rows.append([label, h, final_err, m["v_rms_dev_pct"], m["settling_time_max_s"],
                     m["cycle_time_per_inverter_us_median"] * 1e-6])
    # differences between long horizons are tiny: the best is the shortest horizon within
    # HORIZON_TIE_FRAC of the smallest error
    best = {}
    for form, by_h in numbers.items():
        smallest = min(v["v1_final_err_pct"] for v in by_h.values())
        best[form] = min(h for h, v in by_h.items() if v["v1_final_err_pct"] <= smallest * (1 + HORIZON_TIE_FRAC))
    ctx.results["i_horizon_sweep"] = {"scenario": scenario, "by_formulation": numbers, "best_horizon": best}
    path, rel = ctx.fig("i_horizon_sweep.png")
    ctx.plot(plot_horizon_sweep, sweeps, path,
             title=f"{scenario} ({s.preset}): voltage of inverter 1 for different H_p")
    return {"scenario": scenario, "horizons": list(s.horizons), "best": best, "rows": rows, "preset": s.preset,
            "figure": rel}

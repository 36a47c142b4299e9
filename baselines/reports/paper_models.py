"""Items (a)-(d) of the paper report, computed: identification data, the Koopman fits, their
eigenvalues and their prediction error.

:func:`identify_models` collects the identification data from the simulator and fits every
Koopman model the report uses; each ``item_*`` function then computes one item, draws its figure
(:mod:`baselines.reports.plots`), stores its numbers in ``ctx.results`` and returns the facts its
text needs (:mod:`baselines.reports.paper_text` writes that text).
"""

from __future__ import annotations

import numpy as np

from baselines.identification import collect_identification_data
from baselines.koopman import EXCITATION_V, identify
from baselines.reports.paper_run import RunContext
from baselines.reports.settings import (
    CLOSED_LOOP_PERIOD_S, DATA_PERIOD_S, EIG_NEAR_ONE, EIG_ONE, EIG_UNIT_TOL, EIG_ZERO, PAPER, fit_label,
)


def identify_models(ctx: RunContext):
    """(data, bundles, amplitude, nmpc period): the identification data and one Koopman bundle
    per (observables, T_s) the report uses, keyed by that pair."""
    from mg_envs.scenarios import load_scenario

    s = ctx.settings
    amp = EXCITATION_V.get(s.preset, 1.0)
    data = collect_identification_data(s.preset, s.physics, seed=s.seed, n_windows=s.n_windows,
                                       amplitude_v=amp, progress=ctx.progress)
    fits = [("paper", CLOSED_LOOP_PERIOD_S), ("paper+const", CLOSED_LOOP_PERIOD_S),
            ("paper", DATA_PERIOD_S), ("paper+const", DATA_PERIOD_S)]
    nmpc_dt = load_scenario("nmpc_compare").control_period_s
    if all(abs(nmpc_dt - dt) > 1e-12 for _, dt in fits):
        fits.append(("paper+const", nmpc_dt))
    bundles = {}
    for obs, dt in ctx.bar(fits, "Koopman fits"):
        bundles[(obs, dt)] = identify(s.preset, obs, physics=s.physics, control_period_s=dt, seed=s.seed,
                                      excitation_v=amp, data=data)
    return data, bundles, amp, nmpc_dt


def item_identification(ctx: RunContext, data, amp: float) -> dict:
    """(a): the data set's size, sampling and ranges; the figure of inverter 1's windows."""
    from baselines.reports.plots import plot_identification
    from mg_envs.scenarios import load_scenario

    sc = load_scenario("identification")
    path, rel = ctx.fig("a_identification_inverter1.png")
    ctx.plot(plot_identification, data, path, inverter=0)
    n_val = data.n_windows - data.resample(CLOSED_LOOP_PERIOD_S).split(0.25)[0].n_windows
    v1 = data.v[:, :, 0]
    numbers = {"n_windows": data.n_windows, "n_fit": data.n_windows - n_val, "n_validation": n_val,
               "window_s": sc.duration_s, "sampling_s": data.dt_s, "input_range_v": [-amp, amp],
               "hold_s": sc.excitation.hold_s if sc.excitation else None,
               "v1_range_v": [float(v1.min()), float(v1.max())]}
    ctx.results["a_identification"] = numbers
    return {**numbers, "figure": rel}


def held_out_window(data, dt: float):
    """The validation part of ``data`` resampled at ``dt`` (the last quarter of the windows)."""
    return data.resample(dt).split(0.25)[1]


def open_loop(models, val, window: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, measured V (T+1, n), predicted V (T+1, n)) of an open-loop run on one validation window."""
    xs_all = [val.local(i) for i in range(len(models))]
    t = np.arange(val.v.shape[1]) * val.dt_s
    measured = val.v[window]
    pred = np.empty_like(measured)
    for i, model in enumerate(models):
        xs, us = xs_all[i]
        pred[:, i] = model.simulate(xs[window][0], us[window])[:, 0]
    return t, measured, pred


def item_fit(ctx: RunContext, data, bundles) -> dict:
    """(b): one-step and open-loop RMSE per inverter of both bases at the controller's T_s."""
    from baselines.reports.plots import plot_koopman_fit

    dt = CLOSED_LOOP_PERIOD_S
    val = held_out_window(data, dt)
    preds, rmse = {}, {}
    t = measured = None
    for obs in ("paper", "paper+const"):
        b = bundles[(obs, dt)]
        t, measured, pred = open_loop(b.models, val)
        preds[fit_label(obs, dt)] = pred
        with np.errstate(over="ignore", invalid="ignore"):
            rmse[obs] = np.sqrt(np.mean((pred - measured) ** 2, axis=0))
    path, rel = ctx.fig("b_koopman_fit_per_inverter.png")
    ctx.plot(plot_koopman_fit, t, measured, preds, path,
             title=f"Koopman open-loop prediction vs measurement, held-out window 1 ({ctx.settings.preset})")
    rows, numbers = [], []
    n_inv = measured.shape[1]
    for i in range(n_inv):
        row = [f"inverter_{i + 1}"]
        entry = {"agent": f"inverter_{i + 1}"}
        for obs in ("paper", "paper+const"):
            inv = bundles[(obs, dt)].validation["inverters"][i]
            row += [inv["one_step_rmse_v"], float(rmse[obs][i])]
            entry[obs] = {"one_step_rmse_v": inv["one_step_rmse_v"], "open_loop_window_rmse_v": float(rmse[obs][i])}
        rows.append(row)
        numbers.append(entry)
    ctx.results["b_fit"] = {"control_period_s": dt, "inverters": numbers}
    return {"control_period_s": dt, "rows": rows, "figure": rel}


def classify_eigenvalues(lam: np.ndarray) -> dict:
    """Counts of zero, close-to-one, at-one and outside-the-unit-circle eigenvalues (tolerances
    :data:`~baselines.reports.settings.EIG_ZERO`, ``EIG_NEAR_ONE``, ``EIG_ONE``, ``EIG_UNIT_TOL``),
    and the moduli."""
    mod = np.abs(lam)
    outside = mod > 1.0 + EIG_UNIT_TOL
    at_one = (np.abs(lam - 1.0) <= EIG_ONE) & ~outside
    zero = mod < EIG_ZERO
    near = (mod >= EIG_NEAR_ONE) & ~at_one & ~outside
    return {"n_zero": int(zero.sum()), "n_near_one": int(near.sum()), "n_at_one": int(at_one.sum()),
            "n_outside": int(outside.sum()), "moduli": [float(x) for x in mod], "spectral_radius": float(mod.max())}


def item_eigenvalues(ctx: RunContext, bundles) -> dict:
    """(c): the eigenvalues of every inverter's A per fit, classified, beside the paper's A_1."""
    from baselines.reports.plots import plot_eigenvalues

    keys = [k for k in bundles if k[1] in (CLOSED_LOOP_PERIOD_S, DATA_PERIOD_S)]
    keys.sort(key=lambda k: (k[1] != DATA_PERIOD_S, k[0]))  # 1 ms first, as the paper's A_1
    eig_sets = {fit_label(*k): [m.eigenvalues() for m in bundles[k].models] for k in keys}
    paper_eig = np.linalg.eigvals(np.array(PAPER["A_1"]))
    path, rel = ctx.fig("c_eigenvalues_unit_circle.png")
    # the paper's A_1 is its basis identified at 1 ms: drawn beside that fit only
    ctx.plot(plot_eigenvalues, eig_sets, path, paper_eigenvalues=paper_eig,
             paper_rows=[fit_label("paper", DATA_PERIOD_S)])
    rows, numbers = [], {"paper_A_1": classify_eigenvalues(paper_eig), "fits": {}}
    p = numbers["paper_A_1"]
    rows.append(["paper's A_1 (appendix)", "inverter_1", " ".join(f"{x:.6g}" for x in p["moduli"]),
                 p["n_zero"], p["n_near_one"], p["n_at_one"], p["n_outside"]])
    for k in keys:
        label = fit_label(*k)
        numbers["fits"][label] = []
        for i, lam in enumerate(eig_sets[label]):
            c = classify_eigenvalues(lam)
            numbers["fits"][label].append(c)
            rows.append([label, f"inverter_{i + 1}", " ".join(f"{x:.6g}" for x in c["moduli"]),
                         c["n_zero"], c["n_near_one"], c["n_at_one"], c["n_outside"]])
    ctx.results["c_eigenvalues"] = numbers
    return {"rows": rows, "figure": rel}


def item_prediction_error(ctx: RunContext, data, bundles) -> dict:
    """(d): the relative multi-step prediction error over 0.5 s, and inverter 1 along a held-out window."""
    from baselines.reports.plots import plot_prediction_error

    # top panels in this order; the lower panel is inverter 1 along a held-out window under show[0]
    show = [("paper", DATA_PERIOD_S), ("paper+const", CLOSED_LOOP_PERIOD_S)]
    curves, rows, numbers = {}, [], {}
    keys = [k for k in bundles if k[1] in (CLOSED_LOOP_PERIOD_S, DATA_PERIOD_S)]
    for k in sorted(keys, key=lambda k: show.index(k) if k in show else len(show)):
        v = bundles[k].validation
        mean = np.array([inv["multi_step_mean_rel_pct"] for inv in v["inverters"]]).T
        worst = np.array([inv["multi_step_max_rel_pct"] for inv in v["inverters"]]).T
        label = fit_label(*k)
        if k in show:
            curves[label] = {"t_s": np.arange(mean.shape[0]) * k[1], "mean_pct": mean, "max_pct": worst}
        entry = {"horizon_s": v["horizon_s"], "mean_pct_at_horizon": mean[-1].tolist(),
                 "max_pct_within_horizon": np.nanmax(worst, axis=0).tolist()}
        numbers[label] = entry
        rows.append([label, float(np.nanmax(mean)), float(np.nanmax(worst)),
                     "yes" if np.nanmax(mean) < PAPER["prediction_error_pct"] else "no",
                     "yes" if np.nanmax(worst) < PAPER["prediction_error_pct"] else "no"])
    # inverter 1 along the first held-out window, open loop from its start (the paper's figure)
    k0 = show[0]
    val = held_out_window(data, k0[1])
    t, measured, pred = open_loop(bundles[k0].models, val)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        err = 100.0 * np.abs(pred[:, 0] - measured[:, 0]) / np.abs(measured[:, 0])
    first = t <= PAPER["prediction_horizon_s"] + 1e-12
    numbers["window_start_inverter_1"] = {"fit": fit_label(*k0), "max_pct_first_0.5s": float(np.nanmax(err[first])),
                                          "v1_at_start_v": float(measured[0, 0])}
    ctx.results["d_prediction_error"] = numbers
    path, rel = ctx.fig("d_prediction_error.png")
    ctx.plot(plot_prediction_error, curves, path, window_error=(t, err), window_label=fit_label(*k0),
             title=f"Koopman relative prediction error ({ctx.settings.preset})")
    return {"rows": rows, "window_start": numbers["window_start_inverter_1"], "figure": rel}

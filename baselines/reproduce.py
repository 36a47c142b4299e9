"""Regenerate every result of the paper this project can, end to end, with a report next to the paper's.

:func:`reproduce` collects the identification data from the simulator, fits and validates the
per-inverter Koopman models afresh (:func:`baselines.koopman.identify`), runs the closed-loop
experiments with those models, and writes into ``out``:

* ``figures/*.png``, one per item below (none with ``plots=False``, ``mg-eval reproduce --no-plots``);
* ``runs/*.csv``, the per-step signals of every closed-loop run (columns as ``mg-eval run``);
* ``results.json``, every number of the report;
* ``report.md``, each figure and number beside the paper's.

Items, in the paper's order (labels are the paper's figure and table labels):

(a) identification data of inverter 1 (Fig. DataInverterOne);
(b) Koopman prediction vs measurement per inverter on a held-out window (Fig. Koopmaneachinverter);
(c) eigenvalues of every A in the unit circle (Fig. unitcircle);
(d) prediction error over the first 0.5 s (Fig. errorgenerator1; paper: below 1 %);
(e) load step, (f) line switching, (g) communication-graph change: voltages, MPC signals u and
    reactive powers per inverter, Koopman-DMPC with droop as reference (Figs. loadchange*,
    2linechange*, 3graphchange*), with metrics tables;
(h) Koopman-DMPC vs NMPC on ``nmpc_compare`` in matched pairs, ``koopman-dmpc`` / ``nmpc`` and
    ``koopman-dmpc-paper`` / ``nmpc-paper``, with ``koopman-dmpc-exchange`` beside them (Table
    algorithmcompa, Figs. mpcComparisonNL and comparisonKNL);
(i) the horizon sweep H_p = 2, 5, 10, 15, 20 (Fig. differenthorizon).

It lives in ``baselines`` (it is about the baselines) and reaches ``mg-eval reproduce`` as the
report ``paper`` of the entry-point group ``mg_envs.reports`` (:func:`paper_report`); it uses the
shared file helpers of :mod:`mg_envs.evaluation.output` and never imports the CLI. The long parts
show tqdm progress bars.

It is longer than our usual module (about 800 lines) on purpose: it is one report, one section
function per item above, all sharing the run's context and the report's table helpers; split by
items it would only scatter the report over files.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mg_envs.evaluation.output import write_json, write_signals
from baselines.droop import droop_policy
from baselines.identification import collect_identification_data
from baselines.koopman import EXCITATION_V, identify
from baselines.koopman_dmpc import EXCHANGE_ROUNDS, koopman_dmpc_policy
from baselines.nmpc import nmpc_policy
from mg_envs.evaluation.metrics import format_table

#: Numbers printed in the paper, for the report.
PAPER = {
    "koopman_cycle_s": 0.2098,
    "nmpc_cycle_s": 0.5700,
    "best_horizon": 10,
    "prediction_error_pct": 1.0,
    "prediction_horizon_s": 0.5,
    # appendix: the lifted A_1 of inverter 1 on the basis [V_i, V_j, V_i - V_j, (V_i - V_j)^2]
    "A_1": [[0.6628, 0.3372, 0.3256, 0.0001], [0.3334, 0.6666, -0.3332, -0.0000],
            [0.3294, -0.3294, 0.6588, 0.0002], [0.0017, -0.0016, 0.0033, 0.9780]],
}
CLOSED_LOOP_PERIOD_S = 0.1
DATA_PERIOD_S = 0.001
#: Tolerances that classify an eigenvalue: zero |λ| < EIG_ZERO; outside the unit circle
#: |λ| > 1 + EIG_UNIT_TOL (float64 eigenvalues of a fitted A carry rounding of about 1e-15);
#: at one |λ - 1| <= EIG_ONE and not outside (the paper prints A_1 to 4 decimals, so its own
#: eigenvalue near 1 is known to about 1e-4 only); close to one EIG_NEAR_ONE <= |λ|, neither.
EIG_ZERO, EIG_UNIT_TOL, EIG_ONE, EIG_NEAR_ONE = 1e-3, 1e-9, 1e-4, 0.95
#: A settling band tighter than the metrics' +-0.5 % (the paper preset rarely leaves that one).
TIGHT_BAND_FRAC = 0.0005
#: Horizons whose final error is within this fraction of the best one count as equally good.
HORIZON_TIE_FRAC = 0.01


@dataclass(frozen=True)
class ReproduceSettings:
    """What :func:`reproduce` runs.

    Attributes:
        preset, physics: the microgrid (``paper`` / ``stressed``; ``phasor`` / ``paper``).
        seed: seed of the identification data and of every episode.
        n_windows: identification windows (None: the scenario's, 20).
        scenario_cycles: control steps of load_step / line_switch / comm_change (None: their 10 s).
        nmpc_cycles: control steps of nmpc_compare (None: its 3 s).
        horizons: H_p values of the horizon sweep.
        quick: a shortened run for tests (the report says so).
    """

    preset: str = "paper"
    physics: str = "phasor"
    seed: int = 0
    n_windows: int | None = None
    scenario_cycles: int | None = None
    nmpc_cycles: int | None = None
    horizons: tuple[int, ...] = (2, 5, 10, 15, 20)
    quick: bool = False

    @classmethod
    def make(cls, preset: str = "paper", quick: bool = False, physics: str = "phasor", seed: int = 0):
        """The full reproduction, or with ``quick`` the same code path on less data and time."""
        if quick:
            # 60 steps of 0.1 s still contain the events at t = 5 s
            return cls(preset, physics, seed, n_windows=4, scenario_cycles=60, nmpc_cycles=10,
                       horizons=(2, 10), quick=True)
        return cls(preset, physics, seed)


@dataclass
class Section:
    key: str
    title: str
    paper: str
    body: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)


@dataclass
class _Ctx:
    settings: ReproduceSettings
    out: Path
    progress: bool
    log: Callable[[str], None]
    results: dict = field(default_factory=dict)
    figures: Path = None  # type: ignore[assignment]
    runs: Path = None  # type: ignore[assignment]
    report: Path = None  # type: ignore[assignment]
    plots: bool = True

    def plot(self, draw: Callable, *args, **kwargs) -> None:
        """Draw a figure with ``draw(*args, **kwargs)`` unless figures are off (``plots=False``)."""
        if self.plots:
            draw(*args, **kwargs)

    def fig(self, name: str) -> tuple[Path, str]:
        """The figure's path and its link relative to the report."""
        path = self.figures / name
        return path, Path(os.path.relpath(path, self.report.parent)).as_posix()


def _md_table(header: list[str], rows: list[list]) -> list[str]:
    def cell(x):
        if isinstance(x, float):
            if math.isnan(x):
                return "-"
            if math.isinf(x):
                return "never" if x > 0 else "-inf"
            return f"{x:.4g}"
        return str(x).replace("|", "\\|")  # a bare pipe would split the Markdown cell

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return lines


def _bar(ctx: _Ctx, iterable, desc: str, total: int | None = None):
    if not ctx.progress:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=False)


# ------------------------------------------------------------------------ identification and fits
def _identify(ctx: _Ctx):

    s = ctx.settings
    amp = EXCITATION_V.get(s.preset, 1.0)
    data = collect_identification_data(s.preset, s.physics, seed=s.seed, n_windows=s.n_windows,
                                       amplitude_v=amp, progress=ctx.progress)
    fits = [("paper", CLOSED_LOOP_PERIOD_S), ("paper+const", CLOSED_LOOP_PERIOD_S),
            ("paper", DATA_PERIOD_S), ("paper+const", DATA_PERIOD_S)]
    from mg_envs.scenarios import load_scenario

    nmpc_dt = load_scenario("nmpc_compare").control_period_s
    if all(abs(nmpc_dt - dt) > 1e-12 for _, dt in fits):
        fits.append(("paper+const", nmpc_dt))
    bundles = {}
    for obs, dt in _bar(ctx, fits, "Koopman fits"):
        bundles[(obs, dt)] = identify(s.preset, obs, physics=s.physics, control_period_s=dt, seed=s.seed,
                                      excitation_v=amp, data=data)
    return data, bundles, amp, nmpc_dt


def _fit_label(obs: str, dt: float) -> str:
    basis = "paper basis" if obs == "paper" else "paper basis + constant"
    return f"{basis}, T_s = {dt * 1e3:g} ms"


def section_identification(ctx: _Ctx, data, amp: float) -> Section:
    from baselines.report_plots import plot_identification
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
    body = [
        f"Ours: {data.n_windows} windows of {sc.duration_s:g} s sampled at {data.dt_s * 1e3:g} ms, "
        f"u_i piecewise constant, redrawn uniformly in [{-amp:g}, {amp:g}] V every {numbers['hold_s']} s, "
        f"initial V_i uniform in [0, V_ref]; {numbers['n_fit']} windows fit the models and {n_val} validate them. "
        f"Inverter 1's voltage spans {v1.min():.1f} to {v1.max():.1f} V.",
        "", f"![identification data]({rel})",
    ]
    return Section("a", "(a) Identification data (paper Fig. DataInverterOne)",
                   "10 s windows sampled at 1 ms; the input varies every 1.7 s randomly in [-1, 1] V; several "
                   "initial conditions; the data are split into a fitting and a validation set.", body, [rel])


def _held_out_window(data, dt: float):
    return data.resample(dt).split(0.25)[1]


def _open_loop(models, val, window: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, measured V (T+1, n), predicted V (T+1, n)) of an open-loop run on one validation window."""
    xs_all = [val.local(i) for i in range(len(models))]
    t = np.arange(val.v.shape[1]) * val.dt_s
    measured = val.v[window]
    pred = np.empty_like(measured)
    for i, model in enumerate(models):
        xs, us = xs_all[i]
        pred[:, i] = model.simulate(xs[window][0], us[window])[:, 0]
    return t, measured, pred


def section_fit(ctx: _Ctx, data, bundles) -> Section:
    from baselines.report_plots import plot_koopman_fit

    dt = CLOSED_LOOP_PERIOD_S
    val = _held_out_window(data, dt)
    preds, rmse = {}, {}
    t = measured = None
    for obs in ("paper", "paper+const"):
        b = bundles[(obs, dt)]
        t, measured, pred = _open_loop(b.models, val)
        preds[_fit_label(obs, dt)] = pred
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
    body = [
        f"Ours: one EDMDc model per inverter at the controller's T_s = {dt:g} s, fitted on the fitting "
        "windows and run open loop from the first sample of the first held-out window with the measured "
        "inputs (no correction from the measurements afterwards). RMSE over the validation windows "
        "(one step ahead) and over the whole held-out window (open loop), in V:", "",
        *_md_table(["inverter", "paper basis: 1-step RMSE", "paper basis: open-loop RMSE",
                    "+ constant: 1-step RMSE", "+ constant: open-loop RMSE"], rows),
        "", f"![Koopman fit per inverter]({rel})",
    ]
    return Section("b", "(b) Koopman fit per inverter (paper Fig. Koopmaneachinverter)",
                   "Trajectories of the Koopman representation compared with the measured voltage of each "
                   "inverter: \"the approximation is good enough in the first steps, which makes it suitable "
                   "for MPC\".", body, [rel])


def classify_eigenvalues(lam: np.ndarray) -> dict:
    """Counts of zero, close-to-one, at-one and outside-the-unit-circle eigenvalues (tolerances
    :data:`EIG_ZERO`, :data:`EIG_NEAR_ONE`, :data:`EIG_ONE`, :data:`EIG_UNIT_TOL`), and the moduli."""
    mod = np.abs(lam)
    outside = mod > 1.0 + EIG_UNIT_TOL
    at_one = (np.abs(lam - 1.0) <= EIG_ONE) & ~outside
    zero = mod < EIG_ZERO
    near = (mod >= EIG_NEAR_ONE) & ~at_one & ~outside
    return {"n_zero": int(zero.sum()), "n_near_one": int(near.sum()), "n_at_one": int(at_one.sum()),
            "n_outside": int(outside.sum()), "moduli": [float(x) for x in mod], "spectral_radius": float(mod.max())}


def section_eigenvalues(ctx: _Ctx, bundles) -> Section:
    from baselines.report_plots import plot_eigenvalues

    keys = [k for k in bundles if k[1] in (CLOSED_LOOP_PERIOD_S, DATA_PERIOD_S)]
    keys.sort(key=lambda k: (k[1] != DATA_PERIOD_S, k[0]))  # 1 ms first, as the paper's A_1
    eig_sets = {_fit_label(*k): [m.eigenvalues() for m in bundles[k].models] for k in keys}
    paper_eig = np.linalg.eigvals(np.array(PAPER["A_1"]))
    path, rel = ctx.fig("c_eigenvalues_unit_circle.png")
    # the paper's A_1 is its basis identified at 1 ms: drawn beside that fit only
    ctx.plot(plot_eigenvalues, eig_sets, path, paper_eigenvalues=paper_eig,
             paper_rows=[_fit_label("paper", DATA_PERIOD_S)])
    rows, numbers = [], {"paper_A_1": classify_eigenvalues(paper_eig), "fits": {}}
    p = numbers["paper_A_1"]
    rows.append(["paper's A_1 (appendix)", "inverter_1", " ".join(f"{x:.6g}" for x in p["moduli"]),
                 p["n_zero"], p["n_near_one"], p["n_at_one"], p["n_outside"]])
    for k in keys:
        label = _fit_label(*k)
        numbers["fits"][label] = []
        for i, lam in enumerate(eig_sets[label]):
            c = classify_eigenvalues(lam)
            numbers["fits"][label].append(c)
            rows.append([label, f"inverter_{i + 1}", " ".join(f"{x:.6g}" for x in c["moduli"]),
                         c["n_zero"], c["n_near_one"], c["n_at_one"], c["n_outside"]])
    ctx.results["c_eigenvalues"] = numbers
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
        *_md_table(["fit", "inverter", "|λ| (sorted)", "zero", "close to one", "at one", "outside the unit circle"],
                   rows),
        "", f"![eigenvalues]({rel})",
    ]
    return Section("c", "(c) Eigenvalues of every A in the unit circle (paper Fig. unitcircle)",
                   "\"There is a zero eigenvalue, two eigenvalues close to one, and one eigenvalue exactly in "
                   "one\" (4 observables per inverter).", body, [rel])


def section_prediction_error(ctx: _Ctx, data, bundles) -> Section:
    from baselines.report_plots import plot_prediction_error

    # top panels in this order; the lower panel is inverter 1 along a held-out window under show[0]
    show = [("paper", DATA_PERIOD_S), ("paper+const", CLOSED_LOOP_PERIOD_S)]
    curves, rows, numbers = {}, [], {}
    keys = [k for k in bundles if k[1] in (CLOSED_LOOP_PERIOD_S, DATA_PERIOD_S)]
    for k in sorted(keys, key=lambda k: show.index(k) if k in show else len(show)):
        v = bundles[k].validation
        mean = np.array([inv["multi_step_mean_rel_pct"] for inv in v["inverters"]]).T
        worst = np.array([inv["multi_step_max_rel_pct"] for inv in v["inverters"]]).T
        label = _fit_label(*k)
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
    val = _held_out_window(data, k0[1])
    t, measured, pred = _open_loop(bundles[k0].models, val)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        err = 100.0 * np.abs(pred[:, 0] - measured[:, 0]) / np.abs(measured[:, 0])
    first = t <= PAPER["prediction_horizon_s"] + 1e-12
    numbers["window_start_inverter_1"] = {"fit": _fit_label(*k0), "max_pct_first_0.5s": float(np.nanmax(err[first])),
                                          "v1_at_start_v": float(measured[0, 0])}
    ctx.results["d_prediction_error"] = numbers
    path, rel = ctx.fig("d_prediction_error.png")
    ctx.plot(plot_prediction_error, curves, path, window_error=(t, err), window_label=_fit_label(*k0),
                          title=f"Koopman relative prediction error ({ctx.settings.preset})")
    w = numbers["window_start_inverter_1"]
    body = [
        "Ours: open-loop predictions over 0.5 s started at every sample of the held-out windows "
        "(stride half the horizon; from baselines.koopman.validation_report). Relative error of V_i in %, "
        "worst inverter. The starts include each window's start-up from V_i(0) in [0, V_ref], where the "
        "relative error has a small denominator.", "",
        *_md_table(["fit", "mean error (max over 0.5 s)", "max error over all starts", "mean < 1 %", "max < 1 %"], rows),
        "", f"Inverter 1, open loop from the first held-out window's start ({w['fit']}; V_1(0) = "
        f"{w['v1_at_start_v']:.1f} V): max error over the first 0.5 s = {w['max_pct_first_0.5s']:.3g} %.",
        "", f"![prediction error]({rel})",
    ]
    return Section("d", "(d) Prediction error over the first 0.5 s (paper Fig. errorgenerator1)",
                   "\"The error is inferior to 1 percent in the first 0.5 seconds\" (inverter 1).", body, [rel])


# ------------------------------------------------------------------------ closed loop
def _save_run(ctx: _Ctx, traj, name: str) -> str:
    path = ctx.runs / f"{name}.csv"
    write_signals(traj, path)
    return Path(os.path.relpath(path, ctx.report.parent)).as_posix()  # a link relative to the report


def _rollout(ctx: _Ctx, policy, scenario, max_cycles, progress: bool = False):
    from mg_envs.policy import rollout

    s = ctx.settings
    return rollout(policy, seed=s.seed, progress=progress and ctx.progress, scenario=scenario, preset=s.preset,
                   physics=s.physics, max_cycles=max_cycles)


def _after_event_stats(traj, window_s: float = 1.0) -> dict:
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


PAPER_CLAIMS = {"load_step": "regulated after almost 5 s", "line_switch": "regulated in less than 5 s",
                "comm_change": "no significant voltage change at the switch"}
SCENARIO_ITEMS = {
    "load_step": ("e", "(e) Load step (paper Figs. loadchangeallvoltages, loadchangealMPC, loadchangealReactivePowerAll)",
                  "Loads at nodes 3, 5, 6, 9, 14 go from 0 to 1 kW + 1 kvar at t = 5 s; \"the controller regulates "
                  "the voltage after almost five seconds with some little oscillations\" while keeping power sharing."),
    "line_switch": ("f", "(f) Line switching (paper Figs. 2linechangeallvoltages, 2linechangeMPC2, 2linechangeReactivePowerAll)",
                    "B4 (2-4) and B17 (9-14) open at t = 0 and close at t = 5 s; \"voltages stay around the reference "
                    "value keeping the power-sharing condition\", the controller \"takes less than 5 seconds\"."),
    "comm_change": ("g", "(g) Communication-graph change (paper Figs. 3graphchangeMPC, 3graphchangevoltages, 3graphchangeReactivePower)",
                    "The communication graph changes from L1 to L2 (star around inverter 1) at t = 5 s; \"voltage "
                    "variations are not significative\", the MPC signals of inverters 1 and 3 change, the reactive "
                    "power does not."),
}


def section_scenario(ctx: _Ctx, scenario: str, bundle) -> Section:
    from mg_envs.evaluation.plots import plot_trajectory

    key, title, paper = SCENARIO_ITEMS[scenario]
    s = ctx.settings
    trajs = {
        "koopman-dmpc": _rollout(ctx, koopman_dmpc_policy(bundle), scenario, s.scenario_cycles),
        "koopman-dmpc-paper": _rollout(ctx, koopman_dmpc_policy(bundle, formulation="paper"), scenario, s.scenario_cycles),
        "droop": _rollout(ctx, droop_policy(), scenario, s.scenario_cycles),
    }
    metrics = {name: tr.metrics() for name, tr in trajs.items()}
    extra = {name: _after_event_stats(tr) for name, tr in trajs.items()}
    files = {name: _save_run(ctx, tr, f"{key}_{scenario}_{name}") for name, tr in trajs.items()}
    path, rel = ctx.fig(f"{key}_{scenario}.png")
    ctx.plot(plot_trajectory, trajs["koopman-dmpc"], path, reference=trajs["droop"],
                    title=f"{scenario} ({s.preset}): Koopman-DMPC (solid) vs droop (dashed)")
    ctx.results[f"{key}_{scenario}"] = {"metrics": metrics, "extra": extra, "signals": files}
    rows = [[name, m["settling_time_max_s"], extra[name]["settling_tight_s"], m["v_max_dev_pct"], m["v_rms_dev_pct"],
             extra[name]["final_max_dev_pct"],
             extra[name].get("max_change_1s_after_event_v", math.nan), m["q_sharing_err_rel"]]
            for name, m in metrics.items()]
    body = [
        f"Ours: Koopman-DMPC with the freshly fitted models (paper basis + constant, H_p = 3, Q = 1, R = 5, "
        f"S = 0.2; `koopman-dmpc` is our offset-free formulation, `koopman-dmpc-paper` the paper's R u^2), "
        f"droop alone as reference; {trajs['droop'].t_s[-1]:g} s, preset {s.preset}, physics {s.physics}.", "",
        *_md_table(["policy", "settling after event (s, ±0.5 %)", f"settling (s, ±{TIGHT_BAND_FRAC * 100:g} %)",
                    "max |dev| (%)", "RMS dev (%)",
                    "final max |dev| (%)", "max ΔV within 1 s of the event (V)", "Q sharing error (rel.)"], rows),
        "", "All metrics:", "", "```", format_table(metrics), "```",
        "", f"![{scenario}]({rel})", "", "Signals: " + ", ".join(f"[{n}]({f})" for n, f in files.items()),
    ]
    return Section(key, title, paper, body, [rel])


#: The matched pairs of section (h): each NMPC has the cost, weights, horizon, bounds and
#: offset-free mechanism of the Koopman-DMPC beside it; only the prediction model differs.
NMPC_PAIRS = (("koopman-dmpc", "nmpc"), ("koopman-dmpc-paper", "nmpc-paper"))
NMPC_SOLVER_NAMES = {"sqp": "CasADi sqpmethod", "ipopt": "CasADi IPOPT", "slsqp": "SciPy SLSQP"}


def _finite_stats(times_s) -> dict:
    """Median and p99 (s) of the finite entries of a timing array (NaN: not reported)."""
    x = np.asarray([] if times_s is None else times_s, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median_s": math.nan, "p99_s": math.nan}
    return {"median_s": float(np.median(x)), "p99_s": float(np.percentile(x, 99))}


def section_nmpc(ctx: _Ctx, bundle, nmpc_dt: float) -> Section:
    from baselines.report_plots import plot_mpc_comparison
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
            trajs[name] = _rollout(ctx, policy, sc, s.nmpc_cycles, progress=name.startswith("nmpc"))
        except Exception as exc:  # noqa: BLE001 - report a failing baseline, keep the rest of the report
            notes.append(f"{name} failed: {type(exc).__name__}: {exc}")
            continue
        solvers[name] = "OSQP (condensed QP)" if name.startswith("koopman") else NMPC_SOLVER_NAMES.get(
            policy.solver, policy.solver)
        held[name] = asdict(policy.locals[0].settings)  # what it was held to (inverter 1; the block's, for all)
    stats = {}
    for name, tr in trajs.items():
        m = tr.metrics()
        solver, cycle = _finite_stats(tr.solver_time_s), _finite_stats(tr.cycle_time_s)
        fleet = _finite_stats(getattr(tr, "act_time_fleet_s", None))
        stats[name] = {
            "solver": solvers[name],
            "solver_median_s": solver["median_s"], "solver_p99_s": solver["p99_s"],
            "cycle_median_s": cycle["median_s"], "cycle_p99_s": cycle["p99_s"],
            "fleet_act_median_s": fleet["median_s"],
            "episode_cost": m["episode_cost"], "v_rms_dev_pct": m["v_rms_dev_pct"],
            "v1_final_v": float(tr.v[-1, 0]), "v_final_range_v": [float(tr.v[-1].min()), float(tr.v[-1].max())],
            "u_final_v": tr.u[-1].tolist(), "metrics": m,
            "signals": _save_run(ctx, tr, f"h_nmpc_compare_{name}"),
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
    labels = list(trajs)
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
    body = [
        f"Ours: `nmpc_compare` ({first.t_s[-1] if first is not None else 0:g} s at T_s = {nmpc_dt:g} s) with the "
        f"scenario's controller block (H_p = {horizon}, {', '.join(f'{k} = {v:g}' for k, v in kw.items())}); "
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
        f"{float(first.v_ref_v[0]) if first is not None else math.nan:.2f} V, so the controllers ride its "
        "lower edge (expected).", "",
        *_md_table(header, rows), "", *speed, *(["", *notes] if notes else []),
        *(["", f"![Koopman vs NMPC]({rel})"] if trajs else []),
    ]
    return Section("h", "(h) Koopman-DMPC vs NMPC (paper Table algorithmcompa, Figs. mpcComparisonNL, comparisonKNL)",
                   f"Koopman-based 0.2098 s vs nonlinear 0.5700 s per cycle (both with fmincon, T_s = 0.01 s, "
                   f"H_p = 10, Q = R = 1, box [170, 171] V): {paper_ratio:.3g}x.", body, [rel] if trajs else [])


def section_horizons(ctx: _Ctx, bundle) -> Section:
    from baselines.report_plots import plot_horizon_sweep

    s = ctx.settings
    scenario = "load_step"
    sweeps: dict[str, dict[int, object]] = {}
    rows, numbers = [], {}
    jobs = [(form, h) for form in ("paper", "offset_free") for h in s.horizons]
    for form, h in _bar(ctx, jobs, "horizon sweep"):
        tr = _rollout(ctx, koopman_dmpc_policy(bundle, horizon=h, formulation=form), scenario, s.scenario_cycles)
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
    body = [
        f"Ours: `{scenario}` at T_s = 0.1 s (the paper does not say which experiment its sweep uses), Koopman-DMPC "
        f"with H_p in {list(s.horizons)}, both formulations. \"Final error\" is the mean |V_1 - V_ref| / V_ref over "
        f"the last second. Best H_p (the shortest within {HORIZON_TIE_FRAC:.0%} of the smallest error): paper formulation {best.get('paper')}, offset-free "
        f"{best.get('offset_free')} (paper: {PAPER['best_horizon']}).", "",
        *_md_table(["formulation", "H_p", "V_1 final error (%)", "RMS dev (%)", "settling (s)", "cycle median (s)"], rows),
        "", f"![horizon sweep]({rel})",
    ]
    return Section("i", "(i) Prediction-horizon sweep (paper Fig. differenthorizon)",
                   "H_p = 2, 5, 10, 15, 20, voltage of inverter 1: \"the prediction horizon that best approximate "
                   "to the reference value is H_p = 10\".", body, [rel])


# ------------------------------------------------------------------------ report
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
    return _md_table(["item", "paper", "ours"], _summary_rows(_from_json(results)))


def _summary_rows(r: dict) -> list[list]:
    rows = []
    a = r.get("a_identification", {})
    rows.append(["(a) identification data", "10 s windows at 1 ms, u in [-1, 1] V every 1.7 s",
                 f"{a.get('n_windows')} windows, u in {a.get('input_range_v')} V"])
    d = r.get("d_prediction_error", {})
    pc = d.get(_fit_label("paper+const", CLOSED_LOOP_PERIOD_S), {})
    if pc:
        rows.append(["(d) prediction error over 0.5 s", "< 1 %",
                     f"mean {max(pc['mean_pct_at_horizon']):.3g} %, max {max(pc['max_pct_within_horizon']):.3g} % "
                     "(paper basis + constant, 0.1 s)"])
    c = r.get("c_eigenvalues", {})
    fits = c.get("fits", {})
    f1 = fits.get(_fit_label("paper", DATA_PERIOD_S))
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


def _write_report(ctx: _Ctx, sections: list[Section], elapsed_s: float) -> Path:
    from mg_envs import __version__

    s = ctx.settings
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
    lines += ["## Summary", "", *summary_table(ctx.results), ""]
    for sec in sections:
        body = sec.body if ctx.plots else [ln for ln in sec.body if not ln.startswith("![")]
        lines += [f"## {sec.title}", "", f"**Paper:** {sec.paper}", "", *body, ""]
    path = ctx.report
    path.write_text("\n".join(lines) + "\n")
    return path


#: The stages of :func:`reproduce`, in order, with what each line of progress calls them.
STAGES = {
    "identification": "identification data and Koopman fits", "a": "(a) identification data",
    "b": "(b) Koopman fit per inverter", "c": "(c) eigenvalues", "d": "(d) prediction error",
    "e": "(e) load step", "f": "(f) line switching", "g": "(g) communication-graph change",
    "h": "(h) Koopman-DMPC vs NMPC", "i": "(i) horizon sweep", "j": "(j) every shipped grid",
    "k": "(k) faults",
}


class _Progress:
    """The reproduction's progress on stderr: a bar over :data:`STAGES` whose postfix shows the
    stage running and its latest step (the long sections (j) and (k) report each grid, policy
    and scenario there), and one line per finished stage with its time. Silent with
    ``progress=False``."""

    def __init__(self, progress: bool, log: Callable[[str], None]):
        self.bar = None
        self.log = log
        self.current = ""
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(STAGES), desc="reproduce", unit="section", dynamic_ncols=True)

    def start(self, key: str) -> None:
        self.current = STAGES[key]
        self.status("")

    def status(self, message: str) -> None:
        """Show ``message`` (a step of the running stage) beside the bar."""
        if self.bar is not None:
            message = re.sub(r"^\w+ results: ", "", message)  # the sections' own prefix
            text = f"{self.current}: {message}" if message else self.current
            self.bar.set_postfix_str(text if len(text) <= 70 else text[:67] + "...")

    def done(self, key: str, seconds: float) -> None:
        if self.bar is None:
            return
        self.bar.write(f"reproduce: {STAGES[key]} done ({seconds:.1f} s)", file=sys.stderr)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def reproduce(out, settings: ReproduceSettings | None = None, *, progress: bool = True,
              log: Callable[[str], None] = print, report: str | Path | None = None, plots: bool = True) -> Path:
    """Run every item of the module docstring into ``out``; returns the path of the report.

    ``plots=False`` writes no figures (and needs no matplotlib): the report keeps every table and
    number, without the figure links.

    ``report`` is where the Markdown report goes (default ``out/report.md``); its figure links
    are relative to it (``mg-eval reproduce --out docs/results --report docs/results.md``
    regenerates the checked-in docs/results.md).
    """
    t0 = time.perf_counter()
    settings = settings or ReproduceSettings()
    out = Path(out)
    ctx = _Ctx(settings, out, progress, log, plots=plots)
    ctx.figures = out / "figures"
    ctx.runs = out / "runs"
    ctx.report = Path(report) if report is not None else out / "report.md"
    ctx.report.parent.mkdir(parents=True, exist_ok=True)
    if plots:
        ctx.figures.mkdir(parents=True, exist_ok=True)
    ctx.runs.mkdir(parents=True, exist_ok=True)
    progress_ = _Progress(progress, log)
    sections: list[Section] = []
    timings = {}

    def stage(key: str, run: Callable[[], object]):
        t = time.perf_counter()
        progress_.start(key)
        value = run()
        timings[key + "_s" if key != "identification" else "identification_and_fits_s"] = time.perf_counter() - t
        progress_.done(key, time.perf_counter() - t)
        return value

    try:
        data, bundles, amp, nmpc_dt = stage("identification", lambda: _identify(ctx))
        ctx.results["fits"] = {_fit_label(*k): {"observables": k[0], "control_period_s": k[1],
                                                "validation": b.validation} for k, b in bundles.items()}
        for name, fn in (("a", lambda: section_identification(ctx, data, amp)),
                         ("b", lambda: section_fit(ctx, data, bundles)),
                         ("c", lambda: section_eigenvalues(ctx, bundles)),
                         ("d", lambda: section_prediction_error(ctx, data, bundles))):
            sections.append(stage(name, fn))
        closed_loop = bundles[("paper+const", CLOSED_LOOP_PERIOD_S)]
        for scenario in SCENARIO_ITEMS:
            sections.append(stage(SCENARIO_ITEMS[scenario][0], lambda sc=scenario: section_scenario(ctx, sc, closed_loop)))
        sections.append(stage("h", lambda: section_nmpc(ctx, bundles[("paper+const", nmpc_dt)], nmpc_dt)))
        sections.append(stage("i", lambda: section_horizons(ctx, closed_loop)))
        from baselines.grid_results import grid_results_section  # (j): every shipped grid

        grids = stage("j", lambda: grid_results_section(ctx.figures, ctx.runs, ctx.report.parent, seed=settings.seed,
                                                        quick=settings.quick, plots=plots, log=progress_.status))
        ctx.results["j_grids"] = grids.pop("results")
        sections.append(Section(**grids))
        from baselines.fault_results import fault_results_section  # (k): faults

        faults = stage("k", lambda: fault_results_section(ctx.figures, ctx.runs, ctx.report.parent, seed=settings.seed,
                                                          quick=settings.quick, plots=plots, log=progress_.status))
        ctx.results["k_faults"] = faults.pop("results")
        sections.append(Section(**faults))
    finally:
        progress_.close()
    elapsed = time.perf_counter() - t0
    ctx.results["settings"] = asdict(settings)
    ctx.results["timings_s"] = {**timings, "total_s": elapsed}
    write_json(out / "results.json", ctx.results)
    report = _write_report(ctx, sections, elapsed)
    n_fig = sum(len(sec.figures) for sec in sections) if plots else 0
    log(f"reproduce: {n_fig} figures and results.json in {out}, report {ctx.report} ({elapsed:.1f} s)")
    return report


def paper_report(request) -> Path:
    """The paper's results: Koopman identification and fits, closed-loop scenarios, NMPC, horizons, every grid.

    The ``mg_envs.reports`` entry point of ``mg-eval reproduce``: runs :func:`reproduce` with the
    settings of ``request`` (a :class:`mg_envs.evaluation.ReportRequest`); returns the report's path.
    """
    settings = ReproduceSettings.make(preset=request.preset, quick=request.quick, physics=request.physics,
                                      seed=request.seed)
    return reproduce(request.out, settings, progress=request.progress, log=request.log, report=request.report,
                     plots=request.plots)

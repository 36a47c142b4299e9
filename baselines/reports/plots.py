"""The paper report's Koopman and MPC figures (:mod:`baselines.reports.paper`): one PNG per function.

Drawn with the helpers of :mod:`mg_envs.evaluation.plots` (the Agg canvas, no pyplot; a missing
matplotlib raises an ImportError naming the ``plot`` extra) and in the same conventions: time in
s, voltages and inputs in V, inverter i in colour ``C{i}``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mg_envs.evaluation.plots import mark_events, save_figure, subplots, u_line


def plot_identification(data, path, *, inverter: int = 0, max_windows: int = 6) -> Path:
    """Identification windows of one inverter: voltage and input (like the paper's Fig. DataInverterOne).

    ``data`` is a :class:`baselines.identification.IdentificationData`.
    """
    fig, axes = subplots(2)
    ax_v, ax_u = axes[:, 0]
    n_t = data.v.shape[1]
    t = np.arange(n_t) * data.dt_s
    for w in range(min(max_windows, data.n_windows)):
        ax_v.plot(t, data.v[w, :, inverter], lw=1.0, color=f"C{w}", label=f"window {w + 1}")
        u_line(ax_u, t[1:], data.u[w, :, inverter], lw=1.0, color=f"C{w}")
    ax_v.set_ylabel(f"V_{inverter + 1} (V)")
    ax_u.set_ylabel(f"u_{inverter + 1} (V)")
    ax_u.set_xlabel("t (s)")
    ax_v.legend(fontsize=7, ncol=3, loc="lower right")
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    fig.suptitle(f"Identification data of inverter {inverter + 1} ({data.preset}, sampled at "
                 f"{data.dt_s * 1e3:g} ms; {min(max_windows, data.n_windows)} of {data.n_windows} windows)")
    return save_figure(fig, path)


def plot_koopman_fit(t_s, measured_v, predictions: Mapping[str, np.ndarray], path, *, title: str = "") -> Path:
    """Measured vs open-loop Koopman predicted voltage of every inverter on a held-out window.

    Args:
        t_s: (T + 1,) sample times (s).
        measured_v: (T + 1, n_inv) measured voltages (V).
        predictions: label -> (T + 1, n_inv) predicted voltages (V), one per model set.
    """
    n_inv = measured_v.shape[1]
    fig, axes = subplots(n_inv, row_in=1.7)
    for i in range(n_inv):
        ax = axes[i, 0]
        ax.plot(t_s, measured_v[:, i], color="k", lw=1.4, label="measured")
        for k, (label, pred) in enumerate(predictions.items()):
            ax.plot(t_s, pred[:, i], color=f"C{k + 1}", lw=1.1, ls=("--", ":", "-.")[k % 3], label=label)
        lo, hi = np.nanpercentile(measured_v[:, i], [0, 100])
        pad = 0.15 * max(hi - lo, 1.0)
        ax.set_ylim(lo - pad, hi + pad)  # a diverging prediction must not hide the measurement
        ax.set_ylabel(f"V_{i + 1} (V)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3, loc="lower right")
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(title or "Koopman prediction vs measurement (held-out window)")
    return save_figure(fig, path)


def plot_eigenvalues(eigenvalues: Mapping[str, Sequence[np.ndarray]], path, *,
                     paper_eigenvalues: np.ndarray | None = None, paper_rows: Sequence[str] | None = None) -> Path:
    """Eigenvalues of every inverter's A in the unit circle, and a zoom near 1 (paper Fig. unitcircle).

    ``eigenvalues`` maps a model-set label to one complex array per inverter. ``paper_eigenvalues``
    are drawn on the rows named in ``paper_rows`` (None: every row).
    """
    n = len(eigenvalues)
    fig, axes = subplots(n, 2, width_in=8.0, row_in=3.6, sharex=False)
    circle = np.exp(1j * np.linspace(0, 2 * np.pi, 400))
    markers = "osD^v<>ph"
    for r, (label, eigs) in enumerate(eigenvalues.items()):
        for c, ax in enumerate(axes[r]):
            ax.plot(circle.real, circle.imag, color="0.5", lw=0.8)
            for i, lam in enumerate(eigs):
                lam = np.asarray(lam)
                ax.scatter(lam.real, lam.imag, s=28, marker=markers[i % len(markers)], facecolors="none",
                           edgecolors=f"C{i}", label=f"inv {i + 1}" if c == 0 else None)
            if paper_eigenvalues is not None and (paper_rows is None or label in paper_rows):
                ax.scatter(paper_eigenvalues.real, paper_eigenvalues.imag, s=30, marker="x", color="k",
                           label="paper A_1" if c == 0 else None)
            ax.axhline(0, color="0.8", lw=0.6)
            ax.axvline(0, color="0.8", lw=0.6)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_xlim(-1.1, 1.1)
                ax.set_ylim(-1.1, 1.1)
                ax.set_aspect("equal")
                ax.set_title(f"{label}: unit circle", fontsize=9)
                ax.legend(fontsize=6, loc="lower left", ncol=2)
            else:
                ax.set_xlim(0.96, 1.01)
                ax.set_ylim(-0.01, 0.01)
                ax.set_title(f"{label}: zoom near 1", fontsize=9)
            ax.set_xlabel("Re")
            ax.set_ylabel("Im")
    return save_figure(fig, path)


def plot_prediction_error(curves: Mapping[str, Mapping[str, np.ndarray]], path, *, window_error=None,
                          window_label: str | None = None, title: str = "") -> Path:
    """Relative open-loop prediction error vs prediction time (paper: below 1 % over 0.5 s).

    Args:
        curves: model-set label -> {"t_s": (K,), "mean_pct": (K, n_inv), "max_pct": (K, n_inv)}.
        window_error: optional (t_s, err_pct) of inverter 1 along one held-out window (second panel).
        window_label: the model set ``window_error`` was computed with (default: the first of ``curves``).
    """
    rows = 1 + (window_error is not None)
    fig, axes = subplots(rows, len(curves), width_in=4.5 * len(curves), row_in=3.0, sharex=False)
    for c, (label, cv) in enumerate(curves.items()):
        ax = axes[0, c]
        floor = 1e-6  # step 0 has no error; a log axis needs a floor
        t = cv["t_s"][1:]
        for i in range(cv["mean_pct"].shape[1]):
            ax.plot(t, np.maximum(cv["mean_pct"][1:, i], floor), color=f"C{i}", lw=1.2, label=f"inv {i + 1} mean")
            ax.plot(t, np.maximum(cv["max_pct"][1:, i], floor), color=f"C{i}", lw=0.9, ls="--")
        ax.axhline(1.0, color="r", lw=0.8, ls="-.", label="paper: 1 %")
        ax.set_yscale("log")
        ax.set_xlim(0.0, float(cv["t_s"][-1]))
        ax.set_xlabel("prediction time (s)")
        ax.set_ylabel("|error| / |V| (%)")
        ax.set_title(f"{label}\nsolid: mean, dashed: max over starts", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=6, ncol=2)
    if window_error is not None:
        t, err = window_error
        for c in range(len(curves)):
            ax = axes[1, c]
            if c == 0:
                ax.plot(t[1:], np.maximum(err[1:], 1e-6), color="C0", lw=1.0)
                ax.axvspan(0, 0.5, color="0.9", zorder=0)
                ax.axhline(1.0, color="r", lw=0.8, ls="-.")
                ax.set_xlabel("t (s)")
                ax.set_ylabel("inverter 1 error (%)")
                ax.set_yscale("log")
                ax.set_title(f"{window_label or next(iter(curves))}: open loop from a held-out\nwindow's start "
                             "(grey: first 0.5 s)",
                             fontsize=8)
                ax.grid(alpha=0.3)
            else:
                ax.set_visible(False)
    fig.suptitle(title or "Koopman prediction error")
    return save_figure(fig, path)


def plot_mpc_comparison(trajs: Mapping[str, object], path, *, box_v: tuple[float, float] | None = None,
                        title: str = "") -> Path:
    """MPC signals of every inverter and inverter 1's voltage for two or more controllers."""
    fig, axes = subplots(2)
    ax_u, ax_v = axes[:, 0]
    styles = ["-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1))]
    first = next(iter(trajs.values()))
    for k, (label, tr) in enumerate(trajs.items()):
        ls = styles[k % len(styles)]
        for i in range(tr.u.shape[1]):
            u_line(ax_u, tr.t_s, tr.u[:, i], color=f"C{i}", ls=ls, lw=1.1,
                    label=f"{label}" if i == 0 else None)
        ax_v.plot(tr.t_s, tr.v[:, 0], color=f"C{k}", ls=ls, lw=1.3, label=label)
    if box_v is not None:
        ax_v.axhspan(box_v[0], box_v[1], color="0.9", zorder=0, label=f"box {box_v[0]:g}-{box_v[1]:g} V")
    ax_v.axhline(float(first.v_ref_v[0]), color="k", lw=0.8, ls="-.", label="V_ref")
    ax_u.set_ylabel("u_i (V), colour = inverter")
    ax_v.set_ylabel(f"V of {first.agents[0]} (V)")
    ax_v.set_xlabel("t (s)")
    ax_u.legend(fontsize=7, title="line style", title_fontsize=7)
    ax_v.legend(fontsize=7, ncol=3)
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    fig.suptitle(title or "MPC signals and inverter 1's voltage")
    return save_figure(fig, path)


def plot_horizon_sweep(sweeps: Mapping[str, Mapping[int, object]], path, *, title: str = "") -> Path:
    """Inverter 1's voltage for each prediction horizon H_p, one panel per formulation."""
    fig, axes = subplots(len(sweeps))
    for r, (label, by_h) in enumerate(sweeps.items()):
        ax = axes[r, 0]
        first = None
        for k, (h, tr) in enumerate(sorted(by_h.items())):
            first = first or tr
            ax.plot(tr.t_s, tr.v[:, 0], color=f"C{k}", lw=1.2, label=f"H_p = {h}")
        if first is not None:
            ax.axhline(float(first.v_ref_v[0]), color="k", lw=0.8, ls="-.", label="V_ref")
            mark_events(ax, first.events)
        ax.set_ylabel("V_1 (V)")
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7, ncol=6, loc="lower right")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(title or "Voltage of inverter 1 for different prediction horizons")
    return save_figure(fig, path)

"""Figures of ``mg-eval``: one episode's trajectories, several policies side by side (one PNG each).

The figure helpers (:func:`subplots`, :func:`save_figure`, :func:`mark_events`, :func:`u_line`)
are public so that report modules above mg_envs (the paper's Koopman figures live in
:mod:`baselines.reports.plots`) draw in the same style.

matplotlib is imported inside the functions only (``import mg_envs`` stays light) and drawn with
the Agg canvas on a bare :class:`matplotlib.figure.Figure`: no pyplot, no global backend switch,
so the functions are safe to call from a notebook or a worker process. A missing matplotlib
raises an ImportError that names the extra: ``pip install 'mg-envs[plot]'``.

Conventions: time on the x axis in s; voltages in V, inputs u in V, reactive powers in var;
events after t = 0 are dotted vertical lines; inverter i keeps colour ``C{i}`` in every figure.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

PLOT_EXTRA_HINT = "pip install 'mg-envs[plot]'"


def require_matplotlib() -> None:
    """Raise an ImportError naming the ``plot`` extra if matplotlib is missing."""
    _figure_classes()


def _figure_classes():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(f"plots need matplotlib: {PLOT_EXTRA_HINT} (or pass --no-plots)") from exc
    return Figure, FigureCanvasAgg


def subplots(nrows: int, ncols: int = 1, *, width_in: float = 8.0, row_in: float = 2.4, sharex: bool = True):
    """A constrained-layout Figure on the Agg canvas and its (nrows, ncols) array of axes (sizes in inches)."""
    Figure, FigureCanvasAgg = _figure_classes()
    fig = Figure(figsize=(width_in, row_in * nrows + 0.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def save_figure(fig, path) -> Path:
    """Write ``fig`` to ``path`` (the format from the suffix); returns the path."""
    path = Path(path)
    fig.savefig(path)
    return path


def mark_events(ax, events: Sequence[tuple[float, str]], label: bool = False) -> None:
    """Dotted vertical lines at the events after t = 0 (those at t = 0 are the initial state)."""
    seen = set()
    for t, text in events:
        if t <= 0 or round(t, 9) in seen:
            continue
        seen.add(round(t, 9))
        ax.axvline(t, color="0.35", ls=":", lw=1.0, zorder=0)
        if label:
            ax.text(t, 0.98, f" {text}", transform=ax.get_xaxis_transform(), fontsize=7, va="top",
                    ha="left", color="0.3")


def u_line(ax, t_s, u_v, **kw):
    """Draw the input u (V) over t (s) as held during each step."""
    # u[k] is the input held during step k, i.e. over (t[k-1], t[k]]: a "steps-pre" staircase
    return ax.plot(t_s, u_v, drawstyle="steps-pre", **kw)


def plot_trajectory(traj, path, *, reference=None, title: str | None = None) -> Path:
    """Voltages, secondary inputs u and reactive powers of every inverter over one episode.

    Args:
        traj: a :class:`mg_envs.policy.Trajectory`.
        path: the PNG to write.
        reference: another Trajectory (e.g. droop) drawn dashed in the same colours.
        title: figure title (default: policy, scenario, preset, seed).
    """
    fig, axes = subplots(3)
    ax_v, ax_u, ax_q = axes[:, 0]
    runs = [(traj, "-", 1.0)] + ([(reference, "--", 0.7)] if reference is not None else [])
    for run, ls, alpha in runs:
        for i, agent in enumerate(run.agents):
            lab = agent.replace("inverter_", "inv ") if run is traj else None
            ax_v.plot(run.t_s, run.v[:, i], ls=ls, color=f"C{i}", alpha=alpha, lw=1.2, label=lab)
            u_line(ax_u, run.t_s, run.u[:, i], ls=ls, color=f"C{i}", alpha=alpha, lw=1.2)
            ax_q.plot(run.t_s, run.q[:, i], ls=ls, color=f"C{i}", alpha=alpha, lw=1.2)
    v_ref = float(np.mean(traj.v_ref_v))
    ax_v.axhline(v_ref, color="k", lw=0.8, ls="-.", label="V_ref")
    ax_v.set_ylabel("V (V)")
    ax_u.set_ylabel("u (V)")
    ax_q.set_ylabel("Q (var)")
    ax_q.set_xlabel("t (s)")
    for ax in axes[:, 0]:
        mark_events(ax, traj.events, label=ax is ax_v)
        ax.grid(alpha=0.3)
    ax_v.legend(fontsize=7, ncol=6, loc="lower right")
    if reference is not None:
        ax_u.text(0.01, 0.95, f"solid: {traj.policy}   dashed: {reference.policy}", transform=ax_u.transAxes,
                  fontsize=8, va="top")
    if traj.failure:
        ax_v.text(0.01, 0.05, f"failure: {traj.failure}", transform=ax_v.transAxes, color="r", fontsize=8)
    fig.suptitle(title or f"{traj.policy} on {traj.scenario} ({traj.preset}, {traj.physics}, seed {traj.seed})")
    return save_figure(fig, path)


def plot_comparison(trajs: Mapping[str, object], path, *, title: str | None = None) -> Path:
    """Several policies on one scenario: inverter 1's voltage, the worst deviation, inverter 1's u.

    ``trajs`` maps a policy label to its Trajectory (same scenario and seed).
    """
    fig, axes = subplots(3)
    ax_v, ax_d, ax_u = axes[:, 0]
    first = next(iter(trajs.values()))
    for k, (label, tr) in enumerate(trajs.items()):
        colour = f"C{k}"
        ax_v.plot(tr.t_s, tr.v[:, 0], color=colour, lw=1.2, label=label)
        dev = np.max(np.abs(tr.v - tr.v_ref_v) / tr.v_ref_v, axis=1) * 100.0
        ax_d.plot(tr.t_s, dev, color=colour, lw=1.2)
        u_line(ax_u, tr.t_s, tr.u[:, 0], color=colour, lw=1.2)
    ax_v.axhline(float(first.v_ref_v[0]), color="k", lw=0.8, ls="-.", label="V_ref")
    ax_v.set_ylabel(f"V of {first.agents[0]} (V)")
    ax_d.set_ylabel("max_i |V_i - V_ref| (%)")
    ax_u.set_ylabel(f"u of {first.agents[0]} (V)")
    ax_u.set_xlabel("t (s)")
    for ax in axes[:, 0]:
        mark_events(ax, first.events, label=ax is ax_v)
        ax.grid(alpha=0.3)
    ax_v.legend(fontsize=8, ncol=4, loc="lower right")
    fig.suptitle(title or f"{first.scenario} ({first.preset}, {first.physics}, seed {first.seed})")
    return save_figure(fig, path)

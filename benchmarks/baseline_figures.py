"""The figures of docs/baselines.md, drawn for ``make_baseline_figures.py`` (which computes the numbers).

Each function draws one PNG into ``out`` and returns its path: the open-loop prediction of the
shipped models on a held-out window, their eigenvalues, their multi-step error, and the closed-loop
voltages of droop and Koopman-DMPC on the load step (from the runs ``make_baseline_figures.py``
made). matplotlib is needed (``pip install mg-envs[plot]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from baselines.koopman import load_bundle
from benchmarks.make_baseline_figures import EVENT_T_S, PRESETS


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover
        raise SystemExit("matplotlib is needed for the figures: pip install mg-envs[plot]") from exc
    return plt


def figure_prediction(out: Path, split, preset: str = "paper") -> Path:
    """Measured V_i against the open-loop model prediction on the first held-out window.

    ``split`` is the (fit, validation) identification data of ``preset``
    (``make_baseline_figures.identification_data``). Left: the whole window from its random
    initial state; right: zoom on 1-10 s around V_ref.
    """
    plt = _plt()
    _, val = split
    w = 0
    t = np.arange(val.v.shape[1]) * val.dt_s
    v_ref = 120 * np.sqrt(2)
    fig, axes = plt.subplots(5, 2, figsize=(11, 9), sharex="col")
    for i in range(5):
        xs, us = val.local(i)
        preds = {obs: load_bundle(preset, obs).models[i].simulate(xs[w][0], us[w])[:, 0]
                 for obs in ("paper+const", "paper")}
        for ax, zoom in ((axes[i, 0], False), (axes[i, 1], True)):
            ax.plot(t, xs[w][:, 0], "k", lw=2.2, label="measured")
            ax.plot(t, preds["paper+const"], "C0--", lw=1.5, label="model, paper+const")
            if not zoom:
                ax.plot(t, preds["paper"], "C3:", lw=1.5, label="model, paper")
                ax.set_ylim(min(0.0, xs[w][:, 0].min() - 5), 200)
                ax.set_ylabel(f"$V_{i + 1}$ (V)")
            else:
                ax.set_xlim(1.0, 10.0)
                ax.set_ylim(v_ref - 1.0, v_ref + 2.0)
    axes[0, 0].legend(loc="lower right", fontsize=8)
    axes[0, 0].set_title(f"open-loop prediction, held-out window ({preset} preset)", fontsize=10)
    axes[0, 1].set_title("zoom: 1-10 s, paper+const", fontsize=10)
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    fig.tight_layout()
    path = out / f"koopman_prediction_{preset}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def figure_eigenvalues(out: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8))
    theta = np.linspace(0, 2 * np.pi, 400)
    for ax, obs in zip(axes, ("paper", "paper+const")):
        ax.plot(np.cos(theta), np.sin(theta), "k", lw=0.8)
        radii = []
        for preset, marker in (("paper", "o"), ("stressed", "x")):
            for i, inv in enumerate(load_bundle(preset, obs).validation["inverters"]):
                ax.plot(inv["eigenvalues_re"], inv["eigenvalues_im"], marker, color=f"C{i}", ms=6, mfc="none",
                        label=f"{preset} {inv['agent']}" if obs == "paper" else None)
                radii.append(inv["spectral_radius"])
        ax.set_aspect("equal")
        ax.set_xlim(-1.15, 1.15)
        ax.set_ylim(-1.15, 1.15)
        ax.axhline(0, color="0.8", lw=0.5)
        ax.axvline(0, color="0.8", lw=0.5)
        ax.set_title(f"eigenvalues of A, observables '{obs}'\nspectral radius {min(radii):.6f} - {max(radii):.6f}")
        inset = ax.inset_axes([0.58, 0.6, 0.38, 0.36])
        for preset, marker in (("paper", "o"), ("stressed", "x")):
            for i, inv in enumerate(load_bundle(preset, obs).validation["inverters"]):
                inset.plot(inv["eigenvalues_re"], inv["eigenvalues_im"], marker, color=f"C{i}", ms=5, mfc="none")
        inset.plot(np.cos(theta), np.sin(theta), "k", lw=0.8)
        inset.set_xlim(0.994, 1.004)
        inset.set_ylim(-0.004, 0.004)
        inset.tick_params(labelsize=6)
        inset.set_title("near 1", fontsize=7)
    axes[0].legend(fontsize=6, loc="lower left", ncol=2)
    fig.tight_layout()
    path = out / "koopman_eigenvalues.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_multistep(out: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, preset in zip(axes, PRESETS):
        for obs, style in (("paper+const", "-"), ("paper", ":")):
            val = load_bundle(preset, obs).validation
            for i, inv in enumerate(val["inverters"]):
                err = np.asarray(inv["multi_step_mean_rel_pct"])[1:]  # step 0 is C Psi(x0) = x0
                t = np.linspace(0, val["horizon_s"], len(err) + 1)[1:]
                ax.plot(t, err, style, color=f"C{i}", marker=".", label=f"{inv['agent']}, {obs}")
        ax.axhline(1.0, color="k", lw=1, ls="--")
        ax.text(0.3, 0.7, "paper: below 1 %", fontsize=8)
        ax.set_yscale("log")
        ax.set_xlabel("prediction time (s)")
        ax.set_title(f"{preset} preset: mean open-loop error, held-out windows", fontsize=10)
    axes[0].set_ylabel("|V_pred - V| / V (%)")
    axes[1].legend(fontsize=6, ncol=2, loc="lower right")
    fig.tight_layout()
    path = out / "koopman_multistep_error.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_closed_loop(out: Path, runs: dict, scenario: str = "load_step") -> Path:
    plt = _plt()
    shown = ["droop", "koopman-dmpc paper, H_p = 3", "koopman-dmpc offset_free, H_p = 3"]
    fig, axes = plt.subplots(2, len(shown), figsize=(12, 6), sharex=True)
    for r, preset in enumerate(PRESETS):
        for c, name in enumerate(shown):
            tr = runs[name, preset, scenario]
            ax = axes[r, c]
            dev = (tr.v - tr.v_ref_v) / tr.v_ref_v * 100
            for i in range(dev.shape[1]):
                ax.plot(tr.t_s, dev[:, i], color=f"C{i}", lw=1.2, label=tr.agents[i])
            ax.axhline(0, color="k", lw=0.6)
            band = 0.1 if preset == "paper" else 0.5
            ax.axhspan(-band, band, color="0.9", zorder=0)
            ax.axvline(EVENT_T_S, color="0.5", ls=":")
            ax.set_title(f"{name} ({preset})", fontsize=9)
            if c == 0:
                ax.set_ylabel("(V - V_ref) / V_ref (%)")
            if r == 1:
                ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{scenario}: voltages (grey band: +-0.1 % paper, +-0.5 % stressed)")
    fig.tight_layout()
    path = out / f"closed_loop_{scenario}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

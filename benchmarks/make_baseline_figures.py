"""Regenerate the figures and the tables of docs/baselines.md.

Writes PNG files into ``docs/figures/`` and prints the Markdown tables (model validation from
the shipped bundles' validation blocks, closed-loop deviations) to stdout::

    PYTHONPATH=. python benchmarks/make_baseline_figures.py [--out docs/figures] [--no-closed-loop]

Needs matplotlib (``pip install mg-envs[plot]``). About 20 s on two cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from baselines.consensus import consensus_policy
from baselines.droop import droop_policy
from baselines.identification import collect_identification_data
from baselines.koopman import EXCITATION_V, OBSERVABLE_SETS, load_bundle
from baselines.koopman_dmpc import koopman_dmpc_policy
from mg_envs.policy import rollout

PRESETS = ("paper", "stressed")
SCENARIOS = ("load_step", "line_switch", "comm_change")
EVENT_T_S = 5.0


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover
        raise SystemExit("matplotlib is needed for the figures: pip install mg-envs[plot]") from exc
    return plt


# --- model validation -------------------------------------------------------------------------

def validation_table() -> str:
    rows = ["| preset | observables | inverter | one-step RMSE (V) | one-step max (%) | mean error at 0.5 s (%) "
            "| worst error within 0.5 s (%) | spectral radius |", "|---|---|---|---|---|---|---|---|"]
    for preset in PRESETS:
        for obs in OBSERVABLE_SETS:
            for inv in load_bundle(preset, obs).validation["inverters"]:
                rows.append(
                    f"| {preset} | {obs} | {inv['agent']} | {inv['one_step_rmse_v']:.4f} | "
                    f"{inv['one_step_max_rel_pct']:.3f} | {inv['multi_step_mean_rel_pct'][-1]:.4f} | "
                    f"{max(inv['multi_step_max_rel_pct']):.3f} | {inv['spectral_radius']:.6f} |"
                )
    return "\n".join(rows)


def figure_prediction(out: Path, preset: str = "paper") -> Path:
    """Measured V_i against the open-loop model prediction on the first held-out window.

    Left: the whole window from its random initial state; right: zoom on 1-10 s around V_ref.
    """
    plt = _plt()
    data = collect_identification_data(preset, seed=0, amplitude_v=EXCITATION_V[preset]).resample(0.1)
    _, val = data.split(0.25)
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


# --- closed loop ------------------------------------------------------------------------------

def worst_dev_pct_after_event(tr, delay_s: float = 5.0) -> float:
    k = int(np.argmin(np.abs(tr.t_s - (EVENT_T_S + delay_s))))
    return float(np.max(np.abs(tr.v[k] - tr.v_ref_v) / tr.v_ref_v) * 100)


def closed_loop_runs() -> dict:
    policies = {"droop": lambda preset: droop_policy(),
                "consensus (k_q = 0.5)": lambda preset: consensus_policy(),
                "consensus (k_q = 0)": lambda preset: consensus_policy(k_q=0.0)}
    for form in ("paper", "offset_free"):
        for h in (3, 10):
            policies[f"koopman-dmpc {form}, H_p = {h}"] = (
                lambda preset, form=form, h=h: koopman_dmpc_policy(preset=preset, horizon=h, formulation=form))
    return {(name, preset, sc): rollout(make(preset), scenario=sc, preset=preset)
            for name, make in policies.items() for preset in PRESETS for sc in SCENARIOS}


def closed_loop_table(runs: dict) -> str:
    names = list(dict.fromkeys(k[0] for k in runs))
    head = "| policy | " + " | ".join(f"{p}: {s}" for p in PRESETS for s in SCENARIOS) + " |"
    rows = [head, "|---" * (1 + len(PRESETS) * len(SCENARIOS)) + "|"]
    for name in names:
        cells = [f"{worst_dev_pct_after_event(runs[name, p, s]):.3f}" for p in PRESETS for s in SCENARIOS]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "figures")
    parser.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop runs")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    paths = [figure_prediction(args.out), figure_eigenvalues(args.out), figure_multistep(args.out)]
    print("## Validation of the shipped models\n")
    print(validation_table())
    if not args.no_closed_loop:
        runs = closed_loop_runs()
        paths.append(figure_closed_loop(args.out, runs))
        print("\n## Worst |V - V_ref| / V_ref (%) 5 s after the event (t = 10 s)\n")
        print(closed_loop_table(runs))
    print("\nfigures:", *(str(p) for p in paths), sep="\n  ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

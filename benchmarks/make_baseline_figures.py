"""Regenerate the figures and the tables of docs/baselines.md.

Writes PNG files into ``docs/figures/`` and prints the Markdown tables and the figures quoted
in the text to stdout: model validation from the shipped bundles' validation blocks, eigenvalues
and ranks, closed-loop deviations, the consensus controller's equilibria, Koopman-DMPC with
exchange rounds, and the NMPC baseline::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/make_baseline_figures.py [--out DIR] [--no-closed-loop]

Needs matplotlib (``pip install mg-envs[plot]``). About 25 s on two cores (the NMPC runs
take half of it); the cycle times it prints depend on the machine's load (printed too).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from baselines.consensus import consensus_policy
from baselines.droop import droop_policy
from baselines.identification import collect_identification_data
from baselines.koopman import EXCITATION_V, OBSERVABLE_SETS, load_bundle
from baselines.koopman_dmpc import koopman_dmpc_policy
from baselines.nmpc import nmpc_policy
from baselines.observables import get_observables
from mg_envs.metrics import q_sharing_error
from mg_envs.messages import GraphChannel
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.policy import PolicyStepper, make_context, rollout
from mg_envs.scenarios import load_scenario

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


def identification_data(preset: str = "paper"):
    """The shipped bundles' data (seed 0) at T_s = 0.1 s, split as ``identify`` splits it."""
    data = collect_identification_data(preset, seed=0, amplitude_v=EXCITATION_V[preset]).resample(0.1)
    return data.split(load_scenario("identification").excitation.validation_fraction)


def figure_prediction(out: Path, preset: str = "paper", split=None) -> Path:
    """Measured V_i against the open-loop model prediction on the first held-out window.

    Left: the whole window from its random initial state; right: zoom on 1-10 s around V_ref.
    """
    plt = _plt()
    _, val = identification_data(preset) if split is None else split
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


def eigenvalue_summary() -> str:
    """Spectral radii, the largest eigenvalue below 1, imaginary parts: per preset and set."""
    lines = []
    for preset in PRESETS:
        for obs in OBSERVABLE_SETS:
            invs = load_bundle(preset, obs).validation["inverters"]
            radii = [inv["spectral_radius"] for inv in invs]
            eig = [np.asarray(inv["eigenvalues_re"]) + 1j * np.asarray(inv["eigenvalues_im"]) for inv in invs]
            second = [np.sort(np.abs(e))[-2] for e in eig]
            smallest = [np.abs(e).min() for e in eig]
            lines.append(
                f"- {preset} / {obs}: spectral radius {min(radii):.6f}-{max(radii):.6f} "
                f"(|rho - 1| <= {max(abs(r - 1) for r in radii):.1e}); second largest |eig| "
                f"{min(second):.4f}-{max(second):.4f}; smallest |eig| <= {max(smallest):.1e}; "
                f"max |Im eig| {max(np.abs(e.imag).max() for e in eig):.1e}")
    return "\n".join(lines)


def rank_summary(fit) -> str:
    """Numerical rank of the column-scaled Psi(X) on the fit windows (all inverters), per set."""
    lines = []
    for name in (*OBSERVABLE_SETS, "rich"):
        obs = get_observables(name)
        ranks = []
        for i in range(fit.v.shape[2]):
            xs, _ = fit.local(i)
            psi = obs(np.concatenate([x[:-1] for x in xs]))
            ranks.append(int(np.linalg.matrix_rank(psi / np.sqrt(np.mean(psi**2, axis=0)))))
        lines.append(f"- {name}: n_lift {obs.n_lift}, rank of Psi(X) {sorted(set(ranks))}")
    return "\n".join(lines)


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


def closed_loop_summary(runs: dict) -> str:
    """The figures quoted around the closed-loop table."""
    lines = []
    for preset in PRESETS:
        for h in (3, 10):
            ratios = [worst_dev_pct_after_event(runs[f"koopman-dmpc paper, H_p = {h}", preset, s])
                      / worst_dev_pct_after_event(runs[f"koopman-dmpc offset_free, H_p = {h}", preset, s])
                      for s in SCENARIOS]
            lines.append(f"- {preset}, H_p = {h}: paper / offset_free at t = 10 s = "
                         f"{min(ratios):.1f}-{max(ratios):.1f}")
    for preset in PRESETS:
        for h in (3, 10):
            worst = [np.max(np.abs(runs[f"koopman-dmpc offset_free, H_p = {h}", preset, s].v[1:]
                                   / runs[f"koopman-dmpc offset_free, H_p = {h}", preset, s].v_ref_v - 1)) * 100
                     for s in SCENARIOS]
            lines.append(f"- offset_free H_p = {h}, {preset}: worst |V - V_ref| / V_ref over the episode "
                         + " / ".join(f"{s} {w:.2f} %" for s, w in zip(SCENARIOS, worst)))
    for preset in PRESETS:
        for s in SCENARIOS:
            tr = runs["droop", preset, s]
            dev = (tr.v / tr.v_ref_v - 1) * 100
            before = tr.t_s < EVENT_T_S
            lines.append(f"- droop {preset} {s}: (V - V_ref) / V_ref at t = 10 s {dev[-1].min():+.2f} to "
                         f"{dev[-1].max():+.2f} % (worst: {tr.agents[int(np.argmax(np.abs(dev[-1])))]}); "
                         f"first 5 s after 1 s: {dev[(tr.t_s >= 1) & before].min():+.2f} to "
                         f"{dev[(tr.t_s >= 1) & before].max():+.2f} %")
    return "\n".join(lines)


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


# --- consensus ---------------------------------------------------------------------------------

def _load_step(duration_s: float):
    sc = load_scenario("load_step")
    return sc if duration_s == sc.duration_s else replace(sc, name=f"load_step_{duration_s:g}s", duration_s=duration_s)


def consensus_summary() -> str:
    """What tests/test_consensus.py checks, measured: equilibria with k_q = 0 and k_q = 0.5."""
    lines = []
    runs = {(k_q, preset, d): rollout(consensus_policy(k_v=2.0, k_q=k_q), scenario=_load_step(d), preset=preset)
            for k_q, preset, d in ((0.0, "paper", 10.0), (0.0, "stressed", 20.0),
                                   (0.0, "paper", 30.0), (0.0, "stressed", 30.0),
                                   (0.5, "paper", 30.0), (0.5, "stressed", 30.0))}
    for preset, d in (("paper", 10.0), ("stressed", 20.0)):
        tr = runs[0.0, preset, d]
        err = np.abs(tr.v - tr.v_ref_v).max(axis=1)
        at = [(t, err[np.argmin(np.abs(tr.t_s - t))]) for t in (10.0, 15.0, 20.0) if t <= d]
        lines.append(f"- k_q = 0, {preset}: worst |V - V_ref| " + ", ".join(f"{e:.1e} V at {t:g} s" for t, e in at))
    for preset in PRESETS:
        shared, unshared = runs[0.5, preset, 30.0], runs[0.0, preset, 30.0]
        dev = shared.v[-1] - shared.v_ref_v
        last = shared.t_s >= 25.0
        e_shared, _ = q_sharing_error(shared.q[last], shared.n_v_per_var)
        e_unshared, _ = q_sharing_error(unshared.q[last], unshared.n_v_per_var)
        lines.append(f"- k_q = 0.5, {preset}, t = 30 s: |mean(V - V_ref)| {abs(dev.mean()):.1e} V, "
                     f"max |V_i - V_ref| {np.abs(dev).max():.3f} V; sharing error (last 5 s) "
                     f"{e_unshared:.4f} V (k_q = 0) -> {e_shared:.4f} V (k_q = 0.5)")
    for preset in PRESETS:
        u = max(np.abs(tr.u).max() for (k, p, d), tr in runs.items() if p == preset)
        lines.append(f"- largest |u| in these runs, {preset}: {u:.1f} V (u_max = {0.1 * 120 * np.sqrt(2):.1f} V)")
    return "\n".join(lines)


# --- Koopman-DMPC with exchange rounds -----------------------------------------------------------

EXCHANGE_SCENARIOS = ("load_step", "comm_change")


def exchange_table(rounds=(0, 1, 2), horizon: int = 3, timing_repeats: int = 3) -> str:
    """Final worst deviation, RMS consensus error and cycle time for exchange_rounds = 0, 1, 2.

    The episodes are deterministic; the cycle time (per inverter and step, the exchange rounds'
    re-solves included) is the median over ``timing_repeats`` identical episodes.
    """
    rows = ["| preset | scenario | exchange_rounds | worst abs(V - V_ref) / V_ref at t = 10 s (%) "
            "| RMS consensus error (V) | worst over the episode (%) | cycle median (µs) | failures |",
            "|---|---|---|---|---|---|---|---|"]
    for preset in PRESETS:
        for sc in EXCHANGE_SCENARIOS:
            for r in rounds:
                cycles = []
                for _ in range(timing_repeats):
                    policy = koopman_dmpc_policy(preset=preset, horizon=horizon, exchange_rounds=r)
                    tr = rollout(policy, scenario=sc, preset=preset, seed=0)
                    cycles.append(tr.cycle_time_s.ravel())
                m = tr.metrics()
                rows.append(f"| {preset} | {sc} | {r} | {np.abs(tr.v[-1] / tr.v_ref_v - 1).max() * 100:.4f} | "
                            f"{m['consensus_err_rms_v']:.4f} | {np.abs(tr.v[1:] / tr.v_ref_v - 1).max() * 100:.3f} | "
                            f"{np.median(np.concatenate(cycles)) * 1e6:.0f} | {policy.n_failures} |")
    return "\n".join(rows)


def locality_check(rounds=(0, 1, 2), i: int = 0) -> str:
    """Does inverter i's action depend on a non-neighbour's observation? (as in
    tests/test_koopman_dmpc.py: the non-neighbours' observations are forged, the env is driven by
    the honest policy's actions; load_step, paper preset, H_p = 3)."""
    lines = []
    for r in rounds:
        env = parallel_env(scenario="load_step", preset="paper")
        obs, _ = env.reset(seed=0)
        context = make_context(env)
        honest = koopman_dmpc_policy(horizon=3, exchange_rounds=r)
        fooled = koopman_dmpc_policy(horizon=3, exchange_rounds=r)
        honest.reset(context)
        fooled.reset(context)
        # each policy's plans go over the graph, as rollout's channel sends them without faults
        steps = [PolicyStepper(p, context.n_agents, GraphChannel(context.adjacency)).step for p in (honest, fooled)]
        agents = context.agents
        strangers = [j for j in range(len(agents)) if j != i and context.adjacency[i, j] == 0]
        rng = np.random.default_rng(0)
        first, worst, k = None, 0.0, 0
        while env.agents:
            forged = dict(obs)
            for j in strangers:
                fake = obs[agents[j]].copy()
                fake[:8] += rng.uniform(-0.05, 0.05, 8).astype(np.float32)
                forged[agents[j]] = fake
            (a_honest, _), (a_fooled, _) = steps[0](obs), steps[1](forged)
            d = abs(float(a_honest[agents[i]][0]) - float(a_fooled[agents[i]][0]))
            if d > 0 and first is None:
                first = k
            worst = max(worst, d)
            obs, *_ = env.step(a_honest)
            k += 1
        lines.append(f"- exchange_rounds = {r}: {agents[i]}'s action "
                     + ("never changes" if first is None else
                        f"first changes at step {first} (max |delta a| {worst:.1e} over {k} steps)")
                     + f" when the observations of {[agents[j] for j in strangers]} are forged")
    return "\n".join(lines)


# --- NMPC ---------------------------------------------------------------------------------------

def nmpc_table() -> str:
    """NMPC against Koopman-DMPC in matched pairs (same cost, settings and offset-free mechanism), seed 0.

    Run alone with ``python -c "from benchmarks.make_baseline_figures import nmpc_table; print(nmpc_table())"``.
    """
    rows = ["| scenario | preset | policy | worst dev. 5 s after the event (%) | max dev. (%) | RMS dev. (%) "
            "| episode cost (V^2) | solver median (us) | failures |", "|---|---|---|---|---|---|---|---|---|"]
    cases = [(sc, preset, name) for sc, preset in (("load_step", "paper"), ("load_step", "stressed"))
             for name in ("koopman-dmpc", "nmpc", "nmpc-ipopt", "nmpc-slsqp", "koopman-dmpc-paper", "nmpc-paper")]
    cases += [("nmpc_compare", "paper", name) for name in ("droop", "nmpc", "nmpc-ipopt", "nmpc-slsqp")]
    makers = {"droop": lambda preset: droop_policy(),
              "koopman-dmpc": lambda preset: koopman_dmpc_policy(preset=preset),
              "koopman-dmpc-paper": lambda preset: koopman_dmpc_policy(preset=preset, formulation="paper"),
              "nmpc": lambda preset: nmpc_policy(),
              "nmpc-paper": lambda preset: nmpc_policy(formulation="paper"),
              "nmpc-ipopt": lambda preset: nmpc_policy(solver="ipopt"),
              "nmpc-slsqp": lambda preset: nmpc_policy(solver="slsqp")}
    for sc, preset, name in cases:
        policy = makers[name](preset)
        tr = rollout(policy, scenario=sc, preset=preset, seed=0)
        m = tr.metrics()
        dev = np.abs(tr.v / tr.v_ref_v - 1) * 100
        solve = m["solver_time_per_inverter_us_median"]
        label = f"{name} ({policy.solver})" if name == "nmpc" else name
        rows.append(f"| {sc} | {preset} | {label} | {dev[-1].max():.3f} | {dev[1:].max():.2f} | "
                    f"{m['v_rms_dev_pct']:.3f} | {m['episode_cost']:.1f} | "
                    f"{'-' if not np.isfinite(solve) else f'{solve:.0f}'} | {getattr(policy, 'n_failures', 0)} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "figures")
    parser.add_argument("--no-closed-loop", action="store_true",
                        help="skip every closed-loop run (sections 4-8 of docs/baselines.md)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    split = identification_data("paper")
    paths = [figure_prediction(args.out, split=split), figure_eigenvalues(args.out), figure_multistep(args.out)]
    print("## Validation of the shipped models\n")
    print(validation_table())
    print("\n## Eigenvalues of A\n")
    print(eigenvalue_summary())
    print("\n## Rank of Psi(X), paper preset fit windows\n")
    print(rank_summary(split[0]))
    if not args.no_closed_loop:
        runs = closed_loop_runs()
        paths.append(figure_closed_loop(args.out, runs))
        print("\n## Worst |V - V_ref| / V_ref (%) 5 s after the event (t = 10 s)\n")
        print(closed_loop_table(runs))
        print()
        print(closed_loop_summary(runs))
        print("\n## Consensus secondary control\n")
        print(consensus_summary())
        print(f"\n## Koopman-DMPC with exchange rounds (H_p = 3; load average {os.getloadavg()[0]:.2f})\n")
        print(exchange_table())
        print()
        print(locality_check())
        print(f"\n## NMPC against Koopman-DMPC (load average {os.getloadavg()[0]:.2f})\n")
        print(nmpc_table())
    print("\nfigures:", *(str(p) for p in paths), sep="\n  ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

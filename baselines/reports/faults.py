"""Report (k): every controller on the fault scenarios: link loss, packet drop, delays, noise, a trip,
a split graph.

On the paper grid and both presets, droop, consensus, Koopman-DMPC (without and with plan
exchange: ``koopman-dmpc-exchange`` sends its plans through the same faulty channel as the
measurements), the NMPC (CasADi) and the shipped PPO checkpoints (shared actor and centralised
critic, and the shared actor trained on the random training split of faults; loaded through
the installed checkpoint loader, so this module never imports torch) run each scenario of
:data:`SCENARIOS` (the fault-free ``load_step`` first, as the reference: every fault scenario
is that load step plus its fault) for :data:`SEEDS` seeds, and the random test split of faults
(``faults/random_test``) for :data:`RANDOM_SEEDS` seeds. Every policy is found by name through
the evaluation's public :func:`mg_envs.evaluation.resolve_policy`, as ``mg-eval run`` finds it.

:func:`fault_results_section` returns the report section and its numbers (as
:func:`baselines.reports.grids.grid_results_section` does): the paper report adds it as item (k);
``mg-eval reproduce faults`` (:func:`faults_report`, an ``mg_envs.reports`` plugin) writes it on its
own into a Markdown report between ``<!-- fault-results -->`` markers, with its figures and numbers
(``faults.json``) next to it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from baselines.koopman_dmpc import EXCHANGE_ROUNDS
from baselines.reports.markdown import Section, section_report

SCENARIOS = ("load_step", "faults/link_loss", "faults/packet_drop", "faults/comm_delay", "faults/noise",
             "faults/measurement_delay", "faults/trip", "faults/no_spanning_tree")
RANDOM_SPLIT = "faults/random_test"
PRESETS = ("paper", "stressed")
#: ``ppo-shared-faults``: the shared-actor PPO trained on the random training split of faults
#: (``faults/random_train``; ``python -m agents.train --scenario faults/random_train``).
POLICIES = ("droop", "consensus", "koopman-dmpc", "koopman-dmpc-exchange", "nmpc", "ppo-shared", "ppo-central",
            "ppo-shared-faults")
#: The scenarios whose faults act on the channel the plans travel: what exchange buys or costs there.
CHANNEL_FAULTS = ("load_step", "faults/packet_drop", "faults/comm_delay", "faults/link_loss", "faults/no_spanning_tree")
#: Optional extras by the top-level module whose absence skips a policy (module -> extra).
OPTIONAL_EXTRAS = {"torch": "rl", "stable_baselines3": "rl", "casadi": "nmpc", "ray": "rllib"}
SEEDS = 3
RANDOM_SEEDS = 10
#: The section's block in a report: ``<!-- fault-results -->`` ... ``<!-- /fault-results -->``.
MARKER = "fault-results"


def missing_extra(exc: BaseException) -> str | None:
    """The optional module whose failed import caused ``exc`` (one of :data:`OPTIONAL_EXTRAS`), or None.

    Follows the chain of causes and contexts: loaders re-raise a missing ``stable_baselines3`` as
    an ImportError naming the extra, the registry as an EvaluationError.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, ImportError) and exc.name and exc.name.split(".")[0] in OPTIONAL_EXTRAS:
            return exc.name.split(".")[0]
        exc = exc.__cause__ or exc.__context__
    return None


def policy_source(policy: str, preset: str):
    """``(PolicySource, None)`` for ``policy`` on ``preset``, or ``(None, reason)`` when an optional
    extra it needs is missing. Any other failure propagates with its message."""
    import mg_envs.evaluation as evaluation
    from mg_envs.scenarios import load_scenario

    # the shipped checkpoints are installed policies named with their training preset
    spec = f"{policy}-{preset}" if policy.startswith("ppo-") else policy
    try:
        src = evaluation.resolve_policy(spec)
        src.make(evaluation.RunSpec(scenario=load_scenario(SCENARIOS[0]), preset=preset, seed=0))  # loads it
    except Exception as exc:
        module = missing_extra(exc)
        if module is None:
            raise
        return None, f"the {OPTIONAL_EXTRAS[module]} extra is not installed ({module} cannot be imported)"
    return src, None


def _stats(traj) -> dict:
    m = traj.metrics()
    return {k: float(m[k]) for k in ("episode_cost", "v_rms_dev_pct", "v_max_dev_pct", "consensus_err_rms_v",
                                     "cycle_time_per_inverter_us_median")} | {"failed": traj.failure is not None}


def _mean(rows: list[dict]) -> dict:
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "failed"}
    costs = np.array([r["episode_cost"] for r in rows])
    ci = float(1.96 * costs.std(ddof=1) / math.sqrt(len(costs))) if len(costs) > 1 else 0.0
    out["episode_cost_ci95"] = ci if ci > 1e-9 * abs(out["episode_cost"]) else 0.0  # round-off of equal runs
    out["n_failed"] = int(sum(r["failed"] for r in rows))
    out["n_episodes"] = len(rows)
    return out


def run_faults(*, quick: bool = False, seed: int = 0, log: Callable[[str], None] = lambda msg: None,
               keep: tuple[str, ...] = ("faults/trip", "faults/link_loss")) -> tuple[dict, dict]:
    """Run every policy on every scenario and preset.

    Returns (numbers, trajectories): numbers[preset][scenario][policy] holds the means over
    seeds (``episode_cost``, ``episode_cost_ci95``, ``v_rms_dev_pct``, ``v_max_dev_pct``,
    ``consensus_err_rms_v``, ``n_failed``, ``n_episodes``); trajectories[(preset, scenario)]
    [policy] the first seed's :class:`mg_envs.policy.Trajectory` for the scenarios in ``keep``.
    """
    from mg_envs.evaluation import RunSpec
    from mg_envs.policy import rollout
    from mg_envs.scenarios import load_scenario

    n_seeds, n_random = (1, 2) if quick else (SEEDS, RANDOM_SEEDS)
    numbers: dict = {"skipped": {}}
    trajs: dict = {}
    for preset in PRESETS:
        numbers[preset] = {}
        for policy in POLICIES:
            src, why = policy_source(policy, preset)  # a policy of a missing optional extra is skipped
            if src is None:
                numbers["skipped"][f"{policy}/{preset}"] = why
                log(f"fault results: {policy} on {preset} skipped ({why})")
                continue
            for scenario in SCENARIOS + (RANDOM_SPLIT,):
                sc = load_scenario(scenario)
                count = n_random if scenario == RANDOM_SPLIT else n_seeds
                rows = []
                for s in range(seed, seed + count):
                    pol = src.make(RunSpec(scenario=sc, preset=preset, seed=s))
                    traj = rollout(pol, scenario=scenario, preset=preset, seed=s)
                    rows.append(_stats(traj))
                    if s == seed and scenario in keep:
                        trajs.setdefault((preset, scenario), {})[policy] = traj
                numbers[preset].setdefault(scenario, {})[policy] = _mean(rows)
                log(f"fault results: {policy} on {scenario} ({preset}): cost {rows[0]['episode_cost']:.3g}")
    return numbers, trajs


def _cell(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3g}"


def exchange_table(table: dict) -> list[str]:
    """Markdown lines: ``koopman-dmpc-exchange`` beside ``koopman-dmpc`` on :data:`CHANNEL_FAULTS`."""
    plain, ex = "koopman-dmpc", "koopman-dmpc-exchange"
    rows = [sc for sc in CHANNEL_FAULTS if sc in table and plain in table[sc] and ex in table[sc]]
    if not rows:
        return []
    lines = ["What plan exchange buys or costs where the faults act on the channel the plans travel "
             f"(`{ex}` against `{plain}`, means over seeds; a change below 0 is a lower cost with exchange; "
             "the cycle is one inverter's controller per step, its exchange round included):", "",
             "| scenario | cost, no exchange | cost, exchange | cost change (%) | RMS consensus error (V), "
             "no exchange / exchange | cycle median (µs), no exchange / exchange |", "|---|---|---|---|---|---|"]
    for sc in rows:
        a, b = table[sc][plain], table[sc][ex]
        change = 100.0 * (b["episode_cost"] - a["episode_cost"]) / a["episode_cost"]
        lines.append(f"| {sc.replace('faults/', '')} | {_cell(a['episode_cost'])} | {_cell(b['episode_cost'])} | "
                     f"{change:+.3g} | {_cell(a['consensus_err_rms_v'])} / {_cell(b['consensus_err_rms_v'])} | "
                     f"{_cell(a['cycle_time_per_inverter_us_median'])} / "
                     f"{_cell(b['cycle_time_per_inverter_us_median'])} |")
    return lines


def plot_costs(numbers: dict, preset: str, path: Path) -> None:
    """Grouped bars: mean episode cost per scenario (x) and policy (colour), log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = numbers[preset]
    scenarios = list(table)
    policies = [p for p in POLICIES if all(p in table[s] for s in scenarios)]
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / max(1, len(policies))
    x = np.arange(len(scenarios))
    for k, pol in enumerate(policies):
        ax.bar(x + k * width, [table[s][pol]["episode_cost"] for s in scenarios], width, label=pol)
    ax.set_xticks(x + 0.4 - width / 2, [s.replace("faults/", "") for s in scenarios], rotation=20)
    ax.set_yscale("log")
    ax.set_ylabel("episode cost (mean over seeds)")
    ax.set_title(f"Fault scenarios, paper grid, preset {preset}")
    ax.legend(ncol=3, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fault_results_section(figures_dir: Path, signals_dir: Path, report_dir: Path, *, seed: int = 0,
                          quick: bool = False, log: Callable[[str], None] = lambda msg: None,
                          plots: bool = True) -> tuple[Section, dict]:
    """The report section "controllers under faults" and its numbers (for the results file).

    Figures go to ``figures_dir``, their links in the section are relative to ``report_dir``;
    ``plots=False`` draws none. ``signals_dir`` is accepted for the same call as
    :func:`baselines.reports.grids.grid_results_section` (the fault runs write no signals).
    """
    figures_dir, signals_dir = Path(figures_dir), Path(signals_dir)
    numbers, trajs = run_faults(quick=quick, seed=seed, log=log)

    def rel(path: Path) -> str:
        return Path(os.path.relpath(path, report_dir)).as_posix()

    n_seeds, n_random = (1, 2) if quick else (SEEDS, RANDOM_SEEDS)
    body = [
        "The paper grid's load step (buses 3, 5, 6, 9, 14 switched on at t = 5 s) with one fault each: links "
        "1-2 and 3-5 lost from 4 to 8 s; 30 % packet drop on every link; neighbour values 2 control steps "
        "late; measurement noise of 0.5 V, 50 W, 50 var, 0.01 rad/s; measurements 2 steps old; inverter 2 "
        "tripped at 3 s and reconnected at 7 s; a communication graph without a spanning tree (links 1-2, "
        "3-4 only). Every neighbour value a controller sees, and the plans `koopman-dmpc-exchange` exchanges "
        f"({EXCHANGE_ROUNDS} round per step), pass through the faulty channel: the same links, the same delay and the same drop "
        "draw per link and step. `random_test` is the random test split of faults (one or two faults of "
        f"random kind, time and size per episode). Means over {n_seeds} seeds ({n_random} for the random "
        "split); cost is the episode cost of the env's reward. While inverter 2 is tripped its voltage is "
        "that of its bus, which no controller regulates then, and it stays in the deviations. "
        "`ppo-shared-faults` is the shared-actor PPO trained with the shipped `ppo-shared` checkpoint's "
        "settings on the random training split of faults, `faults/random_train`; the other PPO "
        "checkpoints were trained without faults. Regenerate with `mg-eval reproduce faults --out docs/results --report docs/results.md`.", "",
    ]
    figures, results = [], {"numbers": numbers}
    for preset in PRESETS:
        table = numbers[preset]
        pols = [p for p in POLICIES if all(p in table[s] for s in table)]
        head = "| scenario | " + " | ".join(pols) + " | failures |"
        rule = "|" + "---|" * (2 + len(pols))
        body += [f"### Preset `{preset}`", "", "Episode cost (mean ± 95 % CI over seeds; no ± where every seed "
                 "gives the same cost):", "", head, rule]
        for sc, row in table.items():
            cost = [f"{_cell(row[p]['episode_cost'])} ± {_cell(row[p]['episode_cost_ci95'])}"
                    if row[p]["episode_cost_ci95"] > 0 else _cell(row[p]["episode_cost"]) for p in pols]
            fails = sum(row[p]["n_failed"] for p in pols)
            body.append(f"| {sc.replace('faults/', '')} | " + " | ".join(cost) + f" | {fails} |")
        body += ["", "RMS voltage deviation |V_i - V_ref,i| (% of V_ref, mean over seeds):", "",
                 head.replace(" failures |", " worst max dev (%) |"), rule]
        for sc, row in table.items():
            worst = max(row[p]["v_max_dev_pct"] for p in pols)
            body.append(f"| {sc.replace('faults/', '')} | " + " | ".join(_cell(row[p]["v_rms_dev_pct"]) for p in pols)
                        + f" | {_cell(worst)} |")
        body += ["", *exchange_table(table), ""]
        if plots:
            fig = figures_dir / f"faults_cost_{preset}.png"
            plot_costs(numbers, preset, fig)
            figures.append(rel(fig))
            body += [f"![fault scenarios, {preset}]({rel(fig)})", ""]
    if plots:
        from mg_envs.evaluation.plots import plot_comparison

        for (preset, scenario), runs in trajs.items():
            if preset != "paper":
                continue
            fig = figures_dir / f"faults_{scenario.split('/')[-1]}_{preset}.png"
            plot_comparison(runs, fig, title=f"{scenario} (preset {preset}, seed {seed})")
            figures.append(rel(fig))
            body += [f"![{scenario}]({rel(fig)})", ""]
    for key, why in numbers["skipped"].items():
        body.append(f"- {key} not run: {why}")
    section = Section("k", "(k) Controllers under communication faults, noise and trips (not in the paper)",
                      "The paper assumes perfect communication and measurements; these fault scenarios are ours.",
                      body, figures, marker=MARKER)
    return section, results


def faults_report(request) -> Path:
    """Every controller under communication faults, noise and trips (both presets; item (k) of ``paper``).

    The ``mg_envs.reports`` entry point ``faults`` (``mg-eval reproduce faults``): writes the section
    between ``<!-- fault-results -->`` markers of the report (default ``OUT/faults.md``; with
    ``--report docs/results.md`` it replaces that block of the paper report), its figures and
    ``OUT/faults.json``. ``--quick`` runs one seed per scenario (two for the random split).
    """
    return section_report(request, "faults", fault_results_section,
                          what="the paper grid on both presets (paper and stressed) with the phasor physics")

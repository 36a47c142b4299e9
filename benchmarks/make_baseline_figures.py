"""The figures and the results of docs/baselines.md: one script, one results file.

Computes everything the page reports, writes it to a results file (default
``benchmarks/results_baselines.json``) and draws the PNG figures into ``docs/figures/``; the
page's generated blocks are written from the results file by ``benchmarks/baselines_docs.py``
(through ``benchmarks/update_docs.py``). What it computes:

* ``validation``: the shipped bundles' validation blocks (one-step and multi-step errors,
  eigenvalues) for both presets and both shipped observable sets, with their summaries;
* ``closed_loop``: droop, consensus (k_q = 0.5 and 0) and Koopman-DMPC (paper and offset-free
  formulations, H_p = 3 and 10) on load_step, line_switch and comm_change, both presets: the
  worst deviation 5 s after the event, the worst over the episode, droop's spread;
* ``consensus``: the consensus controller's equilibria (k_q = 0 and 0.5, longer runs);
* ``exchange``: Koopman-DMPC with 0, 1 and 2 exchange rounds (closed loop and cycle time, the
  median over ``timing_repeats`` identical episodes) and the locality check;
* ``nmpc``: the NMPC on each solver against Koopman-DMPC in matched pairs, and droop, with the
  solver time per inverter and step;

each policy with what it is held to (box, horizon, cost weights). Times depend on the machine's
load: the load average before and after each timed part is recorded. Run from the repository
root (needs matplotlib for the figures, ``pip install mg-envs[plot]``; a few minutes on two
cores, most of it the NMPC runs)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/make_baseline_figures.py --out benchmarks/results_baselines.json
    PYTHONPATH=. python benchmarks/make_baseline_figures.py --quick --out /tmp/results_baselines.json --no-figures
    PYTHONPATH=. python benchmarks/update_docs.py      # the blocks of docs/baselines.md (and every other page)

``--quick`` runs one timing repeat, only the SQP NMPC and short consensus runs: a check that the
script runs, not the page's numbers.

This file computes the numbers; ``baseline_figures.py`` draws the figures from the shipped models
and from the closed-loop runs computed here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from baselines.consensus import consensus_policy  # noqa: E402
from baselines.droop import droop_policy  # noqa: E402
from baselines.identification import collect_identification_data  # noqa: E402
from baselines.koopman import EXCITATION_V, OBSERVABLE_SETS, load_bundle  # noqa: E402
from baselines.koopman_dmpc import koopman_dmpc_policy  # noqa: E402
from baselines.nmpc import nmpc_policy  # noqa: E402
from baselines.observables import get_observables  # noqa: E402
from mg_envs.evaluation.metrics import q_sharing_error  # noqa: E402
from mg_envs.policy.messages import GraphChannel  # noqa: E402
from mg_envs.microgrid_v0 import parallel_env  # noqa: E402
from mg_envs.policy import PolicyStepper, make_context, rollout  # noqa: E402
from mg_envs.scenarios import load_scenario  # noqa: E402
from benchmarks.bench_controllers import held_to_mpc, machine_info  # noqa: E402

PRESETS = ("paper", "stressed")
SCENARIOS = ("load_step", "line_switch", "comm_change")
EVENT_T_S = 5.0


# --- model validation -------------------------------------------------------------------------

def validation_data() -> dict:
    """The shipped bundles' validation blocks, per preset, observable set and inverter, with the
    eigenvalue summaries the page quotes."""
    rows = []
    for preset in PRESETS:
        for obs in OBSERVABLE_SETS:
            val = load_bundle(preset, obs).validation
            for inv in val["inverters"]:
                eig = np.asarray(inv["eigenvalues_re"]) + 1j * np.asarray(inv["eigenvalues_im"])
                mods = np.sort(np.abs(eig))
                rows.append({
                    "preset": preset, "observables": obs, "agent": inv["agent"],
                    "one_step_rmse_v": inv["one_step_rmse_v"], "one_step_max_rel_pct": inv["one_step_max_rel_pct"],
                    "multi_step_mean_rel_pct_at_horizon": inv["multi_step_mean_rel_pct"][-1],
                    "multi_step_max_rel_pct": max(inv["multi_step_max_rel_pct"]),
                    "spectral_radius": inv["spectral_radius"], "second_largest_abs_eig": float(mods[-2]),
                    "smallest_abs_eig": float(mods[0]), "max_abs_imag_eig": float(np.abs(eig.imag).max())})
            horizon_s = val["horizon_s"]
    return {"horizon_s": horizon_s, "rows": rows}


def identification_data(preset: str = "paper"):
    """The shipped bundles' data (seed 0) at T_s = 0.1 s, split as ``identify`` splits it."""
    data = collect_identification_data(preset, seed=0, amplitude_v=EXCITATION_V[preset]).resample(0.1)
    return data.split(load_scenario("identification").excitation.validation_fraction)


def rank_data(fit) -> list[dict]:
    """Numerical rank of the column-scaled Psi(X) on the fit windows (every inverter), per set."""
    out = []
    for name in (*OBSERVABLE_SETS, "rich"):
        obs = get_observables(name)
        ranks = []
        for i in range(fit.v.shape[2]):
            xs, _ = fit.local(i)
            psi = obs(np.concatenate([x[:-1] for x in xs]))
            ranks.append(int(np.linalg.matrix_rank(psi / np.sqrt(np.mean(psi**2, axis=0)))))
        out.append({"observables": name, "n_lift": int(obs.n_lift), "ranks": sorted(set(ranks)),
                    "shipped": name in OBSERVABLE_SETS})
    return out


# --- closed loop ------------------------------------------------------------------------------

def worst_dev_pct_after_event(tr, delay_s: float = 5.0) -> float:
    k = int(np.argmin(np.abs(tr.t_s - (EVENT_T_S + delay_s))))
    return float(np.max(np.abs(tr.v[k] - tr.v_ref_v) / tr.v_ref_v) * 100)


def closed_loop_policies() -> dict:
    """The closed-loop table's rows: label -> (policy for a preset, what it is held to for a V_ref)."""
    none = {"box_v": None, "horizon": None, "weights": None}
    policies = {"droop": (lambda preset: droop_policy(), lambda v_ref: {**none, "input_v": 0.0}),
                "consensus (k_q = 0.5)": (lambda preset: consensus_policy(),
                                          lambda v_ref: {**none, "gains_per_s": {"k_v": 2.0, "k_q": 0.5}}),
                "consensus (k_q = 0)": (lambda preset: consensus_policy(k_q=0.0),
                                        lambda v_ref: {**none, "gains_per_s": {"k_v": 2.0, "k_q": 0.0}})}
    for form in ("paper", "offset_free"):
        for h in (3, 10):
            policies[f"koopman-dmpc {form}, H_p = {h}"] = (
                lambda preset, form=form, h=h: koopman_dmpc_policy(preset=preset, horizon=h, formulation=form),
                lambda v_ref, form=form, h=h: held_to_mpc(h, {}, v_ref, "u" if form == "paper" else "delta_u"))
    return policies


def closed_loop_runs() -> dict:
    return {(name, preset, sc): rollout(make(preset), scenario=sc, preset=preset)
            for name, (make, _) in closed_loop_policies().items() for preset in PRESETS for sc in SCENARIOS}


def _dev_pct(tr) -> np.ndarray:
    return (tr.v / tr.v_ref_v - 1) * 100


def closed_loop_data(runs: dict) -> dict:
    """Worst |V - V_ref| / V_ref 5 s after the event and over the episode, per policy, preset and
    scenario; droop's spread at the end and before the event (with the worst inverter)."""
    names = list(dict.fromkeys(k[0] for k in runs))
    v_ref = float(np.mean(next(iter(runs.values())).v_ref_v))
    held = {name: fn(v_ref) for name, (_, fn) in closed_loop_policies().items() if name in names}
    after = {n: {p: {s: worst_dev_pct_after_event(runs[n, p, s]) for s in SCENARIOS} for p in PRESETS} for n in names}
    episode = {n: {p: {s: float(np.max(np.abs(_dev_pct(runs[n, p, s])[1:]))) for s in SCENARIOS} for p in PRESETS}
               for n in names}
    droop = {}
    for preset in PRESETS:
        droop[preset] = {}
        for sc in SCENARIOS:
            tr = runs["droop", preset, sc]
            dev = _dev_pct(tr)
            before = (tr.t_s >= 1) & (tr.t_s < EVENT_T_S)
            droop[preset][sc] = {"final_min_pct": float(dev[-1].min()), "final_max_pct": float(dev[-1].max()),
                                 "final_worst_agent": tr.agents[int(np.argmax(np.abs(dev[-1])))],
                                 "final_best_agent": tr.agents[int(np.argmin(np.abs(dev[-1])))],
                                 "before_event_min_pct": float(dev[before].min()),
                                 "before_event_max_pct": float(dev[before].max()),
                                 "before_event_worst_agent": tr.agents[int(np.argmax(np.abs(dev[before]).max(axis=0)))]}
    return {"event_t_s": EVENT_T_S, "check_t_s": EVENT_T_S + 5.0, "policies": names, "held_to": held,
            "worst_dev_pct_5s_after_event": after, "worst_dev_pct_over_episode": episode, "droop": droop,
            "band_frac": 0.05}


# --- consensus ---------------------------------------------------------------------------------

def _load_step(duration_s: float):
    sc = load_scenario("load_step")
    return sc if duration_s == sc.duration_s else replace(sc, name=f"load_step_{duration_s:g}s", duration_s=duration_s)


def consensus_data(quick: bool = False) -> dict:
    """What tests/test_consensus.py checks, measured: the equilibria with k_q = 0 and k_q = 0.5."""
    long = 12.0 if quick else 30.0
    cases = ((0.0, "paper", 10.0), (0.0, "stressed", 12.0 if quick else 20.0),
             (0.0, "paper", long), (0.0, "stressed", long), (0.5, "paper", long), (0.5, "stressed", long))
    runs = {(k_q, preset, d): rollout(consensus_policy(k_v=2.0, k_q=k_q), scenario=_load_step(d), preset=preset)
            for k_q, preset, d in cases}
    out = {"k_v": 2.0, "k_q": 0.5, "long_run_s": long, "sharing_window_s": 5.0, "k_q0": {}, "k_q05": {},
           "largest_u_v": {}, "u_max_v": 0.1 * 120 * math.sqrt(2)}
    for _, preset, d in cases[:2]:
        tr = runs[0.0, preset, d]
        err = np.abs(tr.v - tr.v_ref_v).max(axis=1)
        out["k_q0"][preset] = [{"t_s": t, "worst_abs_dev_v": float(err[np.argmin(np.abs(tr.t_s - t))])}
                               for t in (10.0, 15.0, 20.0) if t <= d]
    for preset in PRESETS:
        shared, unshared = runs[0.5, preset, long], runs[0.0, preset, long]
        dev = shared.v[-1] - shared.v_ref_v
        last = shared.t_s >= long - 5.0
        e_shared, _ = q_sharing_error(shared.q[last], shared.n_v_per_var)
        e_unshared, _ = q_sharing_error(unshared.q[last], unshared.n_v_per_var)
        out["k_q05"][preset] = {"abs_mean_dev_v": float(abs(dev.mean())), "max_abs_dev_v": float(np.abs(dev).max()),
                                "sharing_err_kq0_v": float(e_unshared), "sharing_err_kq05_v": float(e_shared)}
        out["largest_u_v"][preset] = float(max(np.abs(tr.u).max() for (k, p, d), tr in runs.items() if p == preset))
    return out


# --- Koopman-DMPC with exchange rounds -----------------------------------------------------------

EXCHANGE_SCENARIOS = ("load_step", "comm_change")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def exchange_data(rounds=(0, 1, 2), horizon: int = 3, timing_repeats: int = 3) -> dict:
    """Final worst deviation, RMS consensus error and cycle time for exchange_rounds = 0, 1, 2.

    The episodes are deterministic; the cycle time (per inverter and step, the exchange rounds'
    re-solves included) is the median over ``timing_repeats`` identical episodes.
    """
    load_before, rows = _load(), []
    for preset in PRESETS:
        v_ref = None
        for sc in EXCHANGE_SCENARIOS:
            for r in rounds:
                cycles = []
                for _ in range(timing_repeats):
                    policy = koopman_dmpc_policy(preset=preset, horizon=horizon, exchange_rounds=r)
                    tr = rollout(policy, scenario=sc, preset=preset, seed=0)
                    cycles.append(tr.cycle_time_s.ravel())
                m = tr.metrics()
                v_ref = float(np.mean(tr.v_ref_v))
                rows.append({"preset": preset, "scenario": sc, "exchange_rounds": r,
                             "final_dev_pct": float(np.abs(tr.v[-1] / tr.v_ref_v - 1).max() * 100),
                             "consensus_err_rms_v": float(m["consensus_err_rms_v"]),
                             "episode_worst_dev_pct": float(np.abs(tr.v[1:] / tr.v_ref_v - 1).max() * 100),
                             "cycle_median_us": float(np.median(np.concatenate(cycles)) * 1e6),
                             "failures": int(policy.n_failures),
                             "left_band": bool(np.max(np.abs(tr.v[1:] / tr.v_ref_v - 1)) > 0.05)})
    return {"horizon": horizon, "formulation": "offset_free", "timing_repeats": timing_repeats,
            "held_to": held_to_mpc(horizon, {}, v_ref), "rows": rows,
            "load_average_before": load_before, "load_average_after": _load()}


def locality_data(rounds=(0, 1, 2), i: int = 0) -> dict:
    """Does inverter i's action depend on a non-neighbour's observation? (as in
    tests/test_koopman_dmpc.py: the non-neighbours' observations are forged, the env is driven by
    the honest policy's actions; load_step, paper preset, H_p = 3)."""
    rows = []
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
        rows.append({"exchange_rounds": r, "first_change_step": first, "max_abs_action_change": worst, "steps": k})
    return {"scenario": "load_step", "preset": "paper", "agent": agents[i],
            "forged": [agents[j] for j in strangers], "rows": rows}


# --- NMPC ---------------------------------------------------------------------------------------

def nmpc_data(solvers=("sqp", "ipopt", "slsqp")) -> dict:
    """NMPC against Koopman-DMPC in matched pairs (same cost, settings and offset-free mechanism), seed 0.

    Each row records what the policy is held to: the scenario's controller block (on
    ``nmpc_compare``), else Koopman-DMPC's defaults, with H_p = 3 where the block sets none.
    """
    extra = [f"nmpc-{s}" for s in solvers if s != "sqp"]
    cases = [(sc, preset, name) for sc, preset in (("load_step", "paper"), ("load_step", "stressed"))
             for name in ("koopman-dmpc", "nmpc", *extra, "koopman-dmpc-paper", "nmpc-paper")]
    cases += [("nmpc_compare", "paper", name) for name in ("droop", "nmpc", *extra)]
    makers = {"droop": lambda preset: droop_policy(),
              "koopman-dmpc": lambda preset: koopman_dmpc_policy(preset=preset),
              "koopman-dmpc-paper": lambda preset: koopman_dmpc_policy(preset=preset, formulation="paper"),
              "nmpc": lambda preset: nmpc_policy(),
              "nmpc-paper": lambda preset: nmpc_policy(formulation="paper"),
              "nmpc-ipopt": lambda preset: nmpc_policy(solver="ipopt"),
              "nmpc-slsqp": lambda preset: nmpc_policy(solver="slsqp")}
    load_before, rows = _load(), []
    for sc, preset, name in cases:
        policy = makers[name](preset)
        tr = rollout(policy, scenario=sc, preset=preset, seed=0)
        m = tr.metrics()
        dev = np.abs(tr.v / tr.v_ref_v - 1) * 100
        solve = m["solver_time_per_inverter_us_median"]
        block = dict(load_scenario(sc).controller)
        settings = {k: float(block[k]) for k in ("q_weight", "r_weight", "s_weight", "v_min_v", "v_max_v") if k in block}
        held = (None if name == "droop" else
                held_to_mpc(int(block.get("horizon", 3)), settings, float(np.mean(tr.v_ref_v)),
                            "u" if name.endswith("-paper") else "delta_u"))
        rows.append({"scenario": sc, "preset": preset, "policy": name, "solver": getattr(policy, "solver", None),
                     "held_to": held or {"box_v": None, "horizon": None, "weights": None, "input_v": 0.0},
                     "final_dev_pct": float(dev[-1].max()), "max_dev_pct": float(dev[1:].max()),
                     "rms_dev_pct": float(m["v_rms_dev_pct"]), "episode_cost": float(m["episode_cost"]),
                     "solver_median_us": float(solve) if np.isfinite(solve) else None,
                     "failures": int(getattr(policy, "n_failures", 0)),
                     "final_v_min_v": float(tr.v[-1].min()), "final_v_max_v": float(tr.v[-1].max()),
                     "v_ref_v": float(np.mean(tr.v_ref_v))})
    return {"rows": rows, "load_average_before": load_before, "load_average_after": _load()}


def run(quick: bool = False) -> tuple[dict, dict, tuple]:
    """Every result of the page (see the module docstring) as one JSON-serialisable dict, with the
    closed-loop runs and the identification split the figures draw."""
    t0, load_start = time.perf_counter(), _load()
    split = identification_data("paper")
    out = {"benchmark": "baseline_results", "quick": quick, "seed": 0,
           "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine_info(),
           "load_average_start": load_start, "validation": validation_data(), "rank": rank_data(split[0])}
    runs = closed_loop_runs()
    out["closed_loop"] = closed_loop_data(runs)
    out["consensus"] = consensus_data(quick)
    out["exchange"] = exchange_data(timing_repeats=1 if quick else 3)
    out["locality"] = locality_data()
    out["nmpc"] = nmpc_data(("sqp",) if quick else ("sqp", "ipopt", "slsqp"))
    out["load_average_end"] = _load()
    out["wall_time_s"] = round(time.perf_counter() - t0, 1)
    return out, runs, split


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_baselines.json",
                        help="the results file (default: benchmarks/results_baselines.json)")
    parser.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures", help="where the PNG figures go")
    parser.add_argument("--no-figures", action="store_true", help="write the results file only (no matplotlib)")
    parser.add_argument("--quick", action="store_true",
                        help="one timing repeat, the SQP NMPC only, short consensus runs: a check, not the page's numbers")
    args = parser.parse_args(argv)
    result, runs, split = run(args.quick)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out} ({result['wall_time_s']} s; load average {result['load_average_end'][0]} at the end)")
    if not args.no_figures:
        from benchmarks.baseline_figures import figure_closed_loop, figure_eigenvalues, figure_multistep, figure_prediction

        args.figures.mkdir(parents=True, exist_ok=True)
        paths = [figure_prediction(args.figures, split), figure_eigenvalues(args.figures),
                 figure_multistep(args.figures), figure_closed_loop(args.figures, runs)]
        print("figures:", *(str(p) for p in paths), sep="\n  ")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Every controller in one process: time per step and closed-loop cost, printed as JSON.

Controllers: Koopman-DMPC (OSQP), the NMPC on each of its solvers (CasADi ``sqpmethod``,
CasADi IPOPT, SciPy SLSQP), consensus, the shipped PPO checkpoint (through
``agents.load_policy``) and droop as the reference without secondary control. Scenarios:
``nmpc_compare`` (the paper's comparison table: paper preset, T_s = 0.01 s, H_p = 10, its box)
and ``load_step`` on the stressed preset (T_s = 0.1 s). Koopman-DMPC and the NMPCs take the
same settings from the scenario's ``controller`` block and the same horizon (the block's, else
Koopman-DMPC's H_p = 3), so each NMPC solves the DMPC's problem with the nonlinear model.

Times, all from ``time.perf_counter`` in this process, median and p99 in microseconds:

* ``fleet_act``: the wall time of ``policy.act`` for the whole fleet, every controller
  (``Trajectory.act_time_fleet_s``, timed by :func:`mg_envs.policy.rollout` as for any policy);
* ``cycle_per_inverter``: one inverter's own controller per step, where each inverter's
  controller runs separately (a :class:`mg_envs.policy.DistributedPolicy`; none for PPO, whose
  one batched forward pass serves every inverter);
* ``solver_per_inverter``: the solver's own time as the local controller reports it
  (``last_solver_time_s``; OSQP's ``info.solve_time`` for Koopman-DMPC).

Closed loop (first episode; every episode of a controller is identical but for its timing):
episode cost (the env's common cost, the same weights for every controller, with its voltage,
input and consensus terms), RMS voltage deviation, settling time, the time outside the MPCs'
voltage box (``mg_envs.evaluation.metrics.time_outside_box_s``: the scenario's controller box, else
0.95-1.05 V_ref), solver failures and whether the run is *competent* (:func:`competence`).
Each controller's ``held_to`` records what it is held to: the MPCs their box, horizon and cost
weights (the controller block, else Koopman-DMPC's defaults), PPO its training reward (no box),
consensus its gains, droop nothing. The speed-up is stated against the **fastest competent**
NMPC, beside the paper's 0.5700 s / 0.2098 s. Episodes run round-robin over the controllers
(repeat by repeat), so a change of the machine's load hits every controller alike; one short
warm-up episode per controller first (numba, CasADi code generation, torch).

Run from the repository root (the full run takes about 2-3 minutes on 2 cores)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_controllers.py --out benchmarks/results_controllers.json
    PYTHONPATH=. python benchmarks/update_docs.py     # the tables in README.md and docs/results.md
    PYTHONPATH=. python benchmarks/bench_controllers.py --quick   # a short check that it runs

stdout is one JSON object; progress lines go to stderr.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from baselines.consensus import consensus_policy  # noqa: E402
from baselines.droop import droop_policy  # noqa: E402
from baselines.koopman import identify, load_bundle  # noqa: E402
from baselines.koopman_dmpc import KoopmanMpcController, koopman_dmpc_policy  # noqa: E402
from baselines.mpc_settings import BOX_FRAC_OF_V_REF  # noqa: E402
from baselines.nmpc import nmpc_policy  # noqa: E402
from mg_envs.evaluation.metrics import BOX_TOL_V, episode_cost, time_outside_box_s  # noqa: E402
from mg_envs.policy import rollout  # noqa: E402
from mg_envs.sim.reward import RewardWeights  # noqa: E402
from mg_envs.scenarios import load_scenario  # noqa: E402

PAPER_KOOPMAN_CYCLE_S, PAPER_NMPC_CYCLE_S = 0.2098, 0.5700
#: (scenario, preset): the paper's comparison table and the stressed load step.
CASES = (("nmpc_compare", "paper"), ("load_step", "stressed"))
#: Koopman-DMPC's horizon where the scenario's controller block sets none (the paper's H_p = 3).
DEFAULT_HORIZON = 3
MPC_SETTINGS = ("q_weight", "r_weight", "s_weight", "v_min_v", "v_max_v")
#: Closed-loop criteria of a competent run: 5 s after each event every inverter within this
#: fraction of V_ref (per preset), inside 0.95-1.05 V_ref throughout, finite cost, and at most
#: MAX_FAILURE_FRAC of the solves failed.
SETTLE_TOL_FRAC = {"paper": 0.001, "stressed": 0.005}
SETTLE_AFTER_S = 5.0
BAND_FRAC = 0.05
MAX_FAILURE_FRAC = 0.01
NMPC_SOLVERS = ("sqp", "ipopt", "slsqp")


def log(msg: str) -> None:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    print(f"[bench_controllers {time.strftime('%H:%M:%S')} load {load:.2f}] {msg}", file=sys.stderr, flush=True)


def stats_us(times_s) -> dict:
    """Median and p99 (numpy's linear percentile) in µs of the finite entries; NaN if none."""
    x = np.asarray(times_s, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median_us": math.nan, "p99_us": math.nan, "n": 0}
    return {"median_us": round(float(np.median(x)) * 1e6, 2), "p99_us": round(float(np.percentile(x, 99)) * 1e6, 2),
            "n": int(x.size)}


def competence(traj, preset: str, n_failures: int, n_solves: int) -> dict:
    """Whether a closed-loop run meets the criteria (see SETTLE_TOL_FRAC), with the reasons.

    Every criterion that the run's length allows is checked; an event with less than
    ``SETTLE_AFTER_S`` of the run after it cannot be judged and is listed as not judged.
    """
    m = traj.metrics()
    ref = np.asarray(traj.v_ref_v, dtype=float)
    v = traj.v[1:]
    dev = np.abs(v - ref) / ref
    reasons, judged = [], []
    if traj.failure or not np.isfinite(m["episode_cost"]):
        reasons.append(f"failure or non-finite cost ({traj.failure or m['episode_cost']})")
    if not np.all(np.isfinite(v)) or np.max(dev) > BAND_FRAC:
        reasons.append(f"left 0.95-1.05 V_ref (worst {100 * float(np.nanmax(dev)):.2f} %)")
    if n_solves and n_failures > MAX_FAILURE_FRAC * n_solves:
        reasons.append(f"{n_failures} of {n_solves} solves failed")
    tol = SETTLE_TOL_FRAC.get(preset, SETTLE_TOL_FRAC["stressed"])
    for te in traj.event_times_s:
        t_check = te + SETTLE_AFTER_S
        if t_check > traj.t_s[-1] + 1e-9:
            judged.append(f"event at {te:g} s not judged (run ends at {traj.t_s[-1]:g} s)")
            continue
        k = int(np.searchsorted(traj.t_s, t_check - 1e-9))
        worst = float(np.max(np.abs(traj.v[k] - ref) / ref))
        if worst > tol:
            reasons.append(f"{100 * worst:.3f} % off V_ref {SETTLE_AFTER_S:g} s after the event at {te:g} s "
                           f"(criterion {100 * tol:g} %)")
    return {"competent": not reasons, "reasons": reasons, "notes": judged}


@dataclass
class Controller:
    name: str
    kind: str  # "koopman", "nmpc", "other"
    make: Callable[[], Any] | None
    unavailable: str | None = None
    held_to: dict | None = None  # what the controller is held to (see held_to_mpc and the others)


def _signature_defaults(fn, names) -> dict:
    params = inspect.signature(fn).parameters
    return {n: params[n].default for n in names}


def held_to_mpc(horizon: int, settings: dict, v_ref_v: float, input_term: str = "delta_u") -> dict:
    """The box (V), horizon and cost weights an MPC runs with: the scenario's controller block,
    else Koopman-DMPC's defaults (its signature and ``BOX_FRAC_OF_V_REF``), as both MPCs resolve them."""
    d = _signature_defaults(KoopmanMpcController, ("q_weight", "r_weight", "s_weight"))
    box = [float(settings.get("v_min_v", BOX_FRAC_OF_V_REF[0] * v_ref_v)),
           float(settings.get("v_max_v", BOX_FRAC_OF_V_REF[1] * v_ref_v))]
    return {"box_v": box, "box_from": "controller block" if "v_min_v" in settings else "default 0.95-1.05 V_ref",
            "horizon": horizon, "weights": {"q": float(settings.get("q_weight", d["q_weight"])),
                                            "r": float(settings.get("r_weight", d["r_weight"])),
                                            "s": float(settings.get("s_weight", d["s_weight"])),
                                            "input_term": input_term}}


def held_to_ppo(checkpoint: str) -> dict:
    """PPO is held to its training reward only (weights from the checkpoint's summary), no box.

    ``checkpoint``: the stem of a shipped checkpoint, e.g. ``ppo_shared_paper``.
    """
    summary = json.loads((ROOT / "agents" / "checkpoints" / f"{checkpoint}.train.json").read_text())["train"]
    w = RewardWeights.from_any({"r": summary["r_weight"]})
    return {"box_v": None, "horizon": None,
            "weights": {"q": w.q, "r": w.r, "s": w.s, "input_term": w.input_term},
            "band_penalty_outside_frac": w.band_frac,
            "trained_on": {"scenario": summary["scenario"], "control_period_s": 0.1, "gamma": summary["gamma"]}}


def koopman_bundle(preset: str, control_period_s: float, quick: bool):
    """The shipped bundle at its T_s, else models identified afresh at ``control_period_s``."""
    bundle = load_bundle(preset)
    if abs(bundle.control_period_s - control_period_s) < 1e-12:
        return bundle
    log(f"identifying Koopman models for {preset} at T_s = {control_period_s:g} s")
    return identify(preset, control_period_s=control_period_s, n_windows=4 if quick else None)


def checkpoint_policy(preset: str):
    path = ROOT / "agents" / "checkpoints" / f"ppo_shared_{preset}.zip"
    from agents import load_policy

    return load_policy(path)


def controllers(scenario: str, preset: str, quick: bool, v_ref_v: float) -> list[Controller]:
    sc = load_scenario(scenario)
    block = dict(sc.controller)
    horizon = int(block.get("horizon", DEFAULT_HORIZON))
    settings = {k: float(block[k]) for k in MPC_SETTINGS if k in block}
    mpc = held_to_mpc(horizon, settings, v_ref_v)
    bundle = koopman_bundle(preset, sc.control_period_s, quick)
    out = [Controller("koopman-dmpc (OSQP)", "koopman",
                      lambda: koopman_dmpc_policy(bundle, horizon=horizon, **settings), held_to=mpc)]
    for solver in NMPC_SOLVERS:
        make = (lambda s=solver: nmpc_policy(horizon=horizon, solver=s, **settings))
        try:
            make()
        except (ImportError, ValueError) as exc:  # the solver is not installed
            out.append(Controller(f"nmpc-{solver}", "nmpc", None, f"{type(exc).__name__}: {exc}", held_to=mpc))
            continue
        out.append(Controller(f"nmpc-{solver}", "nmpc", make, held_to=mpc))
    gains = _signature_defaults(consensus_policy, ("k_v", "k_q"))
    out.append(Controller("consensus", "other", consensus_policy,
                          held_to={"box_v": None, "horizon": None, "weights": None, "gains_per_s": gains}))
    try:
        ppo = checkpoint_policy(preset)  # loaded once; every episode starts with its reset
        out.append(Controller(f"ppo ({preset} checkpoint)", "other", lambda: ppo, held_to=held_to_ppo(f"ppo_shared_{preset}")))
    except (ImportError, FileNotFoundError, ValueError) as exc:
        out.append(Controller(f"ppo ({preset} checkpoint)", "other", None, f"{type(exc).__name__}: {exc}"))
    out.append(Controller("droop", "other", droop_policy,
                          held_to={"box_v": None, "horizon": None, "weights": None, "input_v": 0.0}))
    return out


def cost_terms(traj) -> dict:
    """The common episode cost split into its voltage, input and consensus terms (same weights)."""
    w = RewardWeights.from_any(traj.weights)
    only = {"voltage": {"r": 0.0, "s": 0.0}, "input": {"q": 0.0, "s": 0.0}, "consensus": {"q": 0.0, "r": 0.0}}
    base = {"q": w.q, "r": w.r, "s": w.s, "input_term": w.input_term}
    return {k: float(episode_cost(traj.v, traj.u, traj.lv, traj.v_ref_v, {**base, **z})) for k, z in only.items()}


def run_case(scenario: str, preset: str, repeats: int, max_cycles: int | None, quick: bool) -> dict:
    probe = rollout(droop_policy(), scenario=scenario, preset=preset, seed=0, max_cycles=1)
    v_ref, weights = float(np.mean(probe.v_ref_v)), RewardWeights.from_any(probe.weights)
    ctrls = controllers(scenario, preset, quick, v_ref)
    box = next(c.held_to["box_v"] for c in ctrls if c.kind == "koopman")
    live = [c for c in ctrls if c.make is not None]
    policies = {c.name: c.make() for c in live}
    for c in live:  # warm-up, not timed
        rollout(policies[c.name], scenario=scenario, preset=preset, seed=0, max_cycles=3)
    first, times = {}, {c.name: {"fleet_act": [], "cycle_per_inverter": [], "solver_per_inverter": []} for c in live}
    for rep in range(repeats):
        for c in live:
            traj = rollout(policies[c.name], scenario=scenario, preset=preset, seed=0, max_cycles=max_cycles)
            for key, arr in (("fleet_act", traj.act_time_fleet_s), ("cycle_per_inverter", traj.cycle_time_s),
                             ("solver_per_inverter", traj.solver_time_s)):
                times[c.name][key].append(np.asarray(arr, dtype=float).ravel())
            if rep == 0:
                first[c.name] = (traj, int(getattr(policies[c.name], "n_failures", 0)))
        log(f"{scenario} ({preset}): repeat {rep + 1}/{repeats} done")
    rows = {}
    for c in ctrls:
        if c.make is None:
            rows[c.name] = {"kind": c.kind, "available": False, "unavailable": c.unavailable, "held_to": c.held_to}
            continue
        traj, n_fail = first[c.name]
        m = traj.metrics()
        n_solves = traj.actions.size if c.kind in ("koopman", "nmpc") else 0
        rows[c.name] = {
            "kind": c.kind, "available": True, "policy": traj.policy, "held_to": c.held_to,
            **{key: stats_us(np.concatenate(arrs)) for key, arrs in times[c.name].items()},
            "episode_cost": m["episode_cost"], "cost_terms": cost_terms(traj),
            # the record's first sample is the initial state, before any input: not the controller's
            "time_outside_box_s": time_outside_box_s(traj.t_s[1:], traj.v[1:], box[0], box[1]),
            "episode_s": float(traj.t_s[-1] - traj.t_s[0]), "v_rms_dev_pct": m["v_rms_dev_pct"],
            "v_max_dev_pct": m["v_max_dev_pct"], "settling_time_max_s": m["settling_time_max_s"],
            "solver_failures_first_episode": n_fail,
            **competence(traj, preset, n_fail, n_solves),
        }
    sc = load_scenario(scenario)
    w = weights
    return {"scenario": scenario, "preset": preset, "control_period_s": sc.control_period_s,
            "horizon": int(dict(sc.controller).get("horizon", DEFAULT_HORIZON)), "v_ref_v": v_ref,
            "box_v": box, "box_tol_v": BOX_TOL_V,
            "cost_weights": {"q": w.q, "r": w.r, "s": w.s, "input_term": w.input_term},
            "steps_per_episode": int(first[live[0].name][0].actions.shape[0]) if live else 0,
            "repeats": repeats, "controllers": rows, "speedup": speedup(rows)}


def speedup(rows: dict) -> dict:
    """Koopman-DMPC against the fastest competent NMPC (by median cycle per inverter)."""
    dmpc = next((r for r in rows.values() if r["kind"] == "koopman" and r["available"]), None)
    nmpcs = {n: r for n, r in rows.items() if r["kind"] == "nmpc" and r["available"]}
    competent = {n: r for n, r in nmpcs.items() if r["competent"]}
    out = {"paper_ratio": round(PAPER_NMPC_CYCLE_S / PAPER_KOOPMAN_CYCLE_S, 3),
           "paper_koopman_cycle_s": PAPER_KOOPMAN_CYCLE_S, "paper_nmpc_cycle_s": PAPER_NMPC_CYCLE_S,
           "competent_nmpc": sorted(competent), "not_competent_nmpc": sorted(set(nmpcs) - set(competent))}
    if dmpc is None or not competent:
        out["fastest_competent_nmpc"] = None
        return out
    name = min(competent, key=lambda n: competent[n]["cycle_per_inverter"]["median_us"])
    fast = competent[name]
    out["fastest_competent_nmpc"] = name
    for what in ("cycle_per_inverter", "solver_per_inverter", "fleet_act"):
        num, den = fast[what]["median_us"], dmpc[what]["median_us"]
        out[f"{what}_ratio"] = round(num / den, 2) if den and np.isfinite(num / den) else math.nan
    return out


def machine_info() -> dict:
    import platform

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    info = {"cpu": cpu, "n_cpus": os.cpu_count(), "python": sys.version.split()[0], "numpy": np.__version__,
            "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS")}
    for mod in ("scipy", "osqp", "casadi", "torch"):
        try:
            info[mod] = __import__(mod).__version__
        except ImportError:
            info[mod] = None
    return info


def json_clean(obj):
    """NaN -> None and inf -> "inf" so the output is strict JSON."""
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return None if math.isnan(x) else ("inf" if x == math.inf else "-inf" if x == -math.inf else x)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat of 20 steps per case (a check that it runs)")
    parser.add_argument("--repeats", type=int, default=None, help="episodes per controller and case (default 3)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON to this file")
    args = parser.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    if repeats < 1:
        parser.error(f"--repeats {repeats}: expected an integer >= 1")
    max_cycles = 20 if args.quick else None
    load_before, t0 = list(os.getloadavg()), time.perf_counter()
    cases = [run_case(sc, preset, repeats, max_cycles, args.quick) for sc, preset in CASES]
    out = {
        "benchmark": "controllers_time_and_cost", "quick": args.quick,
        "units": "microseconds per control step (fleet_act: all inverters; *_per_inverter: one inverter)",
        "competence_criteria": {"settle_tol_frac": SETTLE_TOL_FRAC, "settle_after_s": SETTLE_AFTER_S,
                                "band_frac": BAND_FRAC, "max_failure_frac": MAX_FAILURE_FRAC},
        "cases": cases, "machine": machine_info(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "generated": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }
    text = json.dumps(json_clean(out), indent=1, allow_nan=False)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

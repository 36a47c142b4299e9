"""Controller cost against grid size: Koopman-DMPC, consensus, droop and the centralised MPC.

For each size N (default 5, 10, 20, 50, 100, 200, 500, 1000 inverters) on the seeded synthetic
grid ``mg_envs.grids.synthetic.synthetic_grid(N, topology, seed)``:

1. identify the per-inverter Koopman models (``baselines.koopman.identify`` on one batched
   simulation of the whole grid, sampled at T_s; timed: ``identification_s``);
2. run every controller in closed loop on a load step (a third of the load buses switch their
   step load on half-way), through :func:`mg_envs.policy.rollout` and nothing else: ``--trials``
   passes over every size and controller, interleaved, each a short warm-up episode and then
   episodes until ``--min-samples`` inverter-steps are timed;
3. record, per controller:

   * ``per_inverter_us``: one inverter's own controller per step (median, p99), alone on the
     core, as on its own inverter: the observations of 10 evenly spaced inverters are recorded
     in the closed loop and replayed through fresh controllers (a controller reads only its own
     observation, so this repeats the closed loop's computation exactly);
   * ``per_inverter_in_fleet_us``: the same controllers timed inside the closed loop by
     :class:`mg_envs.policy.DistributedPolicy`, all N of them taking turns on one core (at large
     N each one finds its data evicted from the caches by the N - 1 others, and Python's
     garbage collector walks every controller's objects);
   * ``fleet_us``: ``policy.act`` for the whole fleet in this one process (median, p99);
   * ``per_agent_step_us = fleet_us / N``: the cost per agent-step on one core;
   * ``dmpc_working_set_us`` (largest N only): the DMPC's per-inverter median when the first k
     of the N controllers take turns on the core, fed their recorded observations: the same
     computation, a growing working set (:func:`working_set_times`);
   * ``latency_us``: the time from measurement to input per step: ``per_inverter_us`` for the
     distributed controllers, ``fleet_us`` for the centralised one (every inverter waits for
     the one solve).

The DMPC target is a per-inverter time independent of N: the script prints the ratio of the
median at the largest N to the one at the smallest and whether it is within 20 %. The JSON goes to
stdout (and ``--out``); progress to stderr. ``benchmarks/make_scale_figures.py`` draws the plot
in docs/figures/ from the JSON. Run (the full sizes take minutes; ``--quick`` checks the script)::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_scale_controllers.py \\
        --out benchmarks/results_scale_controllers.json
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_scale_controllers.py --quick
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from baselines.central_mpc import central_mpc_policy  # noqa: E402
from baselines.consensus import consensus_policy  # noqa: E402
from baselines.droop import droop_policy  # noqa: E402
from baselines.koopman import default_n_windows, identify  # noqa: E402
from baselines.koopman_dmpc import koopman_dmpc_policy  # noqa: E402
from benchmarks.bench_dmpc import load_average, machine_info  # noqa: E402
from mg_envs.evaluation.metrics import timing_stats  # noqa: E402
from mg_envs.policy import rollout  # noqa: E402
from mg_envs.grids.synthetic import synthetic_grid  # noqa: E402

SIZES = (5, 10, 20, 50, 100, 200, 500, 1000)
CONTROLLERS = ("koopman-dmpc", "consensus", "droop", "central-mpc")
TARGET_FRAC = 0.20
#: Inverters (evenly spaced) whose observations are replayed through a controller alone.
REPLAY_INVERTERS = 10


def log(msg: str) -> None:
    print(f"[bench_scale_controllers {time.strftime('%H:%M:%S')}] {msg} (load {load_average()})",
          file=sys.stderr, flush=True)


def load_step_scenario(n_inverters: int, duration_s: float) -> dict:
    """A load step on the synthetic grid: every third backbone bus off until half-way, then its step load."""
    buses = list(range(1, n_inverters + 1, 3))
    t_step = round(duration_s / 2 / 0.1) * 0.1
    return {
        "name": f"synthetic_load_step_{n_inverters}", "duration_s": duration_s, "control_period_s": 0.1,
        "initial": {"loads": {"default": "base", "buses": {str(b): "off" for b in buses}}},
        "events": [{"t_s": t_step, "kind": "load", "buses": buses, "level": "step"}],
    }


def _us(stats: dict) -> dict:
    return {"median": stats["median_s"] * 1e6, "p99": stats["p99_s"] * 1e6}


def prepare_size(n: int, topology: str, seed: int, duration_s: float, horizon: int) -> dict:
    """The synthetic grid of ``n`` inverters, its identified models (timed) and the policy makers."""
    grid = synthetic_grid(n, topology, seed)
    t0 = time.perf_counter()
    bundle = identify("paper", grid=grid, sample_period_s=0.1, n_windows=default_n_windows(n), seed=seed)
    ident_s = time.perf_counter() - t0
    log(f"N = {n}: identified {len(bundle.models)} models on {bundle.n_windows} windows in {ident_s:.1f} s")
    makers = {
        "koopman-dmpc": lambda: koopman_dmpc_policy(bundle, horizon=horizon),
        "consensus": consensus_policy,
        "droop": droop_policy,
        "central-mpc": lambda: central_mpc_policy(bundle, horizon=horizon),
    }
    return {"n": n, "grid": grid, "bundle": bundle, "identification_s": ident_s, "makers": makers,
            "scenario": load_step_scenario(n, duration_s), "samples": {}}


class _Recorder:
    """Stands in for one local controller: records its observations, delegates everything."""

    def __init__(self, inner, log: list):
        self._inner, self._log = inner, log

    def act(self, observation):
        self._log.append(np.array(observation, copy=True))
        return self._inner.act(observation)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def record_observations(policy, sample: list[int]) -> tuple[dict, list]:
    """Make ``policy`` (a DistributedPolicy) record the observations of inverters ``sample``.

    Returns ({index: [observation per step]}, [the PolicyContext, once reset]).
    """
    logs, ctx = {i: [] for i in sample}, []
    reset = policy.reset

    def recording_reset(context):
        reset(context)
        ctx.append(context)
        for i in sample:
            policy.locals[i] = _Recorder(policy.locals[i], logs[i])

    policy.reset = recording_reset
    return logs, ctx


def replay_times(make, context, logs: dict, repeats: int) -> np.ndarray:
    """Per-step times of each sampled inverter's controller, alone, on its recorded observations.

    Each inverter's controller depends on its own observations only, so replaying them through
    a fresh controller repeats exactly the computation of the closed loop, with the controller
    alone on the core: what a controller on its own inverter's processor spends.
    """
    out = []
    for _ in range(repeats):
        policy = make()
        policy.reset(context)
        for i, observations in logs.items():
            ctrl = policy.locals[i]
            for obs in observations:
                t0 = time.perf_counter()
                ctrl.act(obs)
                out.append(time.perf_counter() - t0)
    return np.array(out)


def working_set_times(size: dict, seed: int, min_samples: int) -> dict:
    """The DMPC's per-inverter median when k of the grid's controllers take turns on the core.

    The same N controllers, fed their own recorded observations, are stepped round-robin over
    the first k of them for k = 5, 50, 200, ..., N: the computation per call is the same, only the
    number of controllers sharing the core's caches changes. Returns {k: median us}.
    """
    n, make = size["n"], size["makers"]["koopman-dmpc"]
    policy = make()
    logs, ctx = record_observations(policy, list(range(n)))
    rollout(policy, scenario=size["scenario"], grid=size["grid"], seed=seed)
    out = {}
    for k in sorted({min(k, n) for k in (5, 50, 200, n)}):
        fresh, times = make(), []
        n_steps = len(logs[0])
        for _ in range(max(1, math.ceil(min_samples / (k * n_steps)))):
            fresh.reset(ctx[0])
            ctrls = fresh.locals[:k]
            for t in range(n_steps):
                for i, ctrl in enumerate(ctrls):
                    t0 = time.perf_counter()
                    ctrl.act(logs[i][t])
                    times.append(time.perf_counter() - t0)
        out[str(k)] = float(np.median(times) * 1e6)
    return out


def run_trial(size: dict, name: str, seed: int, min_samples: int) -> None:
    """One trial of controller ``name`` on a prepared size: a warm-up episode, then episodes of
    seeds ``seed, seed + 1, ...`` until ``min_samples`` inverter-steps are timed."""
    n, grid, scenario = size["n"], size["grid"], size["scenario"]
    make = size["makers"][name]
    rollout(make(), scenario=dict(scenario, duration_s=0.5, events=[]), grid=grid, seed=seed)  # warm-up
    n_steps = int(round(scenario["duration_s"] / 0.1))
    rec = size["samples"].setdefault(name, {"fleet": [], "cycle": [], "alone": [], "wall_s": 0.0, "episodes": 0})
    sample = sorted({int(k) for k in np.linspace(0, n - 1, min(REPLAY_INVERTERS, n))})
    t0 = time.perf_counter()
    for rep in range(max(1, math.ceil(min_samples / (n * n_steps)))):
        policy = make()
        logs, ctx = record_observations(policy, sample) if name != "central-mpc" else ({}, [])
        traj = rollout(policy, scenario=scenario, grid=grid, seed=seed + rep)
        if logs:
            reps = max(1, math.ceil(min_samples / (len(sample) * n_steps)))
            rec["alone"].append(replay_times(make, ctx[0], logs, reps))
        rec["fleet"].append(traj.act_time_fleet_s)
        if traj.cycle_time_s is not None and np.isfinite(traj.cycle_time_s).any():
            rec["cycle"].append(traj.cycle_time_s.ravel())
        rec["episodes"] += 1
        rec["final_max_dev_pct"] = float(100 * np.max(np.abs(traj.v[-1] - traj.v_ref_v) / traj.v_ref_v))
        rec["failure"] = rec.get("failure") or traj.failure
        rec["solver_failures"] = getattr(policy, "n_failures", None)
        if name == "central-mpc":
            rec["setup_s"] = policy.setup_time_s
    rec["wall_s"] += time.perf_counter() - t0


def summarise(size: dict) -> dict:
    """The JSON row of one size from every trial's samples."""
    n = size["n"]
    out = {"n_inverters": n, "grid": size["grid"].name, "identification_s": size["identification_s"],
           "identification_windows": size["bundle"].n_windows, "controllers": {}}
    for name, rec in size["samples"].items():
        fleet = _us(timing_stats(np.concatenate(rec["fleet"])))
        row = {"fleet_us": fleet, "per_agent_step_us": {k: v / n for k, v in fleet.items()},
               "episodes": rec["episodes"], "rollout_wall_s": rec["wall_s"],
               "final_max_dev_pct": rec["final_max_dev_pct"], "failure": rec["failure"],
               "solver_failures": rec["solver_failures"]}
        if rec["cycle"]:
            row["per_inverter_in_fleet_us"] = _us(timing_stats(np.concatenate(rec["cycle"])))
            row["per_inverter_us"] = _us(timing_stats(np.concatenate(rec["alone"])))
            row["latency_us"] = row["per_inverter_us"]
        else:
            row["latency_us"] = fleet
        if "setup_s" in rec:
            row["setup_s"] = rec["setup_s"]
        out["controllers"][name] = row
        log(f"N = {n}: {name}: latency {row['latency_us']['median']:.1f} us, per agent-step "
            f"{row['per_agent_step_us']['median']:.2f} us ({rec['episodes']} episodes, {rec['wall_s']:.1f} s)")
    return out


def dmpc_flatness(results: list[dict]) -> dict:
    """The DMPC's per-inverter median at the largest N over the smallest N's, alone and in the fleet."""
    rows = [r for r in results if "koopman-dmpc" in r["controllers"]]
    if len(rows) < 2:
        return {}
    out = {"n_small": rows[0]["n_inverters"], "n_large": rows[-1]["n_inverters"], "target_frac": TARGET_FRAC}
    for key in ("per_inverter_us", "per_inverter_in_fleet_us"):
        med = [r["controllers"]["koopman-dmpc"][key]["median"] for r in rows]
        out[key] = {"median_small_us": med[0], "median_large_us": med[-1], "ratio": med[-1] / med[0],
                    "max_over_min": max(med) / min(med),
                    "within_target": bool(max(med) / min(med) <= 1 + TARGET_FRAC)}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), metavar="N")
    parser.add_argument("--topology", default="meshed", choices=("feeder", "ring", "meshed"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=4.0, help="episode length in s (default 4)")
    parser.add_argument("--horizon", type=int, default=3, help="H_p of both MPCs (default: the paper's 3)")
    parser.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    parser.add_argument("--central-max", type=int, default=1000,
                        help="largest N the centralised MPC runs on (default 1000)")
    parser.add_argument("--trials", type=int, default=3,
                        help="passes over every size and controller, interleaved (default 3)")
    parser.add_argument("--min-samples", type=int, default=2000,
                        help="timed inverter-steps per controller, size and trial, at least (default 2000)")
    parser.add_argument("--quick", action="store_true", help="sizes 5, 10, 20 and 2 s episodes (checks the script)")
    parser.add_argument("--out", default=None, help="also write the JSON to this file")
    args = parser.parse_args(argv)
    sizes = (5, 10, 20) if args.quick else sorted(args.sizes)
    duration = 2.0 if args.quick else args.duration
    if args.quick:
        args.trials, args.min_samples = 1, 500
    t0 = time.perf_counter()
    prepared = [prepare_size(n, args.topology, args.seed, duration, args.horizon) for n in sizes]
    for trial in range(args.trials):  # sizes interleaved, so that a change of machine load hits all of them
        for size in prepared:
            for name in args.controllers:
                if name == "central-mpc" and size["n"] > args.central_max:
                    continue
                run_trial(size, name, args.seed, args.min_samples)
        log(f"trial {trial + 1} of {args.trials} done")
    results = [summarise(size) for size in prepared]
    working_set = {}
    if "koopman-dmpc" in args.controllers:
        working_set = working_set_times(prepared[-1], args.seed, args.min_samples)
        log(f"Koopman-DMPC per inverter with k of the N = {prepared[-1]['n']} controllers taking turns: "
            + ", ".join(f"k = {k}: {us:.2f} us" for k, us in working_set.items()))
    flat = dmpc_flatness(results)
    for key, what in (("per_inverter_us", "alone"), ("per_inverter_in_fleet_us", "in the fleet")):
        if flat:
            f = flat[key]
            log(f"Koopman-DMPC per-inverter median ({what}): {f['median_small_us']:.2f} us at N = {flat['n_small']}, "
                f"{f['median_large_us']:.2f} us at N = {flat['n_large']} (ratio {f['ratio']:.3f}; max/min over all N "
                f"{f['max_over_min']:.3f}; target <= {1 + TARGET_FRAC:.2f}: {'met' if f['within_target'] else 'NOT met'})")
    doc = {"benchmark": "bench_scale_controllers", "quick": args.quick, "topology": args.topology,
           "seed": args.seed, "duration_s": duration, "horizon": args.horizon, "sizes": sizes,
           "trials": args.trials, "min_samples": args.min_samples,
           "machine": machine_info(), "load_average_end": load_average(),
           "total_s": time.perf_counter() - t0, "results": results, "dmpc_flatness": flat,
           "dmpc_working_set_us": {"n_inverters": prepared[-1]["n"], "median_us_by_k": working_set}}
    text = json.dumps(doc, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

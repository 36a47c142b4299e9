"""Per-inverter Koopman-DMPC time per control step, printed as JSON.

Two times per step and inverter:

* ``solver``: OSQP's own ``info.solve_time`` (the ADMM iterations only);
* ``cycle``: the whole local controller, ``KoopmanMpcController.act`` (decode the observation,
  lift, update the disturbance estimate, build the QP's linear term and bounds, OSQP update
  and solve, read the input back), timed by :class:`mg_envs.policy.DistributedPolicy`;
* ``cycle_over_solver``: the ratio of the two medians, and ``overhead_median_us``: the median
  of the per-sample difference cycle - solver (the Python around the solver).

Each for two paths, one episode of each in turn so that both see the same machine load:
``lean`` (the default cycle) and ``plain`` (``fast_path=False``: the checked ``solve`` through
osqp's public wrapper, as the cycle was before it was made lean). The target is a lean cycle of
at most twice the solve at H_p = 10 (``met``). Median and p99 over every step of every inverter
of ``--repeats`` episodes, for each horizon, next to the paper's 0.2098 s "time used per cycle"
(Table "Comparison between Koopman-based and Nonlinear MPC algorithms": fmincon through YALMIP,
H_p = 10, T_s = 0.01 s, Intel i7-5500U). Timings depend on the machine and on its load: the
JSON records both. Run, then write the docs' tables from the file::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_dmpc.py --out benchmarks/results_dmpc.json
    PYTHONPATH=. python benchmarks/bench_dmpc.py --docs-from benchmarks/results_dmpc.json [--check]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

from baselines.koopman_dmpc import FORMULATIONS, koopman_dmpc_policy
from mg_envs.evaluation.metrics import timing_stats
from mg_envs.policy import rollout

PAPER_CYCLE_S = 0.2098
ROOT = Path(__file__).resolve().parents[1]
DOC_PATHS = (ROOT / "docs" / "performance.md", ROOT / "docs" / "baselines.md")
DOC_START, DOC_END = "<!-- generated:dmpc-cycle -->", "<!-- /generated -->"


def machine_info() -> dict:
    import osqp
    import scipy

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {
        "cpu": cpu, "n_cpus": os.cpu_count(), "platform": platform.platform(),
        "python": sys.version.split()[0], "numpy": np.__version__, "scipy": scipy.__version__,
        "osqp": osqp.__version__,
    }


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


PATHS = {"lean": True, "plain": False}  # KoopmanMpcController(fast_path=...)


def _summary(solver: np.ndarray, cycle: np.ndarray) -> dict:
    s, c = timing_stats(solver), timing_stats(cycle)
    return {
        "solver_median_us": round(s["median_s"] * 1e6, 1), "solver_p99_us": round(s["p99_s"] * 1e6, 1),
        "cycle_median_us": round(c["median_s"] * 1e6, 1), "cycle_p99_us": round(c["p99_s"] * 1e6, 1),
        "cycle_max_us": round(c["max_s"] * 1e6, 1),
        "cycle_over_solver": round(c["median_s"] / s["median_s"], 2),
        "overhead_median_us": round(float(np.median(cycle - solver)) * 1e6, 1),
    }


def bench(horizon: int, scenario: str, preset: str, formulation: str, repeats: int) -> dict:
    """Both cycles, one episode each in turn (so that both see the same load)."""
    times = {k: {"solver": [], "cycle": []} for k in PATHS}
    setup, failures = [], 0
    for seed in range(repeats):
        for name, fast in PATHS.items():
            policy = koopman_dmpc_policy(preset=preset, horizon=horizon, formulation=formulation, fast_path=fast)
            tr = rollout(policy, scenario=scenario, preset=preset, seed=seed)
            times[name]["solver"].append(tr.solver_time_s.ravel())
            times[name]["cycle"].append(tr.cycle_time_s.ravel())
            failures += policy.n_failures
            if fast:
                setup.append(policy.setup_time_s / len(policy.agents))
    out = {"horizon": horizon}
    for name, t in times.items():
        solver, cycle = np.concatenate(t["solver"]), np.concatenate(t["cycle"])
        out["n_samples"] = len(cycle)
        out[name] = _summary(solver, cycle)
    lean = out["lean"]
    out.update({
        "lean_speedup": round(out["plain"]["cycle_median_us"] / lean["cycle_median_us"], 2),
        "setup_per_inverter_ms": round(float(np.median(setup)) * 1e3, 2),
        "solver_failures": failures,
        "paper_cycle_over_our_median": round(PAPER_CYCLE_S / (lean["cycle_median_us"] * 1e-6)),
    })
    return out


def _us(x: float) -> str:
    """Three significant digits, whole microseconds from 100 us on."""
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def markdown(bench_json: dict) -> list[str]:
    """The table the docs carry, from a results dict of this benchmark."""
    m = bench_json["machine"]
    lines = [
        f"Generated from `benchmarks/results_dmpc.json` ({bench_json['generated']}; {m['cpu']}, {m['n_cpus']} CPUs, "
        f"OSQP {m['osqp']}, load average {bench_json['load_average_before'][0]} before and "
        f"{bench_json['load_average_after'][0]} after): {bench_json['scenario']}, {bench_json['preset']} preset, "
        f"{bench_json['formulation']}, {bench_json['repeats']} episode(s) per horizon and path, µs per inverter "
        "and control step, median / p99. *lean*: the default cycle; *plain*: `fast_path=False`, the checked "
        "`solve` through osqp's public wrapper, as the cycle was before it was made lean.",
        "",
        "| H_p | path | OSQP solve | whole cycle | cycle / solve (medians) | cycle − solve (median) |",
        "|---|---|---|---|---|---|",
    ]
    for r in bench_json["results"]:
        for name in PATHS:
            x = r[name]
            lines.append(f"| {r['horizon']} | {name} | {_us(x['solver_median_us'])} / {_us(x['solver_p99_us'])} | "
                         f"{_us(x['cycle_median_us'])} / {_us(x['cycle_p99_us'])} | {x['cycle_over_solver']:.3g} | "
                         f"{_us(x['overhead_median_us'])} |")
    met = bench_json["met"]
    lines += ["", f"Target, a lean cycle of at most twice the solve at H_p = 10: "
              f"{'met' if met else 'not met' if met is not None else 'not measured'}. Plain cycle / lean cycle "
              "(medians): " + ", ".join(f"{r['lean_speedup']:g} at H_p = {r['horizon']}" for r in bench_json["results"])
              + ". Solver failures: " + ", ".join(str(r["solver_failures"]) for r in bench_json["results"]) + "."]
    return lines


def write_docs(bench_json: dict, paths=DOC_PATHS, check: bool = False) -> list[str]:
    """Replace the ``<!-- generated:dmpc-cycle -->`` block of each doc; returns the stale ones."""
    lines, stale = markdown(bench_json), []
    for path in paths:
        text = path.read_text()
        pattern = re.compile(re.escape(DOC_START) + r".*?" + re.escape(DOC_END), re.S)
        if len(pattern.findall(text)) != 1:
            raise ValueError(f"{path}: expected exactly one {DOC_START} ... {DOC_END} block")
        new = pattern.sub(lambda _: "\n".join([DOC_START, *lines, DOC_END]), text)
        if new != text:
            stale.append(str(path))
            if not check:
                path.write_text(new)
    return stale


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[3, 10])
    parser.add_argument("--scenario", default="load_step")
    parser.add_argument("--preset", default="stressed")
    parser.add_argument("--formulation", default="offset_free", choices=FORMULATIONS)
    parser.add_argument("--repeats", type=int, default=5, help="episodes per horizon and path")
    parser.add_argument("--out", type=Path, help="also write the JSON to this file")
    parser.add_argument("--docs-from", type=Path, metavar="JSON",
                        help="run nothing: write the docs' table from this results file")
    parser.add_argument("--check", action="store_true", help="with --docs-from: exit 1 if a doc is stale")
    args = parser.parse_args(argv)
    if args.docs_from:
        stale = write_docs(json.loads(args.docs_from.read_text()), check=args.check)
        print(("out of date: " if args.check else "updated: ") + (", ".join(stale) or "nothing"))
        return 1 if args.check and stale else 0
    load_before, t0 = load_average(), time.perf_counter()
    rollout(koopman_dmpc_policy(preset=args.preset, horizon=3), scenario=args.scenario, preset=args.preset)  # warm-up
    results = [bench(h, args.scenario, args.preset, args.formulation, args.repeats) for h in args.horizons]
    out = {
        "benchmark": "koopman_dmpc_time_per_step",
        "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "scenario": args.scenario, "preset": args.preset, "formulation": args.formulation,
        "repeats": args.repeats, "units": "microseconds per inverter per control step",
        "paper_time_per_cycle_s": PAPER_CYCLE_S,
        "paper_setting": "fmincon via YALMIP, H_p = 10, T_s = 0.01 s, Intel i7-5500U (Table 'Comparison')",
        "results": results,
        "target": "lean cycle median <= 2 x solver median at H_p = 10",
        "met": next((r["lean"]["cycle_over_solver"] <= 2.0 for r in results if r["horizon"] == 10), None),
        "machine": machine_info(),
        "load_average_before": load_before, "load_average_after": load_average(),
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python
"""Construction and reset cost against the grid's size, up to the largest synthetic grid a name accepts.

Run from the repository root::

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_build.py            # 10 .. the limit
    PYTHONPATH=. python benchmarks/bench_build.py --quick                            # 10 .. 300, no file
    PYTHONPATH=. python benchmarks/bench_build.py --sizes 100,1000 --beyond 10000    # and one past the limit

For every size N (synthetic feeders ``synthetic_feeder_<N>``: 2 N buses, N inverters, 3 N - 1
lines) and scenario, one fresh process (so that nothing is cached and its peak memory is its
own) times

- ``build_s``: ``MicrogridCore(1, grid=..., scenario=...)``, the grid drawn from its name, the
  scenario compiled, the network factored, the stiffness estimated and the substep probed;
- ``first_reset_s`` and ``reset_s`` (the median of the next ``RESETS`` resets with other seeds:
  a random scenario draws a new load level, events and communication graph at every reset);
- ``step_ms``: the median of ``STEPS`` steps;
- ``peak_rss_mb`` (the process's peak resident memory) and ``import_rss_mb`` (after the imports,
  before the build): their difference is the grid's.

Each child first builds, resets and steps a 10-inverter grid (``warm_up_s``), so that numba's
cached kernels are loaded before the clock starts.

``random_train`` is the training split every grid has; ``faults/random_train`` adds inverter
trips, which run on the dense network and are measured up to ``FAULT_MAX`` inverters. The
``exponent`` of each size is the slope of log(cost) against log(N) from the size before it
(1 is linear, 2 quadratic). ``--beyond N`` builds one size past the name limit from
:func:`mg_envs.grids.synthetic.synthetic_grid` directly (a name refuses it), to show why the limit
is where it is. stdout is one JSON object, also written to ``benchmarks/results_build.json``
(``--out``); progress goes to stderr. Benchmarks print numbers, never assert.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SIZES = (10, 30, 100, 300, 1000, 3000)
QUICK_SIZES = (10, 30, 100, 300)
SCENARIOS = ("random_train", "faults/random_train")
#: trips force the dense network (an O(n^3) reduction per configuration): measured up to here
FAULT_MAX = 300
RESETS = 3
STEPS = 5


def log(msg: str) -> None:
    print(f"[bench_build {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def measure_one(n: int, scenario: str, by_name: bool) -> dict:
    """One size in this process (run by :func:`measure` in a child process)."""
    import resource

    import numpy as np

    from mg_envs.sim.core import MicrogridCore
    from mg_envs.grids.synthetic import synthetic_grid

    def rss_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    # the compiled kernels are loaded from numba's cache at their first call: warm them up on the
    # smallest grid, so that the figures below are the grid's own cost
    tw = time.perf_counter()
    warm = MicrogridCore(1, grid=synthetic_grid(10, "feeder", 0), scenario=scenario)
    warm.reset_row(0, seed=0)
    warm.step(np.zeros((1, warm.n_inv)))
    warm_up = time.perf_counter() - tw
    del warm
    base = rss_mb()
    t0 = time.perf_counter()
    grid = f"synthetic_feeder_{n}" if by_name else synthetic_grid(n, "feeder", 0)
    core = MicrogridCore(1, grid=grid, scenario=scenario)
    t1 = time.perf_counter()
    core.reset_row(0, seed=0)
    t2 = time.perf_counter()
    resets = []
    for seed in range(1, RESETS + 1):
        t = time.perf_counter()
        core.reset_row(0, seed=seed)
        resets.append(time.perf_counter() - t)
    actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, 1, core.n_inv))
    steps = []
    for a in actions:
        t = time.perf_counter()
        core.step(a)
        steps.append(time.perf_counter() - t)
    return {
        "inverters": n, "buses": core.grid.n_buses, "lines": core.grid.n_lines, "scenario": scenario,
        "by_name": by_name, "network": core.network, "rk4_substeps": int(core.n_sub),
        "build_s": round(t1 - t0, 4), "first_reset_s": round(t2 - t1, 4),
        "reset_s": round(float(np.median(resets)), 4), "step_ms": round(float(np.median(steps)) * 1e3, 3),
        "import_rss_mb": round(base, 1), "peak_rss_mb": round(rss_mb(), 1), "warm_up_s": round(warm_up, 3),
    }


def measure(n: int, scenario: str, by_name: bool = True, timeout_s: float = 3600.0) -> dict:
    """One size in a fresh child process; a failure is recorded with its message, not raised."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(n), "--scenario", scenario]
    if not by_name:
        cmd.append("--not-by-name")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    load = os.getloadavg()[0]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"inverters": n, "scenario": scenario, "error": f"no result within {timeout_s:g} s", "load_1min": load}
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"inverters": n, "scenario": scenario, "error": tail, "load_1min": load}
    return json.loads(done.stdout.strip().splitlines()[-1]) | {"load_1min": round(load, 2)}


def with_exponents(rows: list[dict]) -> list[dict]:
    """Each row with the log-log slope of build, reset and memory from the row before it."""
    previous = None
    for row in rows:
        if "error" in row:
            continue
        if previous is not None:
            ratio = math.log(row["inverters"] / previous["inverters"])
            grown = row["peak_rss_mb"] - row["import_rss_mb"], previous["peak_rss_mb"] - previous["import_rss_mb"]
            row["exponent"] = {
                key: round(math.log(max(row[key], 1e-6) / max(previous[key], 1e-6)) / ratio, 2)
                for key in ("build_s", "reset_s", "step_ms")
            } | {"memory": round(math.log(max(grown[0], 1.0) / max(grown[1], 1.0)) / ratio, 2)}
        previous = row
    return rows


def run(sizes, scenarios=SCENARIOS, beyond=()) -> dict:
    import numpy
    import scipy

    from mg_envs.grids.grid_io import MAX_SYNTHETIC_INVERTERS

    res = {
        "generated": time.strftime("%Y-%m-%d %H:%M"),
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "numpy": numpy.__version__, "scipy": scipy.__version__,
                    "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS")},
        "load_start": [round(x, 2) for x in os.getloadavg()],
        "max_synthetic_inverters": MAX_SYNTHETIC_INVERTERS,
        "topology": "feeder", "resets": RESETS, "steps": STEPS, "by_scenario": {},
    }
    for sc in scenarios:
        rows = []
        for n in sizes:
            if sc.startswith("faults/") and n > FAULT_MAX:
                continue
            log(f"{sc}: {n} inverters; load {os.getloadavg()[0]:.2f}")
            rows.append(measure(n, sc))
            log(f"  {rows[-1]}")
        res["by_scenario"][sc] = with_exponents(rows)
    if beyond:
        rows = []
        for n in beyond:
            log(f"beyond the limit: {n} inverters (random_train, synthetic_grid directly); load {os.getloadavg()[0]:.2f}")
            rows.append(measure(n, "random_train", by_name=False))
            log(f"  {rows[-1]}")
        res["beyond_the_limit"] = rows
    res["load_end"] = [round(x, 2) for x in os.getloadavg()]
    return res


def main(argv=None) -> int:
    from mg_envs.grids.grid_io import MAX_SYNTHETIC_INVERTERS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", help="comma-separated inverter counts (default: 10 ... the name limit)")
    parser.add_argument("--quick", action="store_true", help=f"sizes {QUICK_SIZES}, no results file")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated scenario names")
    parser.add_argument("--beyond", default="", help="comma-separated sizes past the name limit, built directly")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results_build.json")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--scenario", default="random_train", help=argparse.SUPPRESS)
    parser.add_argument("--not-by-name", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one is not None:
        print(json.dumps(measure_one(args.one, args.scenario, not args.not_by_name)))
        return 0
    try:
        if args.sizes:
            sizes = tuple(int(x) for x in args.sizes.split(","))
        else:
            sizes = QUICK_SIZES if args.quick else SIZES + (MAX_SYNTHETIC_INVERTERS,)
        beyond = tuple(int(x) for x in args.beyond.split(",") if x)
    except ValueError:
        parser.error(f"--sizes {args.sizes!r} / --beyond {args.beyond!r}: expected comma-separated integers")
    too_big = [n for n in sizes if n > MAX_SYNTHETIC_INVERTERS]
    if too_big:
        parser.error(f"--sizes {too_big}: synthetic grid names have at most {MAX_SYNTHETIC_INVERTERS} inverters; "
                     "use --beyond to build past the limit")
    res = run(sizes, tuple(s for s in args.scenarios.split(",") if s), beyond)
    text = json.dumps(res, indent=1)
    print(text)
    if not args.quick:
        args.out.write_text(text + "\n")
        log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

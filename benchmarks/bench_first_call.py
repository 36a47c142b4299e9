#!/usr/bin/env python
"""First-call cost of the environments: creation, reset and first step in a fresh process, with an
empty numba cache (numba compiles the kernels) and with a warm one (it loads them).

Run from the repository root::

    python benchmarks/bench_first_call.py                 # every case, 3 runs each (several minutes)
    python benchmarks/bench_first_call.py --quick         # one run each, results to --out only if given

Every measurement is a fresh subprocess (``python benchmarks/bench_first_call.py --child CASE``).
A run of a case makes a new empty ``NUMBA_CACHE_DIR``, runs the case in one subprocess (empty
cache: every kernel the case needs is compiled and written there), then in a second one (warm
cache: the same kernels are loaded), and deletes the folder. The cases are a PettingZoo
``parallel_env(grid=G)`` of every shipped grid and of a 100-inverter synthetic feeder (created,
``reset(seed=0)``, stepped twice with zero actions), and two vector envs (``gym.make_vec``) of
many rows, which run the batch kernels. A grid whose default scenario is written for another grid
runs its ``random_train`` scenario (``scenario`` in the results says which).

Inside the child each phase (import, creation, reset, first and second step) is timed on the wall
clock (``time.perf_counter``) and on the process's CPU clock (``time.process_time``: user + system
time of all its threads); the parent times the whole subprocess too (wall, and user + system from
``resource.getrusage(RUSAGE_CHILDREN)``). On a loaded machine the wall clock includes the time
other processes hold the cores and the CPU time does not, so both are reported, with the load
average before and after each run. The child's stderr is checked for the compile notice that
mg_envs prints when numba compiles (:data:`mg_envs.sim.kernels.COMPILE_NOTICE`): once with an empty
cache, never with a warm one.

stdout is one JSON object (``--out FILE`` also writes it; the committed results are
``benchmarks/results_first_call.json``); progress goes to stderr. Benchmarks print numbers and
never assert. :func:`markdown_table` renders docs/performance.md's first-call block from the
results (``benchmarks/update_docs.py`` writes it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the cases: name -> (face, grid, rows)
CASES = {
    "pz_ieee14_paper": ("pettingzoo", "ieee14_paper", 1),
    "pz_small6": ("pettingzoo", "small6", 1),
    "pz_cigre_lv": ("pettingzoo", "cigre_lv", 1),
    "pz_ieee33": ("pettingzoo", "ieee33", 1),
    "pz_cigre_mv": ("pettingzoo", "cigre_mv", 1),
    "pz_synthetic_feeder_100": ("pettingzoo", "synthetic_feeder_100", 1),
    "vec512_ieee14_paper": ("vector", "ieee14_paper", 512),
    "vec256_cigre_mv": ("vector", "cigre_mv", 256),
}
QUICK_CASES = ("pz_ieee14_paper", "pz_cigre_mv")
PHASES = ("import", "create", "reset", "step", "second_step")
#: the target: create + reset + first step of every PettingZoo case, empty cache, idle 2-core machine
TARGET_S = 10.0
FALLBACK_SCENARIO = "random_train"


def log(msg: str) -> None:
    print(f"[bench_first_call {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ---------------------------------------------------------------------------------- child
def child(case: str) -> dict:
    """Run ``case`` in this (fresh) process and return the time of every phase."""
    face, grid, rows = CASES[case]
    clock = {}
    t, c = time.perf_counter(), time.process_time()

    def mark(phase: str) -> None:
        nonlocal t, c
        t1, c1 = time.perf_counter(), time.process_time()
        clock[phase] = {"wall_s": t1 - t, "cpu_s": c1 - c}
        t, c = t1, c1

    sys.path.insert(0, str(ROOT))
    import gymnasium as gym
    import numpy as np

    import mg_envs
    from mg_envs.errors import ScenarioError
    from mg_envs.microgrid_v0 import parallel_env

    if not Path(mg_envs.__file__).resolve().is_relative_to(ROOT):
        raise RuntimeError(f"mg_envs was imported from {mg_envs.__file__}, not from the checkout {ROOT}")
    mark("import")
    scenario = None
    try:
        env = (parallel_env(grid=grid) if face == "pettingzoo" else
               gym.make_vec(mg_envs.ENV_ID, num_envs=rows, grid=grid))
    except ScenarioError:  # the grid ships no scenario of the default's name
        t, c = time.perf_counter(), time.process_time()
        scenario = FALLBACK_SCENARIO
        env = (parallel_env(grid=grid, scenario=scenario) if face == "pettingzoo" else
               gym.make_vec(mg_envs.ENV_ID, num_envs=rows, grid=grid, scenario=scenario))
    mark("create")
    env.reset(seed=0)
    mark("reset")
    core = env.unwrapped.core
    action = ({a: np.zeros(1, dtype=np.float32) for a in env.possible_agents} if face == "pettingzoo" else
              np.zeros((core.n_envs, core.n_inv), dtype=np.float32))
    env.step(action)
    mark("step")
    env.step(action)
    mark("second_step")
    return {"case": case, "scenario": scenario or core.scenario.name, "network": core.network,
            "n_inverters": core.n_inv, "rows": core.n_envs, "rk4_substeps": core.n_sub, "phases": clock}


# ---------------------------------------------------------------------------------- parent
def run_child(case: str, cache_dir: str, timeout_s: float) -> dict:
    """One fresh subprocess of ``case`` with ``NUMBA_CACHE_DIR=cache_dir``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load_before = load()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", case], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"case {case!r} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    from mg_envs.sim.kernels import COMPILE_NOTICE

    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process"] = {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}
    out["compile_notices"] = proc.stderr.count(COMPILE_NOTICE)
    out["load_before_after"] = [load_before, load()]
    return out


def stats(values) -> dict:
    v = sorted(float(x) for x in values)
    mid = len(v) // 2
    median = v[mid] if len(v) % 2 else 0.5 * (v[mid - 1] + v[mid])
    return {"min": round(v[0], 4), "median": round(median, 4), "max": round(v[-1], 4)}


def summarise(runs: list[dict]) -> dict:
    """min / median / max of every phase, of create + reset + step ("first_env") and of the process."""
    out = {}
    for kind in ("wall_s", "cpu_s"):
        out[kind] = {p: stats(r["phases"][p][kind] for r in runs) for p in PHASES}
        out[kind]["first_env"] = stats(sum(r["phases"][p][kind] for p in ("create", "reset", "step")) for r in runs)
        out[kind]["process"] = stats(r["process"][kind] for r in runs)
    out["compile_notices"] = [r["compile_notices"] for r in runs]
    out["load_before_after"] = [r["load_before_after"] for r in runs]
    return out


def machine_info() -> dict:
    import numba

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"python": platform.python_version(), "platform": platform.platform(), "numba": numba.__version__,
            "cpu_model": cpu, "nproc": len(os.sched_getaffinity(0)), "numba_threads": numba.get_num_threads()}


def run(cases, runs: int, timeout_s: float) -> dict:
    res = {"benchmark": "bench_first_call", "generated": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "runs": runs,
           "target_first_env_s": TARGET_S, "load_average_start": load(), "machine": machine_info(), "cases": {}}
    t_start = time.perf_counter()
    for case in cases:
        face, grid, rows = CASES[case]
        by_cache = {"empty": [], "warm": []}
        for k in range(runs):
            tmp = tempfile.mkdtemp(prefix="mg-first-call-numba-")
            try:
                for state in ("empty", "warm"):
                    r = run_child(case, tmp, timeout_s)
                    by_cache[state].append(r)
                    log(f"{case} run {k + 1}/{runs}, {state} cache: create+reset+step "
                        f"{sum(r['phases'][p]['wall_s'] for p in ('create', 'reset', 'step')):.2f} s wall, "
                        f"{sum(r['phases'][p]['cpu_s'] for p in ('create', 'reset', 'step')):.2f} s CPU; "
                        f"load {r['load_before_after'][1]}")
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        first = by_cache["empty"][0]
        res["cases"][case] = {"face": face, "grid": grid, "rows": first["rows"], "scenario": first["scenario"],
                              "network": first["network"], "n_inverters": first["n_inverters"],
                              "rk4_substeps": first["rk4_substeps"],
                              **{state: summarise(rs) for state, rs in by_cache.items()},
                              "raw": by_cache}
    res["load_average_end"] = load()
    res["wall_time_s"] = round(time.perf_counter() - t_start, 1)
    pz = {k: v for k, v in res["cases"].items() if v["face"] == "pettingzoo"}
    res["met"] = {k: v["empty"]["wall_s"]["first_env"]["median"] <= TARGET_S for k, v in pz.items()}
    return res


# ---------------------------------------------------------------------------------- docs
def _s(x: float) -> str:
    return f"{x:.2f}" if x < 10 else f"{x:.1f}"


def _ms(x_s: float) -> str:
    ms = 1e3 * x_s
    return f"{ms:.2g}" if ms < 10 else f"{ms:,.0f}"


def markdown_table(res: dict) -> list[str]:
    """docs/performance.md's first-call block (lines) of a result of :func:`run`."""
    m = res["machine"]
    lines = [f"Generated from `benchmarks/results_first_call.json` ({res['generated']}; {m['cpu_model']}, "
             f"{m['nproc']} CPUs, numba {m['numba']} with {m['numba_threads']} threads; load average "
             f"{res['load_average_start'][0]} at the start and {res['load_average_end'][0]} at the end; "
             f"{res['runs']} run{'s' if res['runs'] != 1 else ''} of every case, each in fresh subprocesses; "
             "median, and min–max in brackets).", "",
             "| env | network | substeps | empty cache: create / reset / first step (s) | empty cache: "
             "create + reset + step, wall (s) | CPU (s) | warm cache: create + reset + step, wall (s) | CPU (s) "
             "| second step (ms) | whole process, empty cache: wall / CPU (s) |",
             "|" + "---|" * 10]
    for case, r in res["cases"].items():
        name = (f"`parallel_env(grid=\"{r['grid']}\")`" if r["face"] == "pettingzoo" else
                f"`make_vec(num_envs={r['rows']}, grid=\"{r['grid']}\")`")
        if r["scenario"] == FALLBACK_SCENARIO:
            name += f" (scenario `{FALLBACK_SCENARIO}`)"
        e, w = r["empty"], r["warm"]
        phases = " / ".join(_s(e["wall_s"][p]["median"]) for p in ("create", "reset", "step"))

        def total(s, kind):
            t = s[kind]["first_env"]
            return f"{_s(t['median'])} [{_s(t['min'])}–{_s(t['max'])}]"

        lines.append(f"| {name}, {r['n_inverters']} inverters | {r['network']} | {r['rk4_substeps']} | {phases} | "
                     f"{total(e, 'wall_s')} | {total(e, 'cpu_s')} | {total(w, 'wall_s')} | {total(w, 'cpu_s')} | "
                     f"{_ms(w['wall_s']['second_step']['median'])} | {_s(e['wall_s']['process']['median'])} / "
                     f"{_s(e['cpu_s']['process']['median'])} |")
    notices = {state: sorted({n for r in res["cases"].values() for n in r[state]["compile_notices"]})
               for state in ("empty", "warm")}
    lines += ["", f"Compile notices on stderr per process: {notices['empty']} with an empty cache, "
              f"{notices['warm']} with a warm one. Target: create + reset + first step of every PettingZoo env "
              f"within {TARGET_S:g} s with an empty cache on an idle 2-core machine; met (median wall clock, this "
              f"run): {'all' if all(res['met'].values()) else ', '.join(k for k, ok in res['met'].items() if not ok) + ' not'}."]
    return lines


def main(argv=None) -> dict | None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"one run of {', '.join(QUICK_CASES)}")
    ap.add_argument("--runs", type=int, default=3, help="runs of every case (default: %(default)s)")
    ap.add_argument("--cases", help=f"comma-separated cases (default: all): {', '.join(CASES)}")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per subprocess (default: %(default)s)")
    ap.add_argument("--out", type=Path, help="also write the JSON to this file")
    ap.add_argument("--table-from", type=Path, help="print the markdown block of a results JSON and exit")
    ap.add_argument("--child", choices=sorted(CASES), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child)))
        return None
    if args.table_from:
        print("\n".join(markdown_table(json.loads(args.table_from.read_text()))))
        return None
    if args.runs < 1:
        ap.error(f"--runs {args.runs}: expected at least 1")
    cases = list(QUICK_CASES if args.quick else CASES)
    if args.cases:
        cases = [c.strip() for c in args.cases.split(",") if c.strip()]
        unknown = [c for c in cases if c not in CASES]
        if unknown:
            ap.error(f"--cases: unknown {unknown}; expected some of {list(CASES)}")
    res = run(cases, 1 if args.quick else args.runs, args.timeout)
    res["quick"] = bool(args.quick)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()

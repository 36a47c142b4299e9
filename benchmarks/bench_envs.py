#!/usr/bin/env python
"""Speed, memory and import cost of the mg_envs environments, next to Gymnasium's CartPole-v1.

Run from the repository root::

    python benchmarks/bench_envs.py            # full run, about 1 minute on 2 cores
    python benchmarks/bench_envs.py --quick    # fewer trials and steps

One JSON object goes to stdout (``--out FILE`` also writes it to a file); progress goes to
stderr. Every timed loop is warmed up first, so numba's compilation is not in the step figures:
it is reported separately as the first call (in this process, and in fresh subprocesses with
an empty and with the normal numba cache). Latencies are per call, pooled over all trials:
median and p99 in microseconds (``*_us``) or milliseconds (``*_ms``); the per-trial medians
show the spread. Resets are timed apart from steps. Figures that are compared are measured
interleaved (a trial of each env in turn; round-robin single calls for the kernel and the
per-call breakdown), so that both sides see the same load. The load average is recorded
around every section, because a busy machine moves these numbers.

Ratios to CartPole: ``x_cartpole`` is always "mg_envs figure / CartPole figure" of the same
kind: for a latency > 1 means slower than CartPole, for a throughput > 1 means faster.

Benchmarks print numbers; they never assert. The figures go to docs/performance.md.

This file runs the sections in order and writes the JSON; the sections live beside it:
``envs_runners.py`` (the env runners, interleaved trials), ``envs_kernel.py`` (the RK4 kernel
against the env step, the per-call breakdown, the RK4 accuracy), ``envs_subprocess.py`` (import
cost, numba's first calls, memory, in fresh interpreters) and ``envs_timing.py`` (latency
statistics, round-robin timing, the load average, the machine record).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmark the checkout, installed or not
    sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

from benchmarks.envs_kernel import bench_breakdown, bench_kernel, bench_rk4_accuracy  # noqa: E402
from benchmarks.envs_runners import (  # noqa: E402
    gym_runner, mg_vector_steps, pettingzoo_runner, run_interleaved, single_result, vector_result, vector_runner,
)
from benchmarks.envs_subprocess import bench_first_call, bench_import, bench_memory  # noqa: E402
from benchmarks.envs_timing import ENV_ID, load, log, machine_info, ratio  # noqa: E402

VECTOR_NS = (1, 64, 1024, 4096)
#: the env's targets (docs/performance.md, Summary)
PZ_STEP_MEDIAN_US_MAX = 100.0
VECTOR_AGENT_STEPS_PER_S_MIN_AT_1024 = 1_000_000.0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials and steps, no 4096-env SyncVectorEnv")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="also write the JSON to this file")
    ap.add_argument("--scale-sizes", default="5,10,20,50,100,200,500,1000",
                    help="inverter counts of the scale sweep (benchmarks/bench_scale.py); empty to skip it")
    ap.add_argument("--docs-from", type=Path, metavar="FILE",
                    help="write the generated blocks of docs/performance.md from this results JSON and exit "
                         "(the size sweep from --scale-from)")
    ap.add_argument("--scale-from", type=Path, default=ROOT / "benchmarks" / "results_scale.json",
                    help="with --docs-from: bench_scale.py's results (default: %(default)s; if it does not exist, "
                         "the 'scale' entry of --docs-from)")
    ap.add_argument("--check", action="store_true", help="with --docs-from: write nothing, exit 1 if the page is stale")
    args = ap.parse_args(argv)
    if args.docs_from:
        from envs_docs import update  # benchmarks/ is on sys.path when run as a script

        scale = args.scale_from if args.scale_from.is_file() else None
        raise SystemExit(update(args.docs_from, scale, ROOT / "docs" / "performance.md", args.check))
    quick, seed = args.quick, args.seed
    t_start = time.perf_counter()
    res: dict = {"benchmark": "bench_envs", "quick": quick, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                 "load_average_1_5_15": {"start": load()},
                 "notes": [
                     "latencies: median/p99 per call over all trials pooled; resets timed apart (vector envs: "
                     "autoreset steps included, as in training)",
                     "x_cartpole_* = mg_envs figure / CartPole figure of the same kind: latency > 1 is slower, "
                     "throughput > 1 is faster",
                     "agent_steps_per_s = env_steps_per_s x 5 agents for mg_envs; CartPole has 1 agent",
                     "kernel and breakdown sections interleave the timed calls round-robin (same load for all)",
                     "kernel: env_overhead_ms and kernel_share_of_vector_step are relative to rk4_step_into, the "
                     "in-place call core.step makes; rk4_step is the public entry point, which copies",
                     "the machine is shared: read every figure with the load averages recorded next to it",
                 ]}
    log(f"load average {load()}  ({'quick' if quick else 'full'} run)")

    # PettingZoo first: its first reset is this process's first numba call (post_step, in the
    # observation), its first step the first RK4 call
    log("single envs: PettingZoo parallel, Gymnasium (unwrapped, gym.make wrappers), CartPole-v1, interleaved")
    single_trials, single_steps = (5, 1000) if quick else (10, 1000)
    mg_actions = np.random.default_rng(seed).uniform(-1, 1, (1000, 5)).astype(np.float32)
    cp_actions = np.random.default_rng(seed).integers(0, 2, 1000)
    made = {"pettingzoo_parallel": pettingzoo_runner(seed),
            "mg_unwrapped": gym_runner(gym.make(ENV_ID).unwrapped, mg_actions, seed),
            "mg_wrapped": gym_runner(gym.make(ENV_ID), mg_actions, seed),
            "cartpole_unwrapped": gym_runner(gym.make("CartPole-v1").unwrapped, cp_actions, seed),
            "cartpole_wrapped": gym_runner(gym.make("CartPole-v1"), cp_actions, seed)}
    got = run_interleaved({k: v[1] for k, v in made.items()}, single_trials, dict.fromkeys(made, single_steps))
    single = {k: single_result(made[k][0], got[k], single_trials, single_steps) for k in made}
    pz = res["pettingzoo_parallel"] = single.pop("pettingzoo_parallel")
    pz["load_after"] = load()
    single["load_after"] = pz["load_after"]
    res["gymnasium_single"] = single
    cp_un, cp_wr = single["cartpole_unwrapped"]["step"], single["cartpole_wrapped"]["step"]
    pz["x_cartpole_unwrapped_median"] = ratio(pz["step"]["median_us"], cp_un["median_us"])
    pz["x_cartpole_unwrapped_p99"] = ratio(pz["step"]["p99_us"], cp_un["p99_us"])
    for name, cp in (("mg_unwrapped", cp_un), ("mg_wrapped", cp_wr)):
        single[name]["x_cartpole_median"] = ratio(single[name]["step"]["median_us"], cp["median_us"])
        single[name]["x_cartpole_p99"] = ratio(single[name]["step"]["p99_us"], cp["p99_us"])
    single["wrapper_overhead_us_median"] = {
        "mg_envs": round(single["mg_wrapped"]["step"]["median_us"] - single["mg_unwrapped"]["step"]["median_us"], 3),
        "cartpole": round(cp_wr["median_us"] - cp_un["median_us"], 3)}

    vec = {"mg_envs": {}, "cartpole_sync": {}, "cartpole_native_vector": {}}
    for n in VECTOR_NS:
        trials, steps = mg_vector_steps(n, pz["max_cycles"], quick)
        cp_steps = int(min(1000, max(20, steps if n <= 64 else steps // 2)))
        k_act = 8 if n >= 1024 else 64
        acts = np.random.default_rng(seed + n).uniform(-1, 1, (k_act, n, 5)).astype(np.float32)
        cp_acts = np.random.default_rng(seed + n).integers(0, 2, (k_act, n))
        kinds = {"mg_envs": (lambda m: gym.make_vec(ENV_ID, num_envs=m), acts, steps, 5),
                 "cartpole_native_vector": (lambda m: gym.make_vec("CartPole-v1", num_envs=m,
                                                                   vectorization_mode="vector_entry_point"),
                                            cp_acts, cp_steps, 1)}
        if not (quick and n > 1024):  # SyncVectorEnv steps n Python envs one by one: skip 4096 in --quick
            kinds["cartpole_sync"] = (lambda m: gym.make_vec("CartPole-v1", num_envs=m, vectorization_mode="sync"),
                                      cp_acts, cp_steps, 1)
        log(f"vector envs N={n}: {trials} interleaved trials of mg_envs ({steps} steps) and CartPole "
            f"({', '.join(k for k in kinds if k != 'mg_envs')}; {cp_steps} steps); load {load()}")
        runners = {k: vector_runner(make, n, a, seed) for k, (make, a, _, _) in kinds.items()}
        got = run_interleaved({k: r[1] for k, r in runners.items()}, trials, {k: v[2] for k, v in kinds.items()})
        for k, (_, _, st, agents) in kinds.items():
            vec[k][str(n)] = vector_result(runners[k][0], got[k], trials, st, agents)
            runners[k][2].close()
        r = vec["mg_envs"][str(n)]
        r["load_after"] = load()
        for kind in ("cartpole_sync", "cartpole_native_vector"):
            cp = vec[kind].get(str(n))
            if cp:
                r[f"x_{kind}_env_steps_per_s"] = ratio(r["env_steps_per_s"], cp["env_steps_per_s"])
                r[f"x_{kind}_agent_steps_per_s"] = ratio(r["agent_steps_per_s"], cp["env_steps_per_s"])
    res["vector"] = vec

    log("raw kernel (mg_envs.sim.physics.rk4_step_into, rk4_step) at the same N, interleaved with the vector env step")
    kern = {}
    for n in VECTOR_NS:
        kern[str(n)] = bench_kernel(n, 200 if n <= 64 else (15 if quick else 30), seed)
        kern[str(n)]["load_after"] = load()
    res["kernel"] = kern

    log("per-call breakdown of one step (N=1 and N=1024)")
    res["breakdown"] = {"n1": bench_breakdown(1, 1000 if quick else 3000, seed),
                        "n1024": bench_breakdown(1024, 15 if quick else 40, seed), "load_after": load()}

    log("numba first-call time (fresh subprocesses)")
    res["first_call"] = bench_first_call()
    log("memory at N=4096 (subprocess)")
    res["memory"] = bench_memory(4096)
    log("import check (subprocesses)")
    res["import"] = bench_import(3 if quick else 5)
    log("RK4 accuracy / substep trade-off")
    res["rk4_accuracy"] = bench_rk4_accuracy(quick, seed)
    sizes = [int(x) for x in args.scale_sizes.split(",") if x]
    if sizes:
        from bench_scale import run as run_scale  # benchmarks/ is on sys.path when run as a script

        log(f"scale sweep on synthetic rings: {sizes} inverters (PettingZoo and vector env, auto and dense networks)")
        res["scale"] = run_scale(sizes, quick, seed)
        res["scale"]["load_after"] = load()

    pz_med = res["pettingzoo_parallel"]["step"]["median_us"]
    v1024 = vec["mg_envs"]["1024"]["agent_steps_per_s"]
    res["targets"] = {"pettingzoo_parallel_step_median_us_max": PZ_STEP_MEDIAN_US_MAX,
                      "vector_agent_steps_per_s_at_1024_min": VECTOR_AGENT_STEPS_PER_S_MIN_AT_1024}
    res["measured"] = {"pettingzoo_parallel_step_median_us": pz_med, "vector_agent_steps_per_s_at_1024": v1024}
    res["met"] = {"pettingzoo_parallel_step_median_us_max": pz_med <= PZ_STEP_MEDIAN_US_MAX,
                  "vector_agent_steps_per_s_at_1024_min": v1024 >= VECTOR_AGENT_STEPS_PER_S_MIN_AT_1024}
    if "scale" in res:
        res["targets"]["scale"] = res["scale"]["targets"]
        res["met"].update(res["scale"]["met"])
    res["met"]["all"] = all(res["met"].values())
    res["peak_rss_mb_this_process"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    res["load_average_1_5_15"]["end"] = load()
    res["machine"] = machine_info()
    res["wall_time_s"] = round(time.perf_counter() - t_start, 1)
    log(f"done in {res['wall_time_s']} s; load average {load()}; targets met: {res['met']}")
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Env cost against the number of inverters, on the synthetic ring family (2 n buses, n inverters).

Run from the repository root::

    python benchmarks/bench_scale.py                 # 5 .. 1000 inverters
    python benchmarks/bench_scale.py --quick --sizes 5,100

``benchmarks/bench_envs.py`` runs the same sweep and puts it under ``"scale"`` in its JSON.

For every size N it times, interleaved trial by trial so that both see the same load:

- the PettingZoo parallel env (one row): step latency, and per agent (latency / N);
- the vector env (``gym.make_vec``) with about 4096 agents (``round(4096 / N)`` rows, at least
  one): agent-steps per second, whole episodes including the autoreset step.

Next to the wall-clock figures it records the process's CPU time per step (all threads,
``time.process_time``): on a loaded machine the wall clock includes the time other processes
hold the cores, the CPU time does not. ``vector_auto_one_thread`` runs the vector env with one
numba thread, so its ``agent_steps_per_cpu_s`` is the throughput of one fully used core (with
two threads the CPU time also counts the threads' waiting for each other).

Each is measured with the network the env picks (``network="auto"``: dense below
``SPARSE_MIN_INVERTERS``, sparse from there on) and with the other network forced where both
are affordable: the dense Kron-reduced network (``network="dense"``, the simulator's only
network before the sparse one) from ``SPARSE_MIN_INVERTERS`` to ``DENSE_MAX`` inverters, the
sparse one below ``SPARSE_MIN_INVERTERS`` (``*_sparse``, with ``vector_sparse_one_thread``),
so the columns of a row are comparable. :func:`model_blocks` writes docs/model.md's blocks on
the choice of network from these rows.
The scenario has base load everywhere and a step load at every other load bus at 5 s (10 s
episodes, T_s = 0.1 s). stdout is one JSON object; progress goes to stderr. Benchmarks print
numbers, never assert.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

import mg_envs  # noqa: E402
from mg_envs.sim.networks import SPARSE_MIN_INVERTERS  # noqa: E402
from mg_envs.microgrid_v0 import parallel_env  # noqa: E402
from mg_envs.grids.synthetic import synthetic_grid  # noqa: E402

SIZES = (5, 10, 20, 50, 100, 200, 500, 1000)
AGENTS_PER_VECTOR_STEP = 4096
DENSE_MAX = 200
#: the targets this sweep checks (agent-steps/s of the vector env; PettingZoo step in us)
TARGETS = {"vector_agent_steps_per_s_min": {"5": 1.4e6, "100": 0.5e6, "1000": 0.25e6},
           "pettingzoo_step_median_us_max": {"100": 1000.0}}

now_ns = time.perf_counter_ns


def log(msg: str) -> None:
    print(f"[bench_scale {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def scenario_for(grid) -> dict:
    return {"name": "scale_sweep", "duration_s": 10.0, "control_period_s": 0.1,
            "initial": {"loads": {"default": "base"}, "comm_graph": grid.default_comm_graph},
            "events": [{"t_s": 5.0, "kind": "load", "buses": list(grid.load_buses)[::2], "level": "step"}]}


def pettingzoo_trial(grid, network: str, seed: int):
    env = parallel_env(grid=grid, scenario=scenario_for(grid), network=network)
    agents = env.possible_agents
    pool = np.random.default_rng(seed).uniform(-1, 1, (16, len(agents), 1)).astype(np.float32)
    dicts = [{a: pool[k, i] for i, a in enumerate(agents)} for k in range(len(pool))]
    env.reset(seed=seed)
    for k in range(5):
        env.step(dicts[k % 16])
    k = [0]

    def trial(steps):
        out = np.empty(steps)
        cpu = 0.0
        for j in range(steps):
            if not env.agents:
                env.reset()
            k[0] += 1
            c0 = time.process_time()
            t0 = now_ns()
            env.step(dicts[k[0] % 16])
            out[j] = now_ns() - t0
            cpu += time.process_time() - c0
        return out, cpu / steps

    core = env.unwrapped.core
    return {"network": core.network, "rk4_substeps": core.n_sub}, trial


def vector_trial(grid, network: str, seed: int, threads: int | None = None):
    rows = max(1, round(AGENTS_PER_VECTOR_STEP / grid.n_inverters))
    env = gym.make_vec(mg_envs.ENV_ID, num_envs=rows, grid=grid, scenario=scenario_for(grid), network=network)
    acts = np.random.default_rng(seed).uniform(-1, 1, (8, rows, grid.n_inverters)).astype(np.float32)
    env.reset(seed=seed)
    for k in range(3):
        env.step(acts[k])
    k = [0]

    def trial(steps):
        before = numba.get_num_threads()
        if threads is not None:
            numba.set_num_threads(threads)
        try:
            c0 = time.process_time()
            t0 = now_ns()
            for _ in range(steps):
                k[0] += 1
                env.step(acts[k[0] % 8])
            return np.array([(now_ns() - t0) / steps]), (time.process_time() - c0) / steps
        finally:
            numba.set_num_threads(before)

    return {"num_envs": rows, "agents_per_step": rows * grid.n_inverters}, trial


def bench_size(n: int, quick: bool, seed: int) -> dict:
    grid = synthetic_grid(n, "ring", seed=seed)
    forced = "sparse" if n < SPARSE_MIN_INVERTERS else "dense" if n <= DENSE_MAX else None
    networks = ["auto"] + ([forced] if forced else [])
    t_make = time.perf_counter()
    runners = {}
    for net in networks:
        runners[f"pettingzoo_{net}"] = pettingzoo_trial(grid, net, seed)
        runners[f"vector_{net}"] = vector_trial(grid, net, seed)
    # one numba thread: its CPU time is what one core does, the figure that a busy machine moves least
    runners["vector_auto_one_thread"] = vector_trial(grid, "auto", seed, threads=1)
    if forced == "sparse":  # the per-core comparison of the two networks where the env picks dense
        runners["vector_sparse_one_thread"] = vector_trial(grid, "sparse", seed, threads=1)
    make_s = time.perf_counter() - t_make
    # about 0.3 s (quick) / 1 s (full) of stepping per trial at the starting-point speeds
    pz_steps = int(np.clip((0.3 if quick else 1.0) / (10e-6 * n), 20, 2000))
    vec_steps = 101 if not quick else int(np.clip(101 * 100 / n, 10, 101))
    trials = 2 if quick else 5
    samples = {name: [] for name in runners}
    for _ in range(trials):
        for name, (_, trial) in runners.items():
            gc.collect()
            samples[name].append(trial(pz_steps if name.startswith("pettingzoo") else vec_steps))
    out = {"n_inverters": n, "n_buses": grid.n_buses, "grid": grid.name, "setup_s": round(make_s, 2),
           "load_after": [round(x, 2) for x in os.getloadavg()]}
    for name, (info, _) in runners.items():
        s = samples[name]
        cpu = float(np.median([c for _, c in s]))
        if name.startswith("pettingzoo"):
            med = float(np.median(np.concatenate([x for x, _ in s]))) / 1e3
            out[name] = info | {"steps_per_trial": pz_steps, "trials": trials, "step_median_us": round(med, 2),
                                "per_agent_us": round(med / n, 3), "cpu_per_step_us": round(cpu * 1e6, 2),
                                "trial_medians_us": [round(float(np.median(x)) / 1e3, 2) for x, _ in s]}
        else:
            per_step = np.array([float(x[0]) for x, _ in s]) / 1e9
            rates = info["agents_per_step"] / per_step
            out[name] = info | {"steps_per_trial": vec_steps, "trials": trials,
                                "agent_steps_per_s": round(float(np.median(rates)), 1),
                                "step_ms": round(float(np.median(per_step)) * 1e3, 3),
                                "per_agent_step_us": round(float(np.median(per_step)) * 1e6 / info["agents_per_step"], 4),
                                "cpu_per_step_ms": round(cpu * 1e3, 3),
                                "agent_steps_per_cpu_s": round(info["agents_per_step"] / cpu, 1),
                                "trial_agent_steps_per_s": [round(float(r), 1) for r in rates]}
    return out


def run(sizes=SIZES, quick: bool = False, seed: int = 0) -> dict:
    res = {"topology": "ring", "quick": quick, "sizes": list(sizes), "agents_per_vector_step": AGENTS_PER_VECTOR_STEP,
           "load_start": [round(x, 2) for x in os.getloadavg()], "by_size": {}}
    for n in sizes:
        log(f"N = {n} inverters; load {os.getloadavg()[0]:.2f}")
        res["by_size"][str(n)] = bench_size(n, quick, seed)
    met = {}
    for size, floor in TARGETS["vector_agent_steps_per_s_min"].items():
        if size in res["by_size"]:
            met[f"vector_{size}_agent_steps_per_s>={floor:g}"] = res["by_size"][size]["vector_auto"]["agent_steps_per_s"] >= floor
    for size, cap in TARGETS["pettingzoo_step_median_us_max"].items():
        if size in res["by_size"]:
            met[f"pettingzoo_{size}_step_median_us<={cap:g}"] = res["by_size"][size]["pettingzoo_auto"]["step_median_us"] <= cap
    res["targets"] = TARGETS
    res["met"] = met
    return res


def markdown_table(res: dict) -> str:
    """The docs/performance.md table of a result of :func:`run`."""
    head = ("| inverters | network | substeps | PettingZoo step (µs) | per agent (µs) | vector env rows | "
            "agent-steps/s | agent-steps per CPU-s, one thread | dense: PettingZoo step (µs) | dense: agent-steps/s |")
    lines = [head, "|" + "---|" * 10]
    for n, row in sorted(res["by_size"].items(), key=lambda kv: int(kv[0])):
        pz, vec, one = row["pettingzoo_auto"], row["vector_auto"], row.get("vector_auto_one_thread", {})
        pzd, vecd = row.get("pettingzoo_dense"), row.get("vector_dense")
        lines.append(
            f"| {n} | {pz['network']} | {pz['rk4_substeps']} | {pz['step_median_us']:.0f} | {pz['per_agent_us']:.2f} | "
            f"{vec['num_envs']} | {vec['agent_steps_per_s'] / 1e6:.3f} M | "
            f"{one.get('agent_steps_per_cpu_s', float('nan')) / 1e6:.3f} M | "
            f"{'' if pzd is None else format(pzd['step_median_us'], '.0f')} | "
            f"{'' if vecd is None else format(vecd['agent_steps_per_s'] / 1e6, '.3f') + ' M'} |")
    return "\n".join(lines)


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def model_blocks(res: dict) -> dict[str, list[str]]:
    """docs/model.md's blocks on the dense and the sparse network, from a result of :func:`run`.

    ``model-dense-cost``: the dense network's cost per agent-step of a PettingZoo step at the
    sweep's sizes; ``model-dense-or-sparse``: both networks where the env picks dense (single env
    and one core's vector env) and from which size on the sparse one is faster.
    """
    by = sorted(((int(n), row) for n, row in res["by_size"].items()), key=lambda kv: kv[0])
    src = (f"`benchmarks/results_scale.json`: `bench_scale.py` on synthetic rings, "
           f"{next(iter(res['by_size'].values()))['pettingzoo_auto']['trials']} trials per size"
           f"{', a quick run' if res.get('quick') else ''}, load average {res['load_start'][0]:g} at the start")
    dense = []
    for n, row in by:
        pz = row["pettingzoo_auto"] if row["pettingzoo_auto"]["network"] == "dense" else row.get("pettingzoo_dense")
        if pz is not None:
            dense.append((n, pz["step_median_us"] / n))
    cost = ["Dense network, PettingZoo step per agent: " + ", ".join(f"{_fmt(us)} µs at {n}" for n, us in dense)
            + f" inverters (from {src})."]
    choose = []
    small = [(n, row) for n, row in by if "pettingzoo_sparse" in row]
    for n, row in small:
        d, sp = row["pettingzoo_auto"], row["pettingzoo_sparse"]
        vd, vs = row["vector_auto_one_thread"], row.get("vector_sparse_one_thread")
        text = (f"At {n} inverters, where the env picks dense: a PettingZoo step takes {_fmt(d['cpu_per_step_us'])} µs "
                f"of CPU time dense and {_fmt(sp['cpu_per_step_us'])} µs sparse")
        if vs is not None:
            text += (f"; the vector env on one core steps {_fmt(vs['agent_steps_per_cpu_s'] / 1e6)} M agent-steps per "
                     f"CPU-second sparse against {_fmt(vd['agent_steps_per_cpu_s'] / 1e6)} M dense")
        choose.append(text + ".")
    faster = [n for n, row in by if row.get("pettingzoo_dense") is not None
              and row["pettingzoo_auto"]["step_median_us"] < row["pettingzoo_dense"]["step_median_us"]]
    slower = [n for n, row in by if row.get("pettingzoo_dense") is not None
              and row["pettingzoo_auto"]["step_median_us"] >= row["pettingzoo_dense"]["step_median_us"]]
    if faster or slower:
        parts = ([f"faster at {', '.join(map(str, faster))}"] if faster else []) + \
                ([f"slower at {', '.join(map(str, slower))}"] if slower else [])
        choose.append(f"From {SPARSE_MIN_INVERTERS} inverters on, where the env picks sparse, the single env is "
                      f"{' and '.join(parts)} inverters than on the dense network forced.")
    return {"model-dense-cost": cost, "model-dense-or-sparse": choose + ["", f"From {src}."]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials and steps")
    ap.add_argument("--sizes", type=str, default=",".join(map(str, SIZES)), help="comma-separated inverter counts")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="also write the JSON to this file")
    ap.add_argument("--table-from", type=Path, help="print the markdown table of a results JSON and exit")
    args = ap.parse_args(argv)
    if args.table_from:
        data = json.loads(args.table_from.read_text())
        print(markdown_table(data.get("scale", data)))
        return data
    sizes = [int(s) for s in args.sizes.split(",") if s]
    res = run(sizes, args.quick, args.seed)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return res


if __name__ == "__main__":
    main()

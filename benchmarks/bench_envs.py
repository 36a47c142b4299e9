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
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmark the checkout, installed or not
    sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

import mg_envs  # noqa: E402

ENV_ID = mg_envs.ENV_ID
VECTOR_NS = (1, 64, 1024, 4096)
HEAVY_MODULES = ("torch", "stable_baselines3", "matplotlib")
#: the env's targets (docs/performance.md, Summary)
PZ_STEP_MEDIAN_US_MAX = 100.0
VECTOR_AGENT_STEPS_PER_S_MIN_AT_1024 = 1_000_000.0

now_ns = time.perf_counter_ns


def log(msg: str) -> None:
    print(f"[bench_envs {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def latency_stats(samples_ns, unit: str = "us", trial_medians=None) -> dict:
    """Median, p99, mean, min and max of per-call times, in ``unit`` ("us" or "ms")."""
    s = np.asarray(samples_ns, dtype=np.float64) / (1e3 if unit == "us" else 1e6)
    out = {
        f"median_{unit}": round(float(np.median(s)), 3),
        f"p99_{unit}": round(float(np.percentile(s, 99)), 3),
        f"mean_{unit}": round(float(s.mean()), 3),
        f"min_{unit}": round(float(s.min()), 3),
        f"max_{unit}": round(float(s.max()), 3),
        "n": int(s.size),
    }
    if trial_medians is not None:
        out[f"trial_medians_{unit}"] = [round(float(m) / (1e3 if unit == "us" else 1e6), 3) for m in trial_medians]
    return out


def round_robin_samples(fns: dict, reps: int, warmup: int = 3) -> dict:
    """Per-call ns of every function in ``fns``, called in turn (one call each per round).

    Interleaving puts every function under the same load, so their differences are meaningful
    on a busy machine even when the absolute figures drift.
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    t = {name: np.empty(reps) for name in fns}
    for k in range(reps):
        for name, fn in fns.items():
            t0 = now_ns()
            fn()
            t[name][k] = now_ns() - t0
    return t


def round_robin_ns(fns: dict, reps: int, warmup: int = 3) -> dict:
    """Median ns per call of every function in ``fns`` (see :func:`round_robin_samples`)."""
    return {name: float(np.median(v)) for name, v in round_robin_samples(fns, reps, warmup).items()}


def ratio(a, b):
    return None if not b else round(a / b, 3)


# ---------------------------------------------------------------------------------- runners
# A runner creates, resets and warms up one env and returns (info, trial); trial(steps) times
# ``steps`` steps and returns (step ns array, reset ns list). The main loop interleaves the
# trials of the runners it compares, so that mg_envs and CartPole see the same machine load.

def pettingzoo_runner(seed: int):
    """ParallelEnv (5 agents, default T_s and RK4 substep), pre-generated random action dicts."""
    from mg_envs.microgrid_v0 import parallel_env

    t0 = now_ns()
    env = parallel_env()
    create_ns = now_ns() - t0
    agents = env.possible_agents
    pool = np.random.default_rng(seed).uniform(-1, 1, (1000, len(agents), 1)).astype(np.float32)
    dicts = [{a: pool[k, i] for i, a in enumerate(agents)} for k in range(len(pool))]
    t0 = now_ns()
    env.reset(seed=seed)
    first_reset_ns = now_ns() - t0
    t0 = now_ns()
    env.step(dicts[0])
    first_step_ns = now_ns() - t0
    for k in range(300):  # warm-up, through at least two episode ends
        if not env.agents:
            env.reset()
        env.step(dicts[k % len(dicts)])
    k = [0]

    def trial(steps):
        out, resets = np.empty(steps), []
        for j in range(steps):
            if not env.agents:
                t0 = now_ns()
                env.reset()
                resets.append(now_ns() - t0)
            act = dicts[k[0] % len(dicts)]
            k[0] += 1
            t0 = now_ns()
            env.step(act)
            out[j] = now_ns() - t0
        return out, resets

    core = env.core
    info = {"agents": len(agents), "control_period_s": core.dt, "rk4_substeps": core.n_sub,
            "substep_s": round(core.dt / core.n_sub, 6), "max_cycles": core.max_cycles,
            "create_ms": round(create_ns / 1e6, 3), "first_reset_ms": round(first_reset_ns / 1e6, 3),
            "first_step_ms": round(first_step_ns / 1e6, 3)}
    return info, trial


def gym_runner(env, actions, seed: int):
    """A single Gymnasium env with pre-generated actions."""
    t0 = now_ns()
    env.reset(seed=seed)
    first_reset_ns = now_ns() - t0
    t0 = now_ns()
    _, _, term, trunc, _ = env.step(actions[0])
    first_step_ns = now_ns() - t0
    done = [term or trunc]
    for k in range(300):
        if done[0]:
            env.reset()
        _, _, term, trunc, _ = env.step(actions[k % len(actions)])
        done[0] = term or trunc
    k = [0]

    def trial(steps):
        out, resets = np.empty(steps), []
        for j in range(steps):
            if done[0]:
                t0 = now_ns()
                env.reset()
                resets.append(now_ns() - t0)
            act = actions[k[0] % len(actions)]
            k[0] += 1
            t0 = now_ns()
            _, _, term, trunc, _ = env.step(act)
            out[j] = now_ns() - t0
            done[0] = term or trunc
        return out, resets

    info = {"env": str(env), "first_reset_ms": round(first_reset_ns / 1e6, 3),
            "first_step_ms": round(first_step_ns / 1e6, 3)}
    return info, trial


def vector_runner(make, n: int, actions, seed: int):
    """A vector env with pre-generated batched actions; autoresets stay inside the step (as in training)."""
    t0 = now_ns()
    env = make(n)
    create_ns = now_ns() - t0
    t0 = now_ns()
    env.reset(seed=seed)
    reset_ns = now_ns() - t0
    t0 = now_ns()
    env.step(actions[0])
    first_step_ns = now_ns() - t0
    for j in range(1, 4):
        env.step(actions[j % len(actions)])
    k = [0]

    def trial(steps):
        out = np.empty(steps)
        for j in range(steps):
            act = actions[k[0] % len(actions)]
            k[0] += 1
            t0 = now_ns()
            env.step(act)
            out[j] = now_ns() - t0
        return out, []

    info = {"num_envs": n, "create_ms": round(create_ns / 1e6, 3), "reset_ms": round(reset_ns / 1e6, 3),
            "first_step_ms": round(first_step_ns / 1e6, 3)}
    return info, trial, env


def run_interleaved(trials_by_name: dict, trials: int, steps: dict) -> dict:
    """Trial t of every runner, then trial t + 1 of every runner, ...: (step arrays, resets, medians)."""
    got = {name: ([], [], []) for name in trials_by_name}
    for _ in range(trials):
        for name, trial in trials_by_name.items():
            gc.collect()
            out, resets = trial(steps[name])
            got[name][0].append(out)
            got[name][1].extend(resets)
            got[name][2].append(np.median(out))
    return got


def single_result(info: dict, got, trials: int, steps: int) -> dict:
    step_ns, reset_ns, medians = got
    return info | {"trials": trials, "steps_per_trial": steps,
                   "step": latency_stats(np.concatenate(step_ns), "us", medians),
                   "reset": latency_stats(reset_ns, "us") if reset_ns else None}


def vector_result(info: dict, got, trials: int, steps: int, agents: int) -> dict:
    step_ns, _, medians = got
    rates = [info["num_envs"] * steps / (t.sum() / 1e9) for t in step_ns]
    rate = float(np.median(rates))
    return info | {"trials": trials, "steps_per_trial": steps,
                   "step": latency_stats(np.concatenate(step_ns), "ms", medians),
                   "env_steps_per_s": round(rate, 1), "agent_steps_per_s": round(rate * agents, 1),
                   "trial_env_steps_per_s": [round(float(r), 1) for r in rates]}


def mg_vector_steps(n: int, max_cycles: int, quick: bool) -> tuple[int, int]:
    """(trials, steps per trial): whole episodes (max_cycles + 1 steps incl. the autoreset step)."""
    ep = max_cycles + 1
    episodes = {1: 10, 64: 5}.get(n, 1)
    trials = {1: 5, 64: 5, 1024: 7, 4096: 3}[n]
    if quick:
        trials = {1: 2, 64: 2, 1024: 2, 4096: 1}[n]
        episodes = {1: 5, 64: 2}.get(n, 1)
    return trials, ep * episodes


# ---------------------------------------------------------------------------------- kernel
def kernel_state(n: int):
    from mg_envs.sim.core import MicrogridCore

    core = MicrogridCore(n)
    core.reset_rows(np.arange(n), list(range(n)))  # row r seeded with r
    return core


def kernel_name(n: int) -> str:
    """Which numba kernel mg_envs.sim.physics.rk4_step_into runs for n rows (as shipped)."""
    from mg_envs.sim import physics

    if n < physics.BLOCK_MIN_ROWS:
        return "rows"
    return "blocks_parallel" if n >= physics.PARALLEL_MIN_ROWS else "blocks"


def _with_parallel_min_rows(fn, parallel_min_rows: int | None):
    """``fn`` with mg_envs.sim.physics.PARALLEL_MIN_ROWS overridden during the call (None: as shipped)."""
    if parallel_min_rows is None:
        return fn
    from mg_envs.sim import physics

    def call():
        saved = physics.PARALLEL_MIN_ROWS
        physics.PARALLEL_MIN_ROWS = parallel_min_rows
        try:
            fn()
        finally:
            physics.PARALLEL_MIN_ROWS = saved

    return call


def rk4_call(c, parallel_min_rows: int | None = None, n_sub: int | None = None):
    """A no-argument call of the public mg_envs.sim.physics.rk4_step on core ``c``'s state.

    rk4_step returns new arrays: it copies the state, packs the parameters and (for 32 rows or
    more) lays the admittances out for the SIMD kernel on every call; the env does not use it.
    ``parallel_min_rows`` overrides mg_envs.sim.physics.PARALLEL_MIN_ROWS during the call to force
    the serial (a huge value) or the parallel (1) block kernel; None keeps the shipped threshold.
    """
    from mg_envs.sim import physics

    def call():
        physics.rk4_step(c.zr, c.zi, c.omega, c.v, c.u, c.g, c.b, c.params, c.dt, n_sub or c.n_sub,
                         c.phasor, "auto")

    return _with_parallel_min_rows(call, parallel_min_rows)


def rk4_into_call(c, parallel_min_rows: int | None = None, n_sub: int | None = None):
    """A no-argument call of mg_envs.sim.physics.rk4_step_into exactly as ``MicrogridCore.step`` makes it.

    In place on core ``c``'s state (each call advances it by one control period with the core's
    held input ``c.u``), with the packed parameters ``c._par`` and the SIMD-layout admittances
    ``c.g_t``, ``c.b_t``; P and Q go into ``c.p``, ``c.q``. ``parallel_min_rows`` as in
    :func:`rk4_call`. Below mg_envs.sim.physics.BLOCK_MIN_ROWS rows the row kernel runs whatever the
    threshold, so forcing serial or parallel changes nothing there.
    """
    from mg_envs.sim import physics

    def call():
        physics.rk4_step_into(c.zr, c.zi, c.omega, c.v, c.u, c.g, c.b, c._par, c.dt, n_sub or c.n_sub,
                              c.phasor, c.p, c.q, c.g_t, c.b_t)

    return _with_parallel_min_rows(call, parallel_min_rows)


def endless_vector_env(n: int, seed: int):
    """(env, step): a vector env that never truncates and a no-argument step of it (no autoreset)."""
    env = gym.make_vec(ENV_ID, num_envs=n, max_cycles=10**9)
    env.reset(seed=seed)
    acts = np.random.default_rng(seed).uniform(-1, 1, (8, n, 5)).astype(np.float32)
    k = [0]

    def step():
        k[0] += 1
        env.step(acts[k[0] % 8])

    return env, step


def endless_vector_step(n: int, seed: int):
    """A no-argument step of a vector env that never truncates (no autoreset in the timing)."""
    return endless_vector_env(n, seed)[1]


KERNEL_CALLS = ("rk4_step_into", "rk4_step_into_serial", "rk4_step_into_parallel",
                "rk4_step", "rk4_step_serial", "rk4_step_parallel")


def bench_kernel(n: int, reps: int, seed: int) -> dict:
    """The RK4 at n rows (default substeps) and the vector env's step, interleaved round-robin so that
    the env overhead is a same-load difference.

    ``rk4_step_into*``: the in-place call that MicrogridCore.step makes (as shipped / forced serial /
    forced parallel); the env overhead and the kernel share are relative to it. ``rk4_step*``: the
    public copying entry point mg_envs.sim.physics.rk4_step, for comparison.
    """
    from mg_envs.sim import physics

    c = kernel_state(n)
    fns = {"rk4_step_into": rk4_into_call(c), "rk4_step_into_serial": rk4_into_call(c, 1 << 62),
           "rk4_step_into_parallel": rk4_into_call(c, 1),
           "rk4_step": rk4_call(c), "rk4_step_serial": rk4_call(c, 1 << 62), "rk4_step_parallel": rk4_call(c, 1),
           "vector_step": endless_vector_step(n, seed)}
    samples = round_robin_samples(fns, reps)
    med = {name: float(np.median(v)) for name, v in samples.items()}
    out = {"num_envs": n, "rk4_substeps": c.n_sub, "parallel_min_rows": physics.PARALLEL_MIN_ROWS,
           "block_min_rows": physics.BLOCK_MIN_ROWS,
           "rk4_step_uses": "parallel" if n >= physics.PARALLEL_MIN_ROWS else "serial",
           "kernel": kernel_name(n), "forcing_applies": n >= physics.BLOCK_MIN_ROWS, "reps": reps}
    for name in KERNEL_CALLS:
        out[f"{name}_ms"] = round(med[name] / 1e6, 4)
        out[f"{name}_us_per_row"] = round(med[name] / 1e3 / n, 3)
        out[f"{name}_min_ms"] = round(float(samples[name].min()) / 1e6, 4)
    out["rk4_step_into_agent_steps_per_s"] = round(n * c.n_inv / (med["rk4_step_into"] / 1e9), 1)
    out["rk4_step_agent_steps_per_s"] = round(n * c.n_inv / (med["rk4_step"] / 1e9), 1)
    out["rk4_step_copy_overhead_ms"] = round((med["rk4_step"] - med["rk4_step_into"]) / 1e6, 4)
    out["vector_step_no_reset_ms"] = round(med["vector_step"] / 1e6, 4)
    out["vector_step_no_reset_min_ms"] = round(float(samples["vector_step"].min()) / 1e6, 4)
    out["env_overhead_ms"] = round((med["vector_step"] - med["rk4_step_into"]) / 1e6, 4)
    out["kernel_share_of_vector_step"] = ratio(med["rk4_step_into"], med["vector_step"])
    return out


# ---------------------------------------------------------------------------------- breakdown
BREAKDOWN_PARTS = ("rk4_step_into", "post_step_numba", "check_actions", "rest_of_core_step", "face_own_work")


def bench_breakdown(n: int, reps: int, seed: int) -> dict:
    """Median time of the calls one step makes, interleaved round-robin, at n rows.

    Times the faces' step (envs that never truncate, so no reset is in the figure), core.step, and
    the parts of core.step's numba path: ``rk4_step_into`` (the in-place RK4, see
    :func:`rk4_into_call`), ``post_step_numba`` (``MicrogridCore._post_step_numba``: the fused
    observation / reward / failure kernel and its output arrays) and ``check_actions``; plus the
    face's info builder (``infos``: ``agent_infos`` for PettingZoo, ``row_info`` for Gymnasium, the
    vector env's ``_info``). Residuals: ``rest_of_core_step`` = core.step minus its timed parts
    (conversion and clipping of the actions, the event lookup, u_prev / u, the done flags and
    failure reasons); ``face_own_work`` = face step minus core.step (action conversion, reading the
    cached observation, infos, rewards and the dicts; for the vector env also the autoreset check
    and the reward sum). ``observations_cached`` is ``core.observations()`` after a step: it only
    returns the kernel's array, and its time is inside ``face_own_work``.
    """
    from mg_envs.envs.faces import agent_infos, row_info
    from mg_envs.microgrid_v0 import parallel_env

    c = kernel_state(n)
    c.max_cycles = 10**9
    acts = np.random.default_rng(seed).uniform(-1, 1, (16, n, c.n_inv))
    k = [0]

    def core_step():
        k[0] += 1
        c.step(acts[k[0] % 16])

    core_step()  # so that observations() returns the step's cached array
    fns = {}
    if n == 1:
        pz = parallel_env(max_cycles=10**9)
        pz.reset(seed=seed)
        dicts = [{a: acts[j, 0, i:i + 1].astype(np.float32) for i, a in enumerate(pz.possible_agents)} for j in range(16)]
        gy = gym.make(ENV_ID, max_cycles=10**9).unwrapped
        gy.reset(seed=seed)
        f32 = acts[:, 0].astype(np.float32)
        no_clip = np.zeros(c.n_inv, dtype=bool)
        fns["pettingzoo_step"] = lambda: pz.step(dicts[k[0] % 16])
        fns["gymnasium_unwrapped_step"] = lambda: gy.step(f32[k[0] % 16])
        fns["pettingzoo_infos"] = lambda: agent_infos(pz.core, 0, (), no_clip)
        fns["gymnasium_unwrapped_infos"] = lambda: row_info(gy.core, 0, (), no_clip)
    else:
        venv, vstep = endless_vector_env(n, seed)
        no_clip = np.zeros((n, c.n_inv), dtype=bool)
        fns["vector_step"] = vstep
        fns["vector_infos"] = lambda: venv.unwrapped._info({}, no_clip)
    fns |= {
        "core_step": core_step,
        "rk4_step_into": rk4_into_call(c),
        "post_step_numba": c._post_step_numba,
        "check_actions": lambda: c.check_actions(acts[0]),
        "observations_cached": c.observations,
    }
    t = {name: v / 1e3 for name, v in round_robin_ns(fns, reps).items()}
    t["rest_of_core_step"] = t["core_step"] - t["rk4_step_into"] - t["post_step_numba"] - t["check_actions"]
    out = {"num_envs": n, "reps": reps, "median_us": {name: round(v, 2) for name, v in t.items()}}
    for face in ("pettingzoo_step", "gymnasium_unwrapped_step", "vector_step"):
        if face in t:
            own = t[face] - t["core_step"]
            infos = t[face.replace("_step", "_infos")]
            share = {p: ratio(t[p], t[face]) for p in BREAKDOWN_PARTS[:-1]} | {"face_own_work": ratio(own, t[face])}
            out[face] = {"face_own_work_us": round(own, 2), "infos_us": round(infos, 2),
                         "share": share | {"infos": ratio(infos, t[face])}}
    return out


# ---------------------------------------------------------------------------------- subprocesses
def run_python(code: str, env_extra: dict | None = None, timeout: float = 300.0) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.update(env_extra or {})
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=timeout, cwd=str(ROOT))
    if res.returncode != 0:
        raise RuntimeError(f"subprocess failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


IMPORT_CODE = r"""
import json, sys, time
HEAVY = %(heavy)r
def heavy():
    return sorted({m.split(".")[0] for m in sys.modules if m.split(".")[0] in HEAVY})
t0 = time.perf_counter()
if %(deps_first)r:
    import numpy, gymnasium, pettingzoo
t1 = time.perf_counter()
import mg_envs
t2 = time.perf_counter()
out = {"deps_s": t1 - t0, "mg_envs_s": t2 - t1, "heavy_after_import": heavy(),
       "numba_after_import": "numba" in sys.modules}
if %(use)r:
    import numpy as np, gymnasium as gym
    from mg_envs.microgrid_v0 import parallel_env
    pz = parallel_env(); pz.reset(seed=0)
    pz.step({a: np.zeros(1, np.float32) for a in pz.possible_agents})
    g = gym.make(mg_envs.ENV_ID); g.reset(seed=0); g.step(g.action_space.sample())
    v = gym.make_vec(mg_envs.ENV_ID, num_envs=2); v.reset(seed=0); v.step(v.action_space.sample())
    out["heavy_after_use"] = heavy()
print(json.dumps(out))
"""


def bench_import(runs: int) -> dict:
    """``import mg_envs`` in fresh interpreters: total, and on top of numpy+gymnasium+pettingzoo."""
    total, incr, deps = [], [], []
    for _ in range(runs):
        r = run_python(IMPORT_CODE % {"heavy": HEAVY_MODULES, "deps_first": False, "use": False})
        total.append(r["mg_envs_s"])
        r = run_python(IMPORT_CODE % {"heavy": HEAVY_MODULES, "deps_first": True, "use": False})
        deps.append(r["deps_s"])
        incr.append(r["mg_envs_s"])
    use = run_python(IMPORT_CODE % {"heavy": HEAVY_MODULES, "deps_first": False, "use": True})
    return {
        "runs": runs,
        "import_mg_envs_ms_median": round(1e3 * float(np.median(total)), 2),
        "import_numpy_gymnasium_pettingzoo_ms_median": round(1e3 * float(np.median(deps)), 2),
        "import_mg_envs_after_deps_ms_median": round(1e3 * float(np.median(incr)), 2),
        "numba_imported_by_import_mg_envs": use["numba_after_import"],
        "heavy_modules_checked": list(HEAVY_MODULES),
        "heavy_imported_by_import": use["heavy_after_import"],
        "heavy_imported_after_create_and_step": use["heavy_after_use"],
        "ok": not use["heavy_after_import"] and not use["heavy_after_use"],
    }


FIRST_CALL_CODE = r"""
import json, time
t0 = time.perf_counter()
import numpy as np, mg_envs
from mg_envs.microgrid_v0 import parallel_env
from mg_envs.sim import physics
from mg_envs.sim.core import MicrogridCore
t1 = time.perf_counter()
env = parallel_env()
t_r0 = time.perf_counter(); env.reset(seed=0); t_r1 = time.perf_counter()  # observations(): the post_step kernel
act = {a: np.zeros(1, np.float32) for a in env.possible_agents}
t2 = time.perf_counter(); env.step(act); t3 = time.perf_counter(); env.step(act); t4 = time.perf_counter()
c = MicrogridCore(physics.PARALLEL_MIN_ROWS)
for r in range(c.n_envs):
    c.reset_row(r, seed=r)
a = np.zeros((c.n_envs, c.n_inv))
t5 = time.perf_counter(); c.step(a); t6 = time.perf_counter(); c.step(a); t7 = time.perf_counter()
import numba
print(json.dumps({"rows": c.n_envs, "import_s": t1 - t0, "first_reset_s": t_r1 - t_r0,
                  "serial_first_step_s": t3 - t2, "serial_second_step_s": t4 - t3,
                  "parallel_first_step_s": t6 - t5, "parallel_second_step_s": t7 - t6,
                  "numba_threads": numba.get_num_threads(), "threading_layer": numba.threading_layer()}))
"""


def bench_first_call() -> dict:
    """First calls in a fresh process: numba's compile (empty cache) or cache load (normal run).

    A PettingZoo env's first reset (its observation runs the post_step kernel, the process's first
    numba call) and first step (the serial row RK4 kernel), then the first step of a core of
    PARALLEL_MIN_ROWS rows (the parallel block RK4 kernel; post_step is loaded by then). Every
    kernel is declared with ``cache=True``.
    """
    out = {}
    with tempfile.TemporaryDirectory(prefix="mg-bench-numba-") as tmp:
        cold = run_python(FIRST_CALL_CODE, {"NUMBA_CACHE_DIR": tmp})
    warm = run_python(FIRST_CALL_CODE)
    for name, r in (("empty_numba_cache", cold), ("normal_cache", warm)):
        out[name] = {
            "pz_first_reset_ms_post_step_kernel": round(1e3 * r["first_reset_s"], 1),
            "pz_first_step_ms_serial_kernel": round(1e3 * r["serial_first_step_s"], 1),
            "pz_second_step_ms": round(1e3 * r["serial_second_step_s"], 3),
            "core_first_step_ms_parallel_kernel": round(1e3 * r["parallel_first_step_s"], 1),
            "core_second_step_ms_parallel_kernel": round(1e3 * r["parallel_second_step_s"], 3),
            "parallel_kernel_rows": r["rows"],
        }
    out["numba_threads"] = warm["numba_threads"]
    out["numba_threading_layer"] = warm["threading_layer"]
    return out


MEMORY_CODE = r"""
import json, tracemalloc, numpy as np, gymnasium as gym, mg_envs
from mg_envs.sim import physics
from mg_envs.sim.core import MicrogridCore

def status_kb():
    # this process's own resident set: ru_maxrss is not usable here, because Linux carries the
    # parent's peak over into a child it spawns (fork / vfork + exec)
    got = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                got[line.split(":")[0]] = int(line.split()[1])
    return got

N = %(n)d
# warm-up: numba, the row and post_step kernels (a 1-row vector env) and the parallel block kernel
# with its thread pool (a 32-row core, forced parallel), so that the figures below are the env's
w = gym.make_vec(mg_envs.ENV_ID, num_envs=1); w.reset(seed=0); w.step(np.zeros((1, 5), np.float32))
saved = physics.PARALLEL_MIN_ROWS
physics.PARALLEL_MIN_ROWS = 1
c = MicrogridCore(physics.BLOCK_MIN_ROWS); c.reset_rows(np.arange(c.n_envs)); c.step(np.zeros((c.n_envs, c.n_inv)))
physics.PARALLEL_MIN_ROWS = saved
del w, c
base = status_kb()
tracemalloc.start()
env = gym.make_vec(mg_envs.ENV_ID, num_envs=N)
env.reset(seed=0)
after_reset, _ = tracemalloc.get_traced_memory()
core = env.unwrapped.core
acts = np.random.default_rng(0).uniform(-1, 1, (N, core.n_inv)).astype(np.float32)
env.step(acts)
tracemalloc.reset_peak()
before, _ = tracemalloc.get_traced_memory()
env.step(acts)
_, step_peak = tracemalloc.get_traced_memory()
tracemalloc.stop()
for _ in range(3):
    env.step(acts)
arrays = {k: v.nbytes // N for k, v in vars(core).items() if isinstance(v, np.ndarray) and N in v.shape}
lists = sorted(k for k, v in vars(core).items() if isinstance(v, list) and len(v) == N)
end = status_kb()
print(json.dumps({"n": N, "base_rss_kb": base["VmRSS"], "base_hwm_kb": base["VmHWM"], "peak_kb": end["VmHWM"],
                  "end_rss_kb": end["VmRSS"], "arrays": arrays, "lists": lists,
                  "traced_after_reset": after_reset, "step_transient_peak": step_peak - before}))
"""


def bench_memory(n: int) -> dict:
    """A fresh subprocess, warmed up (numba and every kernel loaded) before the n-row env is created."""
    r = run_python(MEMORY_CODE % {"n": n})
    arrays = dict(sorted(r["arrays"].items(), key=lambda kv: -kv[1]))
    return {
        "num_envs": n,
        "core_array_bytes_per_row": sum(arrays.values()),
        "core_array_bytes_per_row_by_name": arrays,
        "core_per_row_python_lists": r["lists"],
        "traced_bytes_per_row_after_create_and_reset":
            round(r["traced_after_reset"] / n, 1),
        "step_transient_peak_bytes_per_row": round(r["step_transient_peak"] / n, 1),
        "rss_source": "/proc/self/status VmRSS, VmHWM of the subprocess "
                      "(after the warm-up: numba and all kernels loaded)",
        "subprocess_peak_rss_mb": round(r["peak_kb"] / 1024, 1),
        "subprocess_rss_before_env_mb": round(r["base_rss_kb"] / 1024, 1),
        "subprocess_peak_rss_before_env_mb": round(r["base_hwm_kb"] / 1024, 1),
        "subprocess_rss_end_mb": round(r["end_rss_kb"] / 1024, 1),
        "rss_growth_per_row_bytes": round((r["peak_kb"] - r["base_rss_kb"]) * 1024 / n, 1),
    }


# ---------------------------------------------------------------------------------- accuracy
def bench_rk4_accuracy(quick: bool, seed: int) -> dict:
    """Max |V - V_1ms| over the first 6 s against a 1 ms RK4 reference, per substep setting and
    preset (the flat-start transient and the 5 s event included), with the kernel cost per row.

    Settings: the env's default (``max_substep_s`` as MicrogridCore's signature gives it) and
    fixed 2.5 / 5 / 10 ms. Actions: zero, a fixed vector, and redrawn uniformly every step. The
    cost is the forced-serial block kernel at 256 rows, through the env's in-place call
    (``rk4_step_into``) and through the public copying ``rk4_step``.
    """
    import inspect

    from mg_envs.sim.core import MicrogridCore

    default = inspect.signature(MicrogridCore.__init__).parameters["max_substep_s"].default
    scenarios = ["load_step"] if quick else ["load_step", "line_switch", "comm_change", "nmpc_compare", "random_train"]
    presets = ["paper", "stressed"]
    settings = [default] + [h for h in (0.0025, 0.005, 0.01) if h != default]
    fixed = np.array([[0.5, -0.3, 0.8, 1.0, -1.0]])
    redrawn = np.random.default_rng(seed).uniform(-1, 1, (600, 1, 5))
    patterns = {"zero": lambda k: np.zeros((1, 5)), "fixed": lambda k: fixed, "redrawn_every_step": lambda k: redrawn[k]}

    def trajectory(scenario, preset, h, action):
        core = MicrogridCore(1, scenario=scenario, preset=preset, max_substep_s=h)
        core.reset_row(0, seed=1234)
        steps = min(core.max_cycles, int(round(6.0 / core.dt)))
        out = np.empty((steps, core.n_inv))
        for k in range(steps):
            core.step(action(k))
            out[k] = core.v[0]
        return out, core.dt / core.n_sub

    refs = {(s, p, a): trajectory(s, p, 0.001, f)[0] for s in scenarios for p in presets for a, f in patterns.items()}
    rows, n_subs = [], set()
    for h in settings:
        row = {"max_substep_s": h, "is_default": h == default, "by_preset": {}}
        for preset in presets:
            worst = {a: (0.0, None) for a in patterns}
            by_scenario = {a: {} for a in patterns}
            used = set()
            for (s, p, a), ref in refs.items():
                if p == preset:
                    got, h_used = trajectory(s, p, h, patterns[a])
                    used.add(round(h_used, 6))
                    err = float(np.abs(got - ref).max())
                    by_scenario[a][s] = float(f"{err:.3g}")
                    if err > worst[a][0]:
                        worst[a] = (err, s)
            n_sub = MicrogridCore(1, preset=preset, max_substep_s=h).n_sub  # at T_s = 0.1 s (load_step)
            n_subs.add(n_sub)
            row["by_preset"][preset] = {"substeps_used_s": sorted(used), "substeps_per_0.1s_step": n_sub} | {
                f"max_err_v_{a}": worst[a][0] for a in patterns} | {f"worst_scenario_{a}": worst[a][1] for a in patterns} | {
                "err_v_by_action_and_scenario": by_scenario}
        rows.append(row)
    c = kernel_state(256)
    cost = round_robin_ns({(kind, n): call(c, 1 << 62, n) for n in sorted(n_subs)
                           for kind, call in (("rk4_step", rk4_call), ("rk4_step_into", rk4_into_call))}, 40)
    for row in rows:
        for d in row["by_preset"].values():
            for kind in ("rk4_step", "rk4_step_into"):
                d[f"{kind}_serial_us_per_row_256_rows"] = round(cost[kind, d["substeps_per_0.1s_step"]] / 1e3 / 256, 3)
    return {"reference_substep_s": 0.001, "horizon_s": 6.0, "scenarios": scenarios, "presets": presets,
            "action_patterns": list(patterns), "settings": rows}


# ---------------------------------------------------------------------------------- machine
def machine_info() -> dict:
    import numba
    import pettingzoo

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        uptime = subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        uptime = None
    return {
        "python": platform.python_version(), "implementation": platform.python_implementation(),
        "platform": platform.platform(), "numpy": np.__version__, "numba": numba.__version__,
        "gymnasium": gym.__version__, "pettingzoo": pettingzoo.__version__, "mg_envs": mg_envs.__version__,
        "cpu_model": cpu, "nproc": len(os.sched_getaffinity(0)), "cpu_count": os.cpu_count(),
        "numba_threads": numba.get_num_threads(), "uptime": uptime,
    }


# ---------------------------------------------------------------------------------- main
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

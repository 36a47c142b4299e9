"""The subprocess sections of the environment benchmark (``bench_envs.py``): the cost of
``import mg_envs``, numba's first calls (empty and normal cache) and the memory of a large vector
env, each measured in fresh interpreters.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from benchmarks.envs_timing import ROOT

HEAVY_MODULES = ("torch", "stable_baselines3", "matplotlib")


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

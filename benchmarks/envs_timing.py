"""Timing helpers of the environment benchmark (``bench_envs.py``): latencies, interleaved calls, the machine.

Every figure that is compared is measured interleaved (:func:`round_robin_samples`), so that both
sides see the same load on a shared machine; :func:`load` is the load average recorded around
every section and :func:`machine_info` the record of the machine.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import mg_envs

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = mg_envs.ENV_ID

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

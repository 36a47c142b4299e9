"""Running the baselines' numba kernels: a batch split over threads, and a notice when numba compiles.

Shared by the batched QP solver (:mod:`baselines.batched_qp`) and the batched Koopman-DMPC
(:mod:`baselines.batched_dmpc`): :func:`run_chunks` calls a kernel that releases the GIL on one
chunk of the batch per thread, :func:`compile_notice` says once on stderr that numba is compiling
(not when it loads its cache).
"""

from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor

import numba
from numba.core import event

#: Batches of at least this many problems are split over the cores (smaller ones stay serial).
PARALLEL_MIN = 256


def run_chunks(kernel, n_items: int, *args, min_items: int = PARALLEL_MIN) -> None:
    """``kernel(i0, i1, *args)`` over ``[0, n_items)``: in one call below ``min_items`` items,
    else in one chunk per thread on ``numba.get_num_threads()`` threads (the kernels release the
    GIL; ``numba.set_num_threads`` limits them as it limits the env's kernels)."""
    n_threads = numba.get_num_threads()
    if n_items < min_items or n_threads < 2:
        kernel(0, n_items, *args)
        return
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=numba.config.NUMBA_NUM_THREADS, thread_name_prefix="batched-qp")
    bounds = [n_items * c // n_threads for c in range(n_threads + 1)]
    futures = [_POOL.submit(kernel, bounds[c], bounds[c + 1], *args) for c in range(1, n_threads)]
    kernel(bounds[0], bounds[1], *args)
    for f in futures:
        f.result()


_POOL: ThreadPoolExecutor | None = None


# ----------------------------------------------------------------------------- compile notice
_announced: set[str] = set()


class _CompileNotice(event.Listener):
    """Says once on stderr that numba is compiling (not when it loads the cache)."""

    def __init__(self, what: str):
        self.what = what

    def on_start(self, ev):
        if self.what not in _announced:
            _announced.add(self.what)
            print(f"[mg-envs] numba is compiling the {self.what} (once; cached for later runs)",
                  file=sys.stderr, flush=True)

    def on_end(self, ev):
        pass


def compile_notice(what: str):
    """A context manager that prints one line on stderr if numba compiles inside it."""
    return event.install_listener("numba:compile", _CompileNotice(what))

"""The numba kernels' first call: the variants of the sparse RK4 kernel agree bit for bit, the
kernel's evaluation mode is the droop right-hand side, and a compilation says so once on stderr
(never when the kernels come from numba's cache)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.physics import HAVE_NUMBA, droop_rhs, pack_params
from mg_envs.grids.synthetic import synthetic_grid

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the kernels need numba")
REPO = Path(__file__).resolve().parents[1]


def _stepped_core(rows: int) -> MicrogridCore:
    """A sparse core of ``rows`` rows of a 12-inverter feeder, a few steps from different seeds."""
    grid = synthetic_grid(12, "feeder", 3)
    scenario = {"name": "kernels", "duration_s": 1.0, "control_period_s": 0.1,
                "initial": {"loads": {"default": "base"}, "comm_graph": grid.default_comm_graph}, "events": []}
    core = MicrogridCore(rows, scenario=scenario, grid=grid, network="sparse", preset="stressed")
    core.reset_rows(np.arange(rows), list(range(rows)))
    actions = np.random.default_rng(5).uniform(-1, 1, (3, rows, core.n_inv))
    for a in actions:
        core.step(a)
    return core


@needs_numba
@pytest.mark.parametrize("chunk, parallel", [(4, False), (2, False), (1, False), (2, True), (4, True), (1, True)])
def test_every_chunk_width_gives_the_bits_of_the_run_time_width(chunk, parallel):
    """7 rows in chunks of 4 (4 + 2 + 1 literal rows, serially; in parallel the run-time width),
    2 or 1, serial or parallel, equal the run-time width's chunk of 32 rows bit for bit, and so
    do 8 rows (whole literal chunks, also in parallel)."""
    from mg_envs.sim.sparse_kernels import step_rows

    for rows in (7, 8):
        core = _stepped_core(rows)
        net = core.nets[0]
        start = [a.copy() for a in (core.zr, core.zi, core.omega, core.v, core.u)]
        out = {}
        for key, (c, par) in (("reference", (32, False)), ("variant", (chunk, parallel))):
            zr, zi, om, v, u = (a.copy() for a in start)
            p, q = np.empty_like(v), np.empty_like(v)
            step_rows(zr, zi, om, v, u, np.arange(rows, dtype=np.int64), net.ints, net.vals, net.meta, net.n_int,
                      core._par, core.dt, core.n_sub, core.phasor, p, q, c, par)
            out[key] = np.stack([zr, zi, om, v, p, q])
        assert np.isfinite(out["reference"]).all() and not np.array_equal(out["reference"][3], start[3])
        assert np.array_equal(out["variant"], out["reference"]), (rows, chunk, parallel)


@needs_numba
def test_the_kernel_evaluates_the_droop_right_hand_side_without_moving_the_state():
    """``evaluate`` (the kernel with no substep) gives P, Q and the rates of droop_rhs on the
    Kron-reduced network to rounding, for the phasor and the paper physics, and leaves the state
    as it was, bit for bit."""
    from mg_envs.sim.sparse_kernels import evaluate
    from mg_envs.grids.network import reduce_network

    core = _stepped_core(3)
    net = core.nets[0]
    cfg = core.config[0]
    red = reduce_network(core.grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, core.v_nominal)
    g = np.broadcast_to(red.y_red.real, (3, core.n_inv, core.n_inv))
    b = np.broadcast_to(red.y_red.imag, (3, core.n_inv, core.n_inv))
    params = core.params
    for phasor in (True, False):
        state = [a.copy() for a in (core.zr, core.zi, core.omega, core.v, core.u)]
        before = [a.copy() for a in state]
        p, q, rates = np.empty((3, core.n_inv)), np.empty((3, core.n_inv)), np.full((3, 3, core.n_inv), np.nan)
        evaluate(*state, np.array([0, 2], dtype=np.int64), net.ints, net.vals, net.meta, net.n_int,
                 pack_params(params), phasor, p, q, rates)
        for a, a0 in zip(state, before):
            assert np.array_equal(a, a0)
        dzr, dzi, domega, dv, p_ref, q_ref = droop_rhs(*before[:4], before[4], g, b, params, phasor)
        for r in (0, 2):
            assert np.allclose(p[r], p_ref[r], rtol=1e-9, atol=1e-6) and np.allclose(q[r], q_ref[r], rtol=1e-9, atol=1e-6)
            omega = before[2][r] if phasor else np.zeros(core.n_inv)
            assert np.array_equal(rates[0, r], omega)
            assert np.allclose(rates[1, r], domega[r], rtol=1e-9, atol=1e-9)
            assert np.allclose(rates[2, r], dv[r], rtol=1e-9, atol=1e-9)
            assert np.abs(rates[2, r]).max() > 1e-3  # a state off equilibrium: the rates are not trivially zero
        assert np.isnan(rates[:, 1]).all()  # a row that was not asked for is not written


def _first_env(cache_dir: str) -> subprocess.CompletedProcess:
    code = ("from mg_envs import microgrid_v0\n"
            "env = microgrid_v0.parallel_env()\n"
            "env.reset(seed=0)\n"
            "env.step({a: [0.0] for a in env.agents})\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)


@needs_numba
def test_a_compilation_says_so_once_and_a_warm_cache_says_nothing(tmp_path):
    """With an empty numba cache the first env compiles several kernels and prints the notice
    once; the next process loads them from the cache and prints nothing."""
    from mg_envs.sim.kernels import COMPILE_NOTICE

    cold = _first_env(str(tmp_path))
    assert cold.returncode == 0, cold.stderr
    assert cold.stderr.count(COMPILE_NOTICE) == 1, cold.stderr
    assert any(tmp_path.rglob("*.nbi")), "the kernels were not written to the cache"
    warm = _first_env(str(tmp_path))
    assert warm.returncode == 0, warm.stderr
    assert COMPILE_NOTICE not in warm.stderr, warm.stderr

"""The physics against values fixed by circuit theory and by the droop equations.

The reference network solves here are written from the line data directly (not through
mg_envs.grids.network), so that the Kron reduction is checked against an independent computation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mg_envs import microgrid_v0
from mg_envs.sim import physics
from mg_envs.sim.core import MicrogridCore
from mg_envs.grids.grid_io import grid_from_dict, load_grid
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.grids.network import reduce_network
from mg_envs.sim.physics import HAVE_NUMBA, PARALLEL_MIN_ROWS, bus_powers, rk4_step
from mg_envs.grids.presets import get_preset

OMEGA0 = 2 * math.pi * 60.0
N_INV = 5


# --------------------------------------------------------------------------- helpers
def full_y_bus(grid, line_closed, load_p_w, load_q_var, v_ref_v):
    """Bus admittance matrix (n_buses, n_buses) built straight from the line table."""
    y = np.zeros((grid.n_buses, grid.n_buses), dtype=complex)
    for k, ln in enumerate(grid.lines):
        if not line_closed[k]:
            continue
        yk = 1.0 / (1j * 2 * math.pi * grid.f0_hz * ln.l_mh * 1e-3)
        a, b = ln.from_bus - 1, ln.to_bus - 1
        y[a, a] += yk
        y[b, b] += yk
        y[a, b] -= yk
        y[b, a] -= yk
    y[np.diag_indices(grid.n_buses)] += (np.asarray(load_p_w) - 1j * np.asarray(load_q_var)) / v_ref_v**2
    return y


def full_solve(grid, line_closed, load_p_w, load_q_var, v_ref_v, e_inv, skip_buses=()):
    """Bus voltages (n_buses,) for inverter phasors ``e_inv`` (n_inv,): V_e = -Y_ee^-1 Y_ek E.

    Also returns the current injected at every bus, I = Y V. ``skip_buses`` (1-based) are left
    out of the solve (isolated buses), their voltage reported as 0.
    """
    y = full_y_bus(grid, line_closed, load_p_w, load_q_var, v_ref_v)
    inv = [b - 1 for b in grid.inverter_buses]
    other = [b for b in range(grid.n_buses) if b not in inv and b + 1 not in skip_buses]
    v_bus = np.zeros(grid.n_buses, dtype=complex)
    v_bus[inv] = e_inv
    v_bus[other] = -np.linalg.solve(y[np.ix_(other, other)], y[np.ix_(other, inv)] @ e_inv)
    return v_bus, y @ v_bus


def run_to_steady_state(preset, physics="phasor", grid=None, scenario=None, steps=300, n_inv=N_INV):
    sc = scenario or {"name": "steady", "duration_s": 30.0, "initial": {"loads": {"default": "base"}}}
    core = MicrogridCore(1, scenario=sc, preset=preset, physics=physics, grid=grid)
    core.reset_row(0)
    zeros = np.zeros((1, n_inv))
    for _ in range(steps):
        core.step(zeros)
    return core


@pytest.fixture(scope="module")
def paper_grid():
    return load_grid()


# --------------------------------------------------------------------------- two buses
TWO_BUS = {
    "name": "two_bus",
    "n_buses": 2,
    "inverter_buses": [1, 2],
    "load_buses": [],
    "lines": [{"name": "L", "from_bus": 1, "to_bus": 2, "l_mh": 2.0}],
    "comm_graphs": {"pair": [[1, 2]]},
}


def test_two_bus_kron_reduction_is_the_line_admittance():
    grid = grid_from_dict(TWO_BUS)
    red = reduce_network(grid, np.array([True]), np.zeros(2), np.zeros(2), 169.7)
    y = 1.0 / (1j * OMEGA0 * 2.0e-3)
    np.testing.assert_allclose(red.y_red, [[y, -y], [-y, y]], rtol=1e-12, atol=0)
    assert red.dropped_buses == ()


def test_two_bus_powers_match_the_lossless_power_flow_formulas():
    grid = grid_from_dict(TWO_BUS)
    red = reduce_network(grid, np.array([True]), np.zeros(2), np.zeros(2), 169.7)
    x = OMEGA0 * 2.0e-3
    rng = np.random.default_rng(3)
    for _ in range(5):
        theta = rng.uniform(-0.5, 0.5, 2)
        v = rng.uniform(150.0, 190.0, 2)
        p, q = bus_powers(np.cos(theta)[None], np.sin(theta)[None], v[None],
                          red.y_red.real[None], red.y_red.imag[None])
        d = theta[0] - theta[1]
        p1 = v[0] * v[1] * math.sin(d) / x
        q1 = (v[0] ** 2 - v[0] * v[1] * math.cos(d)) / x
        q2 = (v[1] ** 2 - v[0] * v[1] * math.cos(d)) / x
        assert p[0, 0] == pytest.approx(p1, rel=1e-9)
        assert p[0, 1] == pytest.approx(-p1, rel=1e-9)  # lossless: what leaves bus 1 reaches bus 2
        assert q[0, 0] == pytest.approx(q1, rel=1e-9)
        assert q[0, 1] == pytest.approx(q2, rel=1e-9)


# --------------------------------------------------------------------------- the 14-bus network
@pytest.mark.parametrize("open_lines", [(), ("B4", "B17")])
def test_kron_reduced_powers_equal_a_full_network_solve(paper_grid, open_lines):
    grid = paper_grid
    closed = np.array([ln.name not in open_lines for ln in grid.lines])
    rng = np.random.default_rng(11)
    load_p = np.zeros(grid.n_buses)
    load_q = np.zeros(grid.n_buses)
    for b in grid.load_buses:
        load_p[b - 1] = rng.uniform(0, 4000)
        load_q[b - 1] = rng.uniform(0, 2000)
    v_ref = get_preset("paper").v_ref_v
    red = reduce_network(grid, closed, load_p, load_q, v_ref)
    assert red.dropped_buses == ()
    for _ in range(4):
        theta = rng.uniform(-math.pi, math.pi, N_INV)
        v = rng.uniform(120.0, 200.0, N_INV)
        e = v * np.exp(1j * theta)
        _, i_bus = full_solve(grid, closed, load_p, load_q, v_ref, e)
        s_full = e * np.conj(i_bus[[b - 1 for b in grid.inverter_buses]])
        p, q = bus_powers(np.cos(theta)[None], np.sin(theta)[None], v[None],
                          red.y_red.real[None], red.y_red.imag[None])
        np.testing.assert_allclose(p[0], s_full.real, rtol=1e-9, atol=1e-9 * np.abs(s_full).max())
        np.testing.assert_allclose(q[0], s_full.imag, rtol=1e-9, atol=1e-9 * np.abs(s_full).max())


def test_opening_lines_changes_the_reduced_network(paper_grid):
    closed = np.ones(paper_grid.n_lines, bool)
    load = np.full(paper_grid.n_buses, 1000.0)
    a = reduce_network(paper_grid, closed, load, 0 * load, 169.7).y_red
    closed[[3, 16]] = False
    b = reduce_network(paper_grid, closed, load, 0 * load, 169.7).y_red
    assert np.abs(a - b).max() > 1e-3 * np.abs(a).max()


@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_lossless_power_balance_at_steady_state(paper_grid, preset):
    core = run_to_steady_state(preset)
    cfg = core.config[0]
    v_ref = float(core.v_ref[0])
    e = core.v[0] * (core.zr[0] + 1j * core.zi[0])
    v_bus, _ = full_solve(paper_grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, v_ref, e)
    mag2 = np.abs(v_bus) ** 2
    p_load = np.sum(cfg.load_p_w * mag2) / v_ref**2
    q_load = np.sum(cfg.load_q_var * mag2) / v_ref**2
    q_lines = 0.0
    for k, ln in enumerate(paper_grid.lines):
        x = OMEGA0 * ln.l_mh * 1e-3
        i_k = (v_bus[ln.from_bus - 1] - v_bus[ln.to_bus - 1]) / (1j * x)
        q_lines += x * abs(i_k) ** 2
    assert p_load > 5000  # the loads are really there (11 buses of 1 kW or 3 kW)
    assert core.p[0].sum() == pytest.approx(p_load, rel=1e-9)
    assert q_lines > 0
    assert core.q[0].sum() == pytest.approx(q_load + q_lines, rel=1e-9)


# --------------------------------------------------------------------------- steady state
@pytest.mark.parametrize("preset", ["paper", "stressed"])
def test_steady_state_satisfies_the_droop_equations(preset):
    core = run_to_steady_state(preset)
    prm = core.params
    omega, p, q, v = core.omega[0], core.p[0], core.q[0], core.v[0]
    assert np.ptp(omega) < 1e-9
    np.testing.assert_allclose(omega, -prm.m_rad_s_per_w * (p - prm.p_ref_w), atol=1e-8)
    np.testing.assert_allclose(v, prm.v_ref_v - prm.n_v_per_var * (q - prm.q_ref_var), rtol=0, atol=1e-6)
    # the active load is shared equally (equal m and P_ref): every inverter carries the same P
    np.testing.assert_allclose(p, p.mean(), rtol=1e-8)


def test_paper_preset_voltages_sit_slightly_above_v_ref():
    core = run_to_steady_state("paper")
    dev = core.v[0] / core.v_ref - 1
    assert np.all(dev > 0.002) and np.all(dev < 0.003), dev


def test_stressed_preset_voltages_sag_and_inverter_4_carries_most_q():
    core = run_to_steady_state("stressed")
    dev = core.v[0] / core.v_ref - 1
    assert np.all(dev < -0.01) and np.all(dev > -0.05), dev
    assert int(np.argmax(core.q[0])) == 3
    others = np.delete(core.q[0], 3)
    assert core.q[0, 3] > 2 * others.max()


def test_paper_physics_holds_angles_and_uses_the_voltage_only_q():
    core = run_to_steady_state("stressed", physics="paper", steps=30)
    assert np.array_equal(core.omega, np.zeros_like(core.omega))
    assert np.array_equal(core.zr, np.ones_like(core.zr))
    assert np.array_equal(core.zi, np.zeros_like(core.zi))
    v, b = core.v[0], core.b[0]
    np.testing.assert_allclose(core.q[0], -v * (b @ v), rtol=1e-12)
    # and it differs from the phasor model's Q at the same voltages (the angles matter there)
    phasor = run_to_steady_state("stressed", physics="phasor", steps=30)
    assert np.abs(phasor.q[0] - core.q[0]).max() > 1.0


# --------------------------------------------------------------------------- integration accuracy
RK4_SCENARIOS = ["load_step", "line_switch", "comm_change", "nmpc_compare", "random_train"]
#: a fixed, non-zero action per inverter, of both signs and up to full scale
FIXED_ACTION = np.array([[0.5, -0.3, 0.8, 1.0, -1.0]])
#: actions redrawn at random every control step (the worst case for the integrator)
JUMPING_ACTIONS = np.random.default_rng(0).uniform(-1, 1, (300, 1, N_INV))
ACTIONS = {
    "zero": lambda k: np.zeros((1, N_INV)),
    "fixed": lambda k: FIXED_ACTION,
    "jumping": lambda k: JUMPING_ACTIONS[k],
}


def _voltage_trajectory(scenario, preset, substep_s=None, action=ACTIONS["zero"], seconds=6.0):
    """V (steps, n_inv) over the first ``seconds``; ``substep_s=None`` uses the env's default."""
    kw = {} if substep_s is None else {"max_substep_s": substep_s}
    core = MicrogridCore(1, scenario=scenario, preset=preset, **kw)
    core.reset_row(0, seed=1234)
    steps = min(core.max_cycles, int(round(seconds / core.dt)))
    out = np.empty((steps, N_INV))
    for k in range(steps):
        core.step(action(k))
        out[k] = core.v[0]
    return out, core.dt / core.n_sub


@pytest.mark.parametrize("action", sorted(ACTIONS))
@pytest.mark.parametrize("preset", ["paper", "stressed"])
@pytest.mark.parametrize("scenario", RK4_SCENARIOS)
def test_default_substep_is_within_1e6_volt_of_a_1ms_reference(scenario, preset, action):
    """Time: < 1e-6 V against a 1 ms RK4 reference, flat-start transient included,
    over the first 6 s (the event at 5 s included; nmpc_compare runs 3 s)."""
    ref, h_ref = _voltage_trajectory(scenario, preset, 0.001, ACTIONS[action])
    got, h = _voltage_trajectory(scenario, preset, None, ACTIONS[action])
    assert h_ref == pytest.approx(0.001) and 0.001 < h <= 0.01
    assert ref.shape[0] >= 60 or scenario == "nmpc_compare"
    err = np.abs(got - ref).max()
    assert err < 1e-6, f"{scenario}/{preset}/{action}: {err:.2e} V with a {h * 1e3:.2f} ms substep"


def test_a_5ms_substep_is_not_enough_on_the_stressed_preset():
    """Guards the test above: it can fail (5 ms with jumping actions is ~5e-6 V off)."""
    ref, _ = _voltage_trajectory("load_step", "stressed", 0.001, ACTIONS["jumping"], seconds=1.0)
    got, _ = _voltage_trajectory("load_step", "stressed", 0.005, ACTIONS["jumping"], seconds=1.0)
    assert np.abs(got - ref).max() > 1e-6


# --------------------------------------------------------------------------- numba kernel
def _random_batch(rows, seed, n_networks=8):
    """Random states, inputs and (n_networks distinct, tiled) reduced networks for ``rows`` rows."""
    rng = np.random.default_rng(seed)
    core = MicrogridCore(1)
    theta = rng.uniform(-math.pi, math.pi, (rows, N_INV))
    grid = core.grid
    g = np.empty((n_networks, N_INV, N_INV))
    b = np.empty((n_networks, N_INV, N_INV))
    for r in range(n_networks):
        load = rng.uniform(0, 3000, grid.n_buses)
        red = reduce_network(grid, rng.random(grid.n_lines) > 0.1, load, 0.5 * load, float(core.v_ref[0]))
        g[r], b[r] = red.y_red.real, red.y_red.imag
    pick = np.arange(rows) % n_networks
    state = (np.cos(theta), np.sin(theta), rng.normal(0, 0.5, (rows, N_INV)),
             rng.uniform(0.9, 1.1, (rows, N_INV)) * core.v_ref)
    u = rng.uniform(-17, 17, (rows, N_INV))
    return state, u, g[pick], b[pick], core.params


needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


@needs_numba
@pytest.mark.parametrize("phasor", [True, False])
def test_numba_kernel_matches_the_numpy_reference(phasor):
    (zr, zi, om, v), u, g, b, params = _random_batch(8, seed=5)
    a = (zr, zi, om, v)
    c = (zr, zi, om, v)
    for _ in range(50):
        a = rk4_step(*a[:4], u, g, b, params, 0.1, 20, phasor, backend="numba")
        c = rk4_step(*c[:4], u, g, b, params, 0.1, 20, phasor, backend="numpy")
    np.testing.assert_allclose(a[3], c[3], rtol=0, atol=1e-9)  # V
    np.testing.assert_allclose(a[2], c[2], rtol=0, atol=1e-9)  # omega
    np.testing.assert_allclose(a[0], c[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[1], c[1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a[5], c[5], rtol=1e-9, atol=1e-6)  # Q
    assert np.abs(a[3] - v).max() > 1.0  # the state really moved


@needs_numba
def test_parallel_kernel_is_bit_identical_to_the_serial_one():
    """Every batch size (serial, SIMD-block and parallel paths) gives each row bit for bit what
    that row gives alone: the faces and the vector env rely on it."""
    assert PARALLEL_MIN_ROWS >= 2
    sizes = sorted({1, 3, getattr(physics, "BLOCK_MIN_ROWS", 32), PARALLEL_MIN_ROWS, PARALLEL_MIN_ROWS + 3})
    (zr, zi, om, v), u, g, b, params = _random_batch(max(sizes), seed=9)
    check = [0, 1, 2, 30, PARALLEL_MIN_ROWS - 1, PARALLEL_MIN_ROWS + 2]
    alone = {}
    for r in check:
        s = slice(r, r + 1)
        alone[r] = rk4_step(zr[s], zi[s], om[s], v[s], u[s], g[s], b[s], params, 0.1, 20, True, backend="numba")
    for n in sizes:
        s = slice(0, n)
        out = rk4_step(zr[s], zi[s], om[s], v[s], u[s], g[s], b[s], params, 0.1, 20, True, backend="numba")
        for r in (r for r in check if r < n):
            for x_batch, x_one in zip(out, alone[r]):
                assert np.array_equal(x_batch[r], x_one[0]), (n, r)


# --------------------------------------------------------------------------- isolated buses
def test_isolated_load_bus_is_dropped_and_reported(paper_grid):
    closed = np.array([ln.name not in ("B17", "B20") for ln in paper_grid.lines])
    load = np.zeros(paper_grid.n_buses)
    load[[b - 1 for b in paper_grid.load_buses]] = 1000.0
    red = reduce_network(paper_grid, closed, load, 0.5 * load, 169.7)
    assert red.dropped_buses == (14,)
    assert np.all(np.isfinite(red.y_red))
    # bus 14 and its load no longer matter: the same reduction with bus 14 unloaded (which would
    # make Y_ee singular if the bus were kept) and the full solve without bus 14
    load14 = load.copy()
    load14[13] = 0.0
    red0 = reduce_network(paper_grid, closed, load14, 0.5 * load14, 169.7)
    assert red0.dropped_buses == (14,)
    np.testing.assert_allclose(red0.y_red, red.y_red, rtol=1e-12)
    e = 169.7 * np.exp(1j * np.linspace(-0.2, 0.2, N_INV))
    _, i_bus = full_solve(paper_grid, closed, load, 0.5 * load, 169.7, e, skip_buses=(14,))
    s_full = e * np.conj(i_bus[[b - 1 for b in paper_grid.inverter_buses]])
    np.testing.assert_allclose(e * np.conj(red.y_red @ e), s_full, rtol=1e-9)


def test_env_survives_an_isolated_bus_and_reports_it():
    sc = {"name": "island14", "duration_s": 1.0,
          "initial": {"open_lines": ["B17", "B20"], "loads": {"default": "base"}}}
    env = microgrid_v0.parallel_env(scenario=sc)
    _, infos = env.reset(seed=0)
    assert all(info["n_dropped_buses"] == 1 for info in infos.values()) and env.dropped_buses() == [14]
    for _ in range(10):
        obs, _, term, _, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
    assert not any(term.values())
    assert all(np.all(np.isfinite(o)) for o in obs.values())
    assert infos["inverter_1"]["n_dropped_buses"] == 1 and env.dropped_buses() == [14]
    gym_env = MicrogridEnv(scenario=sc)
    assert gym_env.reset(seed=0)[1]["n_dropped_buses"] == 1 and gym_env.dropped_buses() == [14]
    # a grid with nothing open reports nothing
    env2 = microgrid_v0.parallel_env(scenario=dict(sc, initial={"loads": {"default": "base"}}))
    _, infos2 = env2.reset(seed=0)
    assert infos2["inverter_1"]["n_dropped_buses"] == 0 and env2.dropped_buses() == []

"""Grids of any size: the synthetic family, the sparse network against the dense Kron reduction,
the automatic substep on each grid's own stiffness, and the PettingZoo API at 100 agents."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from mg_envs import microgrid_v0
from mg_envs.sim.networks import SPARSE_MIN_INVERTERS
from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.substep import fastest_eigenvalue, fastest_eigenvalue_sparse
from mg_envs.grids.grid_io import load_grid, shipped_grids
from mg_envs.grids.network import energized_buses, reduce_network
from mg_envs.sim.physics import HAVE_NUMBA
from mg_envs.grids.sparse_network import sparse_network
from mg_envs.grids.synthetic import synthetic_grid

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the sparse kernels need numba")


def scenario_for(grid, duration_s=2.0, events=()):
    """A scenario that fits any grid: base load at its load buses, then ``events``."""
    graph = grid.default_comm_graph
    return {"name": "scale_test", "duration_s": duration_s, "control_period_s": 0.1,
            "initial": {"loads": {"default": "base"}, "comm_graph": graph}, "events": list(events)}


def lossless(n, topology, seed=0):
    return synthetic_grid(n, topology, seed, r_over_x=(0.0, 0.0), stub_r_over_x=0.0)


# --------------------------------------------------------------------------- synthetic family
def test_synthetic_grid_is_seeded_sized_and_lossy():
    a = synthetic_grid(50, "meshed", seed=3)
    assert a == synthetic_grid(50, "meshed", seed=3) and a.lines != synthetic_grid(50, "meshed", seed=4).lines
    assert a.n_buses == 100 and a.n_inverters == 50 and a.load_buses == tuple(range(1, 51))
    assert a.n_lines == 50 + 50 + 5                      # ring, couplings, round(0.1 n) chords
    rx = [ln.r_ohm / (2 * np.pi * 60 * ln.l_mh * 1e-3) for ln in a.lines if ln.name.startswith("L")]
    assert 0.1 - 1e-4 <= min(rx) and max(rx) <= 0.5 + 1e-4
    feeder = synthetic_grid(20, "feeder")
    assert feeder.n_lines == 19 + 20                     # a tree backbone plus the couplings
    assert energized_buses(feeder, np.ones(feeder.n_lines, dtype=bool)).all()


@pytest.mark.parametrize("topology", ["feeder", "ring", "meshed"])
def test_electrical_neighbour_graph_is_connected_and_follows_the_backbone(topology):
    grid = synthetic_grid(30, topology, seed=1)
    adj = grid.comm_adjacency("electrical")
    backbone = {(ln.from_bus, ln.to_bus) for ln in grid.lines if ln.name.startswith("L")}
    assert {(i + 1, j + 1) for i, j in zip(*np.nonzero(np.triu(adj)))} == backbone
    reach = np.eye(30, dtype=bool)
    for _ in range(30):
        reach = reach | (reach.astype(float) @ adj > 0)
    assert reach.all()
    assert (grid.comm_adjacency("electrical_2hop") >= adj).all()


def test_synthetic_grid_rejects_bad_arguments():
    with pytest.raises(ValueError, match=r"n_inverters=2: expected an integer >= 3"):
        synthetic_grid(2)
    with pytest.raises(ValueError, match=r"topology='star': expected one of"):
        synthetic_grid(10, "star")
    with pytest.raises(ValueError, match=r"r_over_x=\(0.5, 0.1\): expected finite 0 <= low <= high"):
        synthetic_grid(10, r_over_x=(0.5, 0.1))


# --------------------------------------------------------------------------- sparse network
@pytest.mark.parametrize("grid", [load_grid(), synthetic_grid(12, "feeder"), synthetic_grid(40, "meshed", 2),
                                  lossless(25, "ring")], ids=lambda g: g.name)
def test_sparse_factor_is_the_kron_reduction(grid):
    rng = np.random.default_rng(0)
    for _ in range(3):
        closed = rng.random(grid.n_lines) > 0.15
        load = np.zeros(grid.n_buses)
        load[np.array(grid.load_buses) - 1] = rng.uniform(0, 3000, len(grid.load_buses))
        dense = reduce_network(grid, closed, load, 0.4 * load, 169.7)
        net = sparse_network(grid, closed, load, 0.4 * load, 169.7)
        assert net.dropped_buses == dense.dropped_buses
        np.testing.assert_allclose(net.dense(), dense.y_red, rtol=0, atol=1e-12 * np.abs(dense.y_red).max())


@needs_numba
def test_stiffness_estimate_without_the_dense_jacobian_agrees():
    grid = synthetic_grid(30, "meshed", 5)
    core = MicrogridCore(1, scenario=scenario_for(grid), grid=grid, preset="stressed", network="dense")
    cfg = core._fixed.initial
    net = sparse_network(grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, core.v_nominal)
    red = reduce_network(grid, cfg.line_closed, cfg.load_p_w, cfg.load_q_var, core.v_nominal)
    for phasor in (True, False):
        dense = fastest_eigenvalue(red.y_red.real, red.y_red.imag, core.params, phasor)
        assert fastest_eigenvalue_sparse(net, core.params, phasor) == pytest.approx(dense, rel=1e-5)


def test_network_choice_is_automatic_and_can_be_forced():
    small = MicrogridCore(1)
    assert small.network == "dense" and small.g is not None
    big = synthetic_grid(SPARSE_MIN_INVERTERS, "ring")
    assert MicrogridCore(1, scenario=scenario_for(big), grid=big).network == ("sparse" if HAVE_NUMBA else "dense")
    assert MicrogridCore(1, scenario=scenario_for(big), grid=big, network="dense").network == "dense"
    with pytest.raises(ValueError, match=r"network='sparse' runs on the numba kernels; backend='numpy'"):
        MicrogridCore(1, network="sparse", backend="numpy")
    with pytest.raises(ValueError, match=r"network='sparce'.*expected one of"):
        MicrogridCore(1, network="sparce")


def _isolating_events(grid, bus):
    """Open the coupling of inverter ``bus`` and every backbone line at backbone bus ``bus``."""
    names = [ln.name for ln in grid.lines if bus in (ln.from_bus, ln.to_bus)]
    return [
        {"t_s": 0.5, "kind": "load", "buses": list(range(1, grid.n_inverters + 1, 3)), "level": "step"},
        {"t_s": 1.0, "kind": "line", "lines": names, "status": "open"},
        {"t_s": 1.5, "kind": "line", "lines": names, "status": "closed"},
    ]


@needs_numba
@pytest.mark.parametrize("grid", [synthetic_grid(8, "feeder", 1), synthetic_grid(30, "meshed", 2),
                                  lossless(30, "ring", 3), synthetic_grid(120, "feeder", 4)], ids=lambda g: g.name)
def test_sparse_and_dense_trajectories_agree_with_events(grid):
    bus = 3
    sc = scenario_for(grid, 2.0, _isolating_events(grid, bus))
    rows = 3
    runs = {}
    for network in ("dense", "sparse"):
        core = MicrogridCore(rows, scenario=sc, grid=grid, preset="stressed", network=network)
        core.reset_rows(np.arange(rows), [7, 8, 9])
        rng = np.random.default_rng(1)
        trace, dropped = [], set()
        for _ in range(core.max_cycles):
            rew, *_ = core.step(rng.uniform(-1, 1, (rows, grid.n_inverters)))
            trace.append(np.concatenate([core.v, core.q / 1e3, rew]))
            dropped |= set(core.dropped[0])
        runs[network] = (np.array(trace), dropped, core.n_sub)
    (dv, d_dropped, d_sub), (sv, s_dropped, s_sub) = runs["dense"], runs["sparse"]
    assert d_sub == s_sub
    assert d_dropped == s_dropped == {bus}              # the isolated load bus, reported
    assert np.abs(dv[:, :rows] - sv[:, :rows]).max() <= 1e-9   # V
    np.testing.assert_allclose(sv, dv, rtol=0, atol=1e-7)       # kvar and reward
    assert np.abs(np.diff(dv[:, 0], axis=0)).max() > 1e-3      # the events move the voltages


# --------------------------------------------------------------------------- integration accuracy
def _trajectory(grid, preset, substep_s, seconds=2.0):
    events = [{"t_s": 1.0, "kind": "load", "buses": list(grid.load_buses)[::2], "level": "step"}]
    kw = {} if substep_s is None else {"max_substep_s": substep_s}
    core = MicrogridCore(1, scenario=scenario_for(grid, seconds, events), grid=grid, preset=preset, **kw)
    core.reset_row(0, seed=3)
    actions = np.random.default_rng(0).uniform(-1, 1, (core.max_cycles, 1, grid.n_inverters))
    out = np.empty((core.max_cycles, grid.n_inverters))
    for k in range(core.max_cycles):
        core.step(actions[k])
        out[k] = core.v[0]
    return out, core


def _accuracy_cases():
    grids = [load_grid(name) for name in shipped_grids()]
    grids += [synthetic_grid(10, "ring"), synthetic_grid(60, "meshed"),
              synthetic_grid(40, "feeder", l_mh=(0.05, 0.3), r_over_x=(1.0, 3.0))]
    # a grid with presets of its own (a literature grid at its voltage level) runs those
    return [pytest.param(g, p, id=f"{g.name}-{p}") for g in grids
            for p in (sorted(getattr(g, "presets", None) or {}) or ["paper", "stressed"])]


@pytest.mark.parametrize(("grid", "preset"), _accuracy_cases())
def test_automatic_substep_is_within_1e6_volt_per_169_7_volt_of_a_finer_reference(grid, preset):
    """Actions redrawn at random every step (the worst case) and a load step at 1 s; the reference
    takes substeps 10 times shorter than the automatic ones. The bound is per unit: 1e-6 V on the
    paper's 169.7 V (5.9e-9 p.u.) at every voltage level."""
    from mg_envs.grids.presets import V_REF_PAPER_V

    got, core = _trajectory(grid, preset, None)
    ref, fine = _trajectory(grid, preset, core.dt / (10 * core.n_sub) * (1 + 1e-9))
    assert fine.n_sub == 10 * core.n_sub
    err = np.abs(got - ref).max() / float(np.max(core.v_ref))
    assert err < 1e-6 / V_REF_PAPER_V, f"{grid.name}/{preset}: {err:.2e} p.u. with {core.n_sub} substeps"


def test_the_substep_rule_is_per_unit_the_mv_grids_take_fewer_substeps():
    """The same per-unit accuracy at 20 kV as at 169.7 V: the substep does not shrink with the
    voltage level, so cigre_mv takes about as many substeps as the paper grid's stressed preset."""
    core = MicrogridCore(1, grid="cigre_mv", scenario="load_step")
    assert core.n_sub < 50 and core.max_substep_s > 2e-3


def test_stiffer_lines_get_a_shorter_substep():
    """Short resistive (LV-like) lines make the droop dynamics faster: the substep follows."""
    normal = synthetic_grid(10, "ring")
    stiff = synthetic_grid(10, "ring", l_mh=(0.01, 0.05), r_over_x=(2.0, 4.0), stub_l_mh=(0.05, 0.1))
    a = MicrogridCore(1, scenario=scenario_for(normal), grid=normal, preset="stressed")
    b = MicrogridCore(1, scenario=scenario_for(stiff), grid=stiff, preset="stressed")
    assert b.fastest_eigenvalue > 3 * a.fastest_eigenvalue and b.n_sub > 2 * a.n_sub


# --------------------------------------------------------------------------- 100 agents
@needs_numba
def test_pettingzoo_parallel_api_at_100_agents():
    grid = synthetic_grid(100, "meshed")
    env = microgrid_v0.parallel_env(grid=grid, scenario=scenario_for(grid, 1.0))
    assert len(env.possible_agents) == 100 and env.unwrapped.core.network == "sparse"
    parallel_api_test(env, num_cycles=12)


@needs_numba
@pytest.mark.parametrize("rows", [2, 3, 4, 70])
def test_sparse_rows_are_bit_identical_alone_and_in_batches(rows):
    """The faces agree bit for bit: a row stepped alone (PettingZoo, one row, a chunk of one)
    equals the same row inside a batch (vector env: chunks of 2, 4 or up to 32 rows, threads)."""
    grid = synthetic_grid(40, "feeder", 6)
    sc = scenario_for(grid, 2.0, _isolating_events(grid, 2))
    batch = MicrogridCore(rows, scenario=sc, grid=grid, network="sparse")
    batch.reset_rows(np.arange(rows), list(range(30, 30 + rows)))
    r = rows - 1
    alone = MicrogridCore(1, scenario=sc, grid=grid, network="sparse")
    alone.reset_row(0, seed=30 + r)
    actions = np.random.default_rng(2).uniform(-1, 1, (alone.max_cycles, rows, grid.n_inverters))
    for k in range(alone.max_cycles):
        batch.step(actions[k])
        alone.step(actions[k, r:r + 1])
        assert np.array_equal(batch.v[r], alone.v[0]) and np.array_equal(batch.q[r], alone.q[0])
        assert np.array_equal(batch.observations()[r], alone.observations()[0])


def test_probe_keeps_the_paper_substeps_and_refines_a_lossy_grid():
    """The eigenvalue rule's n_sub on the paper grid passes the probe (unchanged: 23 and 36
    substeps of load_step); on a lossy synthetic grid the probe adds substeps to the rule's."""
    from mg_envs.sim.substep import PROBE_TOL_V, substep_for  # at 169.7 V the tolerance is PROBE_TOL_V

    for preset, n_sub in (("paper", 23), ("stressed", 35)):
        core = MicrogridCore(1, scenario="load_step", preset=preset)
        assert core.n_sub == n_sub and core.substep_probe_error_v < PROBE_TOL_V
    grid = synthetic_grid(10, "meshed")
    core = MicrogridCore(1, scenario=scenario_for(grid), grid=grid, preset="stressed")
    rule = int(np.ceil(core.dt / substep_for(core.fastest_eigenvalue, float(core.v_ref.max())) - 1e-9))
    assert core.n_sub > rule and core.substep_probe_error_v <= PROBE_TOL_V


@needs_numba
@pytest.mark.parametrize("physics", ["phasor", "paper"])
@pytest.mark.parametrize("scenario", ["load_step", "line_switch"])
def test_paper_grid_on_the_sparse_network_agrees_with_its_dense_default(scenario, physics):
    """The paper grid stays on the dense network by default; forced onto the sparse one it gives
    the same trajectory to 1e-9 V (whole episode, the 5 s event included, random inputs)."""
    runs = {}
    for network in ("auto", "sparse"):
        core = MicrogridCore(1, scenario=scenario, preset="stressed", physics=physics, network=network)
        core.reset_row(0, seed=4)
        actions = np.random.default_rng(4).uniform(-1, 1, (core.max_cycles, 1, core.n_inv))
        runs[core.network] = np.array([(core.step(a), core.v[0].copy())[1] for a in actions])
    assert set(runs) == {"dense", "sparse"}
    assert np.abs(runs["dense"] - runs["sparse"]).max() <= 1e-9


# --------------------------------------------------------------------------- cost of construction
def _connected(n, edges):
    parent = list(range(n + 1))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        parent[find(a)] = find(b)
    return len({find(k) for k in range(1, n + 1)}) == 1


@pytest.mark.parametrize("n", [3, 5, 64, 65, 300, 5000])
def test_random_connected_graphs_are_connected_with_the_extra_edges_asked_for(n):
    from mg_envs.scenarios.sampling import random_connected_edges

    pairs = n * (n - 1) // 2
    for seed in range(4):
        for extra in (0, 1, 7, 10**9):
            if extra == 10**9 and n > 300:
                continue  # the complete graph of 5000 inverters is 12.5 million edges
            edges = random_connected_edges(n, extra, np.random.default_rng(seed))
            assert edges == random_connected_edges(n, extra, np.random.default_rng(seed))  # seeded
            assert list(edges) == sorted(set(edges)) and all(1 <= a < b <= n for a, b in edges)
            assert len(edges) == min(n - 1 + extra, pairs) and _connected(n, edges)


def test_the_extra_edges_of_a_large_graph_are_uniform_over_the_missing_pairs():
    """Beyond DENSE_EDGE_DRAW_MAX_INVERTERS the extra edges are drawn pair by pair: each inverter is
    an end of the one extra edge with probability 2/n, as with the permutation of missing pairs."""
    from mg_envs.scenarios.sampling import DENSE_EDGE_DRAW_MAX_INVERTERS, random_connected_edges

    n, draws = DENSE_EDGE_DRAW_MAX_INVERTERS + 6, 4000
    counts = np.zeros(n + 1)
    for seed in range(draws):
        rng = np.random.default_rng(seed)
        tree = set(random_connected_edges(n, 0, np.random.default_rng(seed)))
        (extra,) = set(random_connected_edges(n, 1, rng)) - tree
        counts[list(extra)] += 1
    expected = 2 * draws / n
    chi2 = float(((counts[1:] - expected) ** 2 / expected).sum())
    assert chi2 < 130  # chi-square with n - 1 = 69 degrees of freedom: p < 1e-5 beyond 130
    assert counts[1:].min() > 0


@needs_numba
def test_auto_network_keeps_every_shipped_grid_and_builds_few_inverters_on_many_buses_by_a_sparse_lu():
    from mg_envs.sim.networks import auto_network
    from mg_envs.grids.grid import Grid, Line
    from mg_envs.grids.network import (
        DENSE_SOLVE_MAX_BUSES, admittance_matrix, kron_reduce, load_admittances, reduce_network,
    )

    assert auto_network(SPARSE_MIN_INVERTERS, True) == "sparse" and auto_network(9, True) == "dense"
    assert auto_network(500, False) == "dense"  # no numba, the numpy backend or trips
    expected = {"ieee14_paper": "dense", "small6": "dense", "cigre_lv": "sparse", "ieee33": "sparse", "cigre_mv": "sparse"}
    assert sorted(expected) == shipped_grids()
    for name, network in expected.items():
        assert MicrogridCore(1, grid=name, scenario="random_train").network == network
    for n, network in ((3, "dense"), (9, "dense"), (10, "sparse"), (40, "sparse")):
        assert MicrogridCore(1, grid=f"synthetic_feeder_{n}", scenario="random_train").network == network
    # few inverters on many buses: the dense network, its reduction by a sparse LU equal to the dense solve
    n_buses = 2 * DENSE_SOLVE_MAX_BUSES
    lines = tuple(Line(f"L{k}", k, k + 1, 0.5 + 0.01 * (k % 7), 0.05) for k in range(1, n_buses)) + \
        (Line("tie", 7, n_buses - 7, 2.0, 0.1, normally_open=True),)
    chain = Grid(name="chain", n_buses=n_buses, lines=lines, inverter_buses=(1, n_buses // 2, n_buses),
                 load_buses=tuple(range(1, n_buses + 1)), comm_graphs={"line": ((1, 2), (2, 3))}, default_comm_graph="line")
    rng = np.random.default_rng(0)
    for closed in (chain.normally_closed(), np.ones(chain.n_lines, bool), rng.random(chain.n_lines) > 0.01):
        p, q = rng.uniform(0, 50, n_buses), rng.uniform(-10, 20, n_buses)
        red = reduce_network(chain, closed, p, q, 169.7)
        y = admittance_matrix(chain, closed, load_admittances(p, q, 169.7))
        alive = energized_buses(chain, closed)
        inv = np.array(chain.inverter_buses) - 1
        elim = np.flatnonzero(alive & ~np.isin(np.arange(n_buses), inv))
        exact = kron_reduce(y, inv, elim)
        assert np.abs(red.y_red - exact).max() <= 1e-10 * np.abs(exact).max()
    sc = {"name": "chain", "duration_s": 1.0, "initial": {"loads": {"default": {"p_w": 30.0, "q_var": 10.0}}},
          "events": [{"t_s": 0.5, "kind": "line", "lines": ["tie"], "status": "closed"}]}
    auto, sparse = MicrogridCore(1, grid=chain, scenario=sc), MicrogridCore(1, grid=chain, scenario=sc, network="sparse")
    assert auto.network == "dense" and sparse.network == "sparse" and auto.n_sub == sparse.n_sub
    for core in (auto, sparse):
        core.reset_row(0, seed=0)
        for _ in range(10):
            core.step(np.full((1, 3), 0.3))
    np.testing.assert_allclose(auto.v, sparse.v, rtol=0, atol=1e-9 * float(auto.v_ref.max()))


def test_the_largest_synthetic_name_is_accepted_and_one_more_is_refused_by_name():
    from mg_envs.errors import GridError
    from mg_envs.grids.grid_io import MAX_SYNTHETIC_INVERTERS

    grid = load_grid(f"synthetic_meshed_{MAX_SYNTHETIC_INVERTERS}_seed1")
    assert grid.n_inverters == MAX_SYNTHETIC_INVERTERS and grid.n_buses == 2 * MAX_SYNTHETIC_INVERTERS
    with pytest.raises(GridError, match=rf"asks for {MAX_SYNTHETIC_INVERTERS + 1} inverters; synthetic grids by "
                                        rf"name have at most {MAX_SYNTHETIC_INVERTERS}"):
        load_grid(f"synthetic_meshed_{MAX_SYNTHETIC_INVERTERS + 1}_seed1")

"""Controllers on every grid: identification at scale, shipped models per grid, the centralised MPC.

Measured when these tests were written (shipped models, ``load_step`` of each grid, final worst
|V - V_ref| in % of V_ref): ieee33 0.017 (droop 0.365), cigre_lv 0.021 (droop 0.611), cigre_mv
0.024 (droop 0.224); the centralised MPC 0.007-0.012. On the 24-inverter synthetic grid the
identified models predict V_i 0.5 s ahead within 0.01-0.03 % on held-out windows.
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines.central_mpc import central_mpc_policy
from mg_envs.evaluation.cli import main
from baselines.droop import droop_policy
from baselines.koopman import PAPER_GRID, bundle_filename, default_n_windows, identify, load_bundle
from baselines.koopman_dmpc import koopman_dmpc_policy
from mg_envs.grids.grid_io import load_grid, shipped_grids
from mg_envs.policy import rollout
from mg_envs.grids.presets import get_preset
from mg_envs.grids.synthetic import synthetic_grid

#: Final worst |V - V_ref| (fraction of V_ref) Koopman-DMPC must reach after each grid's load step.
DMPC_FINAL_BOUND_FRAC = 0.002
#: Final worst |V - V_ref| the droop alone leaves on each benchmark grid at least: the grid needs
#: secondary control at all (cigre_mv's line charging supplies part of its reactive load, so its
#: droop offset is about 0.19 %).
NEEDS_CONTROL_FRAC = 0.0015
BENCHMARK_GRIDS = ("ieee33", "cigre_lv", "cigre_mv")


def final_worst_frac(traj) -> float:
    return float(np.max(np.abs(traj.v[-1] - traj.v_ref_v) / traj.v_ref_v))


def small_step(n_buses_loaded: int) -> dict:
    """A load step for grids without scenarios of their own: every third load bus from off to step."""
    buses = list(range(1, n_buses_loaded + 1, 3))
    return {"name": "test_step", "duration_s": 6.0, "control_period_s": 0.1,
            "initial": {"loads": {"default": "base", "buses": {str(b): "off" for b in buses}}},
            "events": [{"t_s": 2.0, "kind": "load", "buses": buses, "level": "step"}]}


# --- identification at scale -------------------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic24():
    grid = synthetic_grid(24, "meshed", 0)
    return grid, identify("paper", grid=grid, sample_period_s=0.1, n_windows=default_n_windows(24))


def test_identification_on_a_24_inverter_grid_gives_one_model_per_inverter(synthetic24):
    grid, bundle = synthetic24
    assert len(bundle.models) == grid.n_inverters == 24
    assert bundle.grid == grid.name and bundle.control_period_s == 0.1
    for inv in bundle.validation["inverters"]:
        # the constant observable is carried exactly: an eigenvalue 1, no unstable one beyond it
        assert inv["spectral_radius"] == pytest.approx(1.0, abs=1e-9)
        # held-out windows, 0.5 s ahead: the paper's "below 1 %", with a margin
        assert inv["multi_step_mean_rel_pct"][-1] < 0.2


def test_identification_data_of_one_simulation_serve_every_inverter():
    from baselines.identification import collect_identification_data

    grid = synthetic_grid(20, "ring", 3)
    data = collect_identification_data("paper", grid=grid, n_windows=2, sample_period_s=0.1, seed=1)
    assert data.v.shape == (2, 101, 20) and data.u.shape == (2, 100, 20)
    adj = grid.comm_adjacency(grid.default_comm_graph)
    np.testing.assert_allclose(data.vbar, data.v @ adj.T / adj.sum(axis=1), rtol=0, atol=1e-9)
    # the paper's excitation: held 1.7 s (17 samples), within +-1 V
    assert np.all(np.abs(data.u) <= 1.0) and np.all(data.u[:, :17] == data.u[:, :1])


def test_sample_period_must_divide_the_hold_time():
    from baselines.identification import collect_identification_data

    with pytest.raises(ValueError, match=r"sample_period_s=0\.3: expected a positive period that divides the input hold time 1\.7 s"):
        collect_identification_data("paper", grid="small6", n_windows=2, sample_period_s=0.3)


# --- shipped models per grid ---------------------------------------------------------------------

def test_bundle_names_are_keyed_by_grid_preset_and_observables():
    assert bundle_filename("nominal", "paper+const", "ieee33") == "koopman_ieee33_nominal_paper_const.json"
    assert bundle_filename("paper", "paper", PAPER_GRID) == bundle_filename("paper", "paper") == "koopman_paper_paper.json"


@pytest.mark.parametrize("grid_name", shipped_grids())
def test_every_shipped_grid_has_models_for_its_default_preset(grid_name):
    grid = load_grid(grid_name)
    preset = get_preset(None, grid).name
    for obs in ("paper", "paper+const"):
        bundle = load_bundle(preset, obs, grid=grid_name)
        assert len(bundle.models) == grid.n_inverters
        assert bundle.grid == grid_name and bundle.preset == preset and bundle.observables == obs


@pytest.mark.parametrize("grid_name", [g for g in shipped_grids() if g != PAPER_GRID])
def test_shipped_models_were_fitted_on_the_grids_current_communication_graph(grid_name):
    """Vbar in the data is the mean over the identification graph: a model fitted on another
    graph (the grid file changed since) is stale; refit with python -m baselines.koopman --grid."""
    from baselines.identification import identification_scenario

    grid = load_grid(grid_name)
    graph = identification_scenario("identification", grid).comm_graph or grid.default_comm_graph
    edges = {tuple(sorted(e)) for e in grid.comm_graphs[graph]}
    assert set(load_bundle(None, grid=grid_name).comm_edges) == edges


def test_a_missing_bundle_names_the_command_that_fits_it():
    with pytest.raises(FileNotFoundError, match=r"grid 'synthetic_ring_10_seed0'.*fit them with: "
                                                 r"python -m baselines\.koopman --grid synthetic_ring_10_seed0 --preset paper"):
        load_bundle("paper", grid="synthetic_ring_10")


def test_mg_eval_on_a_grid_without_models_exits_1_naming_the_command(tmp_path, capsys):
    code = main(["run", "koopman-dmpc", "--grid", "synthetic_ring_10", "--scenario", "random_test",
                 "--out", str(tmp_path), "--no-plots", "--quiet", "--max-cycles", "2"])
    assert code == 1
    assert "python -m baselines.koopman --grid synthetic_ring_10_seed0 --preset paper" in capsys.readouterr().err


def test_mg_eval_rejects_an_unknown_grid_with_a_suggestion(tmp_path, capsys):
    code = main(["run", "droop", "--grid", "ieee34", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    assert "did you mean 'ieee33'" in capsys.readouterr().err


def test_mg_eval_runs_the_grids_own_scenario(tmp_path, capsys):
    code = main(["run", "koopman-dmpc", "--grid", "cigre_lv", "--scenario", "load_step", "--out", str(tmp_path),
                 "--no-plots", "--quiet", "--max-cycles", "3"])
    assert code == 0
    assert (tmp_path / "koopman-dmpc" / "cigre_lv_load_step_nominal_seed0.csv").is_file()


# --- closed loop on the benchmark grids --------------------------------------------------------

@pytest.mark.parametrize("grid_name", BENCHMARK_GRIDS)
def test_koopman_dmpc_removes_the_droop_offset_on_benchmark_grids(grid_name):
    """Droop leaves V_i = V_ref - n_i (Q_i - Q_ref,i) at steady state; the offset-free DMPC
    integrates it away through its disturbance estimate."""
    bundle = load_bundle(None, grid=grid_name)
    dmpc = rollout(koopman_dmpc_policy(bundle), scenario="load_step", grid=grid_name)
    droop = rollout(droop_policy(), scenario="load_step", grid=grid_name)
    assert dmpc.failure is None and droop.failure is None
    assert final_worst_frac(dmpc) < final_worst_frac(droop)
    assert final_worst_frac(dmpc) < DMPC_FINAL_BOUND_FRAC
    assert final_worst_frac(droop) > NEEDS_CONTROL_FRAC  # the grid needs secondary control at all


def test_koopman_dmpc_regulates_the_small6_grid_better_than_droop():
    sc = small_step(6)
    dmpc = rollout(koopman_dmpc_policy(grid="small6"), scenario=sc, grid="small6")  # the grid's shipped models
    droop = rollout(droop_policy(), scenario=sc, grid="small6")
    assert final_worst_frac(dmpc) < min(final_worst_frac(droop), DMPC_FINAL_BOUND_FRAC)


# --- the centralised MPC -------------------------------------------------------------------------

def test_without_consensus_the_central_mpc_is_the_dmpc():
    """With S = 0 the summed cost separates into the inverters' own problems: the centralised QP
    and the N distributed ones have the same minimiser, so the closed loops coincide."""
    bundle = load_bundle("paper", grid="small6")
    sc = small_step(6)
    central = rollout(central_mpc_policy(bundle, s_weight=0.0), scenario=sc, grid="small6")
    dmpc = rollout(koopman_dmpc_policy(bundle, s_weight=0.0), scenario=sc, grid="small6")
    np.testing.assert_allclose(central.u, dmpc.u, rtol=0, atol=1e-4)
    np.testing.assert_allclose(central.v, dmpc.v, rtol=0, atol=1e-5)


def test_the_central_mpc_regulates_and_follows_a_graph_change():
    bundle = load_bundle(None, grid="ieee33")
    policy = central_mpc_policy(bundle)
    traj = rollout(policy, scenario="comm_change", grid="ieee33")
    droop = rollout(droop_policy(), scenario="comm_change", grid="ieee33")
    assert policy.n_failures == 0 and traj.failure is None
    assert final_worst_frac(traj) < min(final_worst_frac(droop), DMPC_FINAL_BOUND_FRAC)


def test_the_central_mpc_rejects_a_bundle_of_another_grid():
    bundle = load_bundle("paper", grid="small6")
    with pytest.raises(ValueError, match=r"central-mpc: the Koopman bundle has 3 models but the env has 5 inverters"):
        rollout(central_mpc_policy(bundle), scenario="load_step")


def test_the_central_mpc_rejects_bad_settings():
    bundle = load_bundle("paper", grid="small6")
    with pytest.raises(ValueError, match=r"central-mpc: horizon=0; expected an integer >= 1"):
        central_mpc_policy(bundle, horizon=0)
    with pytest.raises(ValueError, match=r"central-mpc: s_weight=-1\.0; expected a finite weight >= 0"):
        central_mpc_policy(bundle, s_weight=-1.0)


# --- the report section on every grid -------------------------------------------------------------

def test_each_grid_runs_its_own_scenarios_or_a_generated_load_step():
    from baselines.reports.grids import grid_scenarios

    from dataclasses import replace

    from mg_envs.scenarios import load_scenario, scenario_from_dict

    assert grid_scenarios(load_grid("ieee33")) == ["load_step", "line_switch", "comm_change"]
    assert grid_scenarios(load_grid("small6")) == ["load_step", "line_switch", "comm_change"]
    # a grid without scenarios of its own (a synthetic one) gets the generated load step
    (step,) = grid_scenarios(load_grid("synthetic_ring_6"))
    assert step["events"][0]["buses"] == [1, 4]  # the first of every three load buses (1, ..., 6)
    assert step["events"][0]["t_s"] == 5.0 and step["duration_s"] == 10.0
    # small6 ships exactly the load step it used to be generated
    from baselines.reports.grids import generated_load_step

    shipped = load_scenario("load_step", "small6")
    assert replace(shipped, description="", grid=None) == replace(
        scenario_from_dict(generated_load_step(load_grid("small6"))), description="")


def test_the_identification_command_rejects_an_unknown_grid_with_a_suggestion(tmp_path, capsys):
    from baselines.koopman import main as koopman_main

    with pytest.raises(SystemExit) as exit_info:
        koopman_main(["--grid", "ieee34", "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "unknown grid 'ieee34' (did you mean 'ieee33'?)" in capsys.readouterr().err


def test_the_identification_command_writes_the_bundle_the_policy_loads(tmp_path):
    from baselines.koopman import main as koopman_main

    assert koopman_main(["--grid", "synthetic_ring_6", "--observables", "paper+const", "--n-windows", "2",
                         "--out", str(tmp_path)]) == 0
    path = tmp_path / "koopman_synthetic_ring_6_seed0_paper_paper_const.json"
    bundle = load_bundle(str(path))
    assert len(bundle.models) == 6 and bundle.grid == "synthetic_ring_6_seed0" and bundle.n_windows == 2
    traj = rollout(koopman_dmpc_policy(bundle), scenario=small_step(6), grid="synthetic_ring_6", max_cycles=5)
    assert traj.failure is None

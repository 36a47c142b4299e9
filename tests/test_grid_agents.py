"""Training and shipping PPO on other grids than the paper's (``agents.train --grid``).

The training reward's cost scale follows the grid's V_ref so that the same per-unit voltage
error costs the same on every grid; the shipped per-grid checkpoints act on their own grid and
refuse another with an error naming the one they need.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.shipped import GRID_SHIPPED, SHIPPED, checkpoint_path  # noqa: E402
from agents.train import PAPER_COST_SCALE_V2, TrainArgs, check_args, env_keywords  # noqa: E402
from mg_envs.evaluation import EvaluationError  # noqa: E402
from mg_envs.evaluation.policies import RunSpec, resolve_policy  # noqa: E402
from mg_envs.grid import load_grid  # noqa: E402
from mg_envs.grids.presets import get_preset  # noqa: E402
from mg_envs.scenarios import load_scenario  # noqa: E402
from mg_envs.sim.reward import RewardWeights  # noqa: E402


def test_the_paper_grid_keeps_its_tag_and_reward():
    args = TrainArgs()
    assert args.settings_tag == "ppo-shared-paper"
    assert env_keywords(args) == {"scenario": "random", "preset": "paper", "reward_weights": {"r": 0.2}}
    assert TrainArgs(critic="central", preset="stressed").settings_tag == "ppo-central-stressed"


@pytest.mark.parametrize("grid", ["ieee33", "cigre_lv", "cigre_mv", "synthetic_feeder_100"])
def test_a_one_percent_voltage_error_costs_the_same_on_every_grid(grid):
    """(0.01 V_ref)^2 / cost_scale is the paper grid's (0.01 * 169.7 V)^2 / 2.88 V^2 on every grid."""
    keywords = env_keywords(TrainArgs(grid=grid))
    g = load_grid(grid)
    v_ref = float(np.mean(get_preset(keywords["preset"], g).v_ref_v))
    paper = (0.01 * float(np.mean(get_preset("paper").v_ref_v))) ** 2 / PAPER_COST_SCALE_V2
    assert (0.01 * v_ref) ** 2 / keywords["reward_weights"]["cost_scale_v2"] == pytest.approx(paper, rel=1e-12)
    assert paper == pytest.approx(1.0, abs=0.01)
    assert keywords["grid"] == grid and keywords["preset"] == (g.default_preset or "paper")
    RewardWeights.from_any(keywords["reward_weights"])  # valid weights


def test_a_grid_names_the_checkpoint():
    assert TrainArgs(grid="cigre_mv").settings_tag == "ppo-shared-cigre-mv-nominal"
    assert TrainArgs(grid="synthetic_feeder_100", critic="central").settings_tag == \
        "ppo-central-synthetic-feeder-100-paper"
    assert TrainArgs(grid="ieee33").checkpoint_path().name == "ppo_shared_ieee33_nominal.zip"


def test_the_dmpc_pretraining_is_refused_on_a_grid_without_shipped_models():
    with pytest.raises(ValueError, match=r"pretrain='dmpc' with grid='ieee33'.*paper grid only"):
        check_args(TrainArgs(grid="ieee33", pretrain="dmpc"))


def test_every_grid_checkpoint_is_shipped_and_registered():
    from mg_envs.evaluation.policies import installed_policies

    registered = installed_policies()
    for name, (file, preset, grid) in GRID_SHIPPED.items():
        assert SHIPPED[name] == (file, preset)
        assert checkpoint_path(name).is_file() and checkpoint_path(name).with_suffix(".npz").is_file()
        assert name in registered


@pytest.mark.parametrize("name", ["ppo-shared-ieee33", "ppo-central-cigre-mv"])
def test_a_grid_checkpoint_refuses_another_grid(name):
    grid = GRID_SHIPPED[name][2]
    source = resolve_policy(name)
    with pytest.raises(EvaluationError, match=rf"acts on grid {grid} only.*pass --grid {grid}"):
        source.make(RunSpec(load_scenario("load_step"), "paper", 0))
    with pytest.raises(EvaluationError, match=rf"got grid cigre_lv: pass --grid {grid}"):
        source.make(RunSpec(load_scenario("load_step", grid="cigre_lv"), "nominal", 0, grid="cigre_lv"))


@pytest.mark.parametrize("name", sorted(GRID_SHIPPED))
def test_a_grid_checkpoint_runs_its_grid_and_pushes_low_voltages_up(name):
    """On its own grid: one action per inverter, finite; with every voltage 5 % low (v_dev =
    v_nbr_dev = -1 in the normalised observation) each inverter asks for a higher input than with
    every voltage at V_ref."""
    from mg_envs.policy import rollout

    file, preset, grid = GRID_SHIPPED[name]
    g = load_grid(grid)
    scenario = load_scenario("load_step", grid=g) if grid != "synthetic_feeder_100" else "random_test"
    policy = resolve_policy(name).make(RunSpec(load_scenario(scenario, grid=g), preset, 0, grid=grid))
    traj = rollout(policy, scenario=scenario, preset=preset, grid=grid, seed=0, max_cycles=20)
    assert traj.u.shape[1] == g.n_inverters and np.isfinite(traj.u).all()
    n = g.n_inverters
    ids = np.eye(n, dtype=np.float32)
    fields = list(policy.obs_fields)  # the checkpoint's own fields, by name
    probe = np.zeros((2, n, len(fields)), dtype=np.float32)
    probe[:, :, fields.index("degree")] = 0.5  # half the largest degree: a typical neighbourhood
    if "alive" in fields:
        probe[:, :, fields.index("alive")] = 1.0
    probe[1, :, fields.index("v_dev")] = probe[1, :, fields.index("v_nbr_dev")] = -1.0
    at_ref, low = (policy.model.predict(np.concatenate([o, ids], axis=1), deterministic=True)[0][:, 0] for o in probe)
    assert np.median(low - at_ref) > 0.0, (at_ref, low)

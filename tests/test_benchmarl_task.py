"""BenchMARL's algorithms on the batched TorchRL env through agents.benchmarl_task.

BenchMARL 1.5 needs torchrl < 0.12, so these tests run in a venv of their own (the ``benchmarl``
extra; CI's BenchMARL venv, .ci/test) and skip elsewhere.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

pytest.importorskip("benchmarl", reason="BenchMARL is not installed (the benchmarl extra, a venv of its own: "
                                        "its torchrl < 0.12 conflicts with the marl extra's)")
torch = pytest.importorskip("torch")

from benchmarl.algorithms import MaddpgConfig, MappoConfig  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from agents.benchmarl_task import MicrogridTask, MicrogridTaskClass  # noqa: E402
from agents.torchrl_env import MicrogridTorchRLEnv  # noqa: E402
from mg_envs.sim.observation import OBS_DIM  # noqa: E402

ROWS, FRAMES = 4, 200  # rows of the batched env, frames (row-steps) per iteration


def tiny_config(folder: Path) -> ExperimentConfig:
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_iters = 2
    cfg.max_n_frames = None
    for kind in ("on", "off"):
        setattr(cfg, f"{kind}_policy_collected_frames_per_batch", FRAMES)
        setattr(cfg, f"{kind}_policy_n_envs_per_worker", ROWS)
    cfg.on_policy_n_minibatch_iters = 2
    cfg.on_policy_minibatch_size = 50
    cfg.off_policy_n_optimizer_steps = 2
    cfg.off_policy_train_batch_size = 32
    cfg.evaluation, cfg.evaluation_interval, cfg.evaluation_episodes = True, FRAMES, 2
    cfg.loggers, cfg.render, cfg.checkpoint_interval = ["csv"], False, 0
    cfg.save_folder = str(folder)
    return cfg


def scalars(folder: Path, name: str) -> list[float]:
    (path,) = folder.glob(f"*/*/scalars/{name}.csv")
    with path.open() as f:
        return [float(row[1]) for row in csv.reader(f)]


@pytest.mark.parametrize("algorithm, task, config", [
    (MappoConfig, MicrogridTask.FAULTS_TRIP, {"max_cycles": 50}),
    (MaddpgConfig, MicrogridTask.MICROGRID, {"grid": "ieee33", "max_cycles": 25}),
], ids=["mappo-faults-trip", "maddpg-ieee33"])
def test_an_algorithm_trains_and_evaluates_on_the_batched_env(tmp_path, algorithm, task, config):
    exp = Experiment(task=task.get_task(config), algorithm_config=algorithm.get_from_yaml(),
                     model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(), seed=0,
                     config=tiny_config(tmp_path))
    base = exp.test_env.base_env
    assert isinstance(base, MicrogridTorchRLEnv) and base.batch_size == (2,)  # batched, no SerialEnv
    n = base.n_agents
    assert exp.group_map == {"agents": [f"inverter_{i}" for i in range(1, n + 1)]}
    assert list(exp.observation_spec["agents"].keys()) == ["observation"]  # the trip mask is no policy input
    assert exp.state_spec["state"].shape == (n * OBS_DIM,)
    before = [p.detach().clone() for p in exp.policy.parameters()]
    exp.run()
    assert exp.n_iters_performed == 2 and exp.total_frames == 2 * FRAMES
    assert any(not torch.equal(a, b) for a, b in zip(before, exp.policy.parameters()))
    # two evaluations of 2 episodes of max_cycles steps; the reward is minus a cost
    assert scalars(tmp_path, "eval_reward_episode_len_mean") == [config["max_cycles"]] * 2
    returns = scalars(tmp_path, "eval_reward_episode_reward_mean")
    assert len(returns) == 2 and all(r < 0 for r in returns)


def test_task_configs_are_checked(tmp_path):
    task = MicrogridTask.LOAD_STEP.get_from_yaml()
    assert task.config == {"scenario": "load_step"} and task.name == "LOAD_STEP"
    path = tmp_path / "task.yaml"
    path.write_text("defaults:\n  - _self_\npreset: stressed\nmax_cycles: 30\n")
    task = MicrogridTask.FAULTS_TRIP.get_from_yaml(str(path))
    assert task.config == {"preset": "stressed", "max_cycles": 30, "scenario": "faults/trip"}
    env = task.get_env_fun(num_envs=3, continuous_actions=True, seed=7, device="cpu")()
    assert env.batch_size == (3,) and task.max_steps(env) == 30 and env.core.preset.name == "stressed"
    with pytest.raises(TypeError, match=r"MicrogridTask.LOAD_STEP config: unknown keyword 'presett' "
                                        r"\(did you mean 'preset'\?\)"):
        MicrogridTask.LOAD_STEP.get_task({"presett": "paper"})
    with pytest.raises(ValueError, match=r"MicrogridTask.LOAD_STEP runs scenario 'load_step' but the config gives "
                                         r"scenario='faults/trip'; use MicrogridTask.MICROGRID"):
        MicrogridTask.LOAD_STEP.get_task({"scenario": "faults/trip"})
    with pytest.raises(ValueError, match=r"the inverters' actions are continuous; expected continuous_actions=True"):
        MicrogridTaskClass("MICROGRID", {}).get_env_fun(2, False, 0, "cpu")
    path.write_text("- scenario\n")
    with pytest.raises(ValueError, match=r"task.yaml: expected a mapping of env keywords .* found list"):
        MicrogridTask.MICROGRID.get_from_yaml(str(path))

"""BenchMARL tasks on the batched TorchRL env: run BenchMARL's algorithms on any grid and scenario.

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from agents.benchmarl_task import MicrogridTask

    task = MicrogridTask.FAULTS_TRIP.get_task({"preset": "stressed", "max_cycles": 100})
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
               critic_model_config=MlpConfig.get_from_yaml(), seed=0, config=ExperimentConfig.get_from_yaml()).run()

A member of :class:`MicrogridTask` names a shipped scenario (``LOAD_STEP`` is ``load_step``,
``FAULTS_TRIP`` is ``faults/trip``, ...); ``MICROGRID`` takes the scenario from the config. The
config holds the env keywords of ``microgrid_v0.parallel_env`` (``scenario``, ``preset``,
``grid``, ``physics``, ``max_cycles``, ``reward_weights``, ...); unknown keys are an error.
``task.get_task()`` without a config (or BenchMARL's ``get_from_yaml()``, which these tasks
answer without a YAML file) gives the scenario with the env's defaults; ``get_from_yaml(path)``
reads the config from a YAML file.

BenchMARL builds the env through :meth:`MicrogridTaskClass.get_env_fun`: one
:class:`agents.torchrl_env.MicrogridTorchRLEnv` with ``num_envs`` rows, so collection is one
simulator call per step for every row (BenchMARL wraps non-batched envs in a SerialEnv instead).
The group is ``"agents"``; the state (every inverter's observation) feeds centralised critics
(MAPPO, MADDPG, ...); the trip mask (``("agents", "mask")``) stays out of the policies' inputs.
Actions are continuous only. BenchMARL 1.5 needs torchrl < 0.12 (the ``benchmarl`` extra, a venv
of its own); the env runs on both that and the ``marl`` extra's torchrl.
"""

from __future__ import annotations

import copy
from typing import Callable

from benchmarl.environments.common import Task, TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase

from agents.torchrl_env import ENV_KEYWORDS, MicrogridTorchRLEnv, check_env_keywords

#: The shipped scenario of each named task (``MICROGRID`` takes it from the config).
SCENARIOS = {
    "LOAD_STEP": "load_step", "LINE_SWITCH": "line_switch", "COMM_CHANGE": "comm_change",
    "RANDOM_TRAIN": "random_train", "RANDOM_TEST": "random_test",
    "FAULTS_TRIP": "faults/trip", "FAULTS_RANDOM_TRAIN": "faults/random_train",
}


class MicrogridTaskClass(TaskClass):
    """A BenchMARL task: a scenario with the env keywords of ``config`` (see the module docstring)."""

    def __init__(self, name: str, config: dict | None):
        config = dict(config or {})
        check_env_keywords(config, f"MicrogridTask.{name} config")
        if name in SCENARIOS and config.setdefault("scenario", SCENARIOS[name]) != SCENARIOS[name]:
            raise ValueError(f"MicrogridTask.{name} runs scenario {SCENARIOS[name]!r} but the config gives "
                             f"scenario={config['scenario']!r}; use MicrogridTask.MICROGRID for another scenario")
        super().__init__(name=name, config=config)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError(f"MicrogridTask.{self.name}: the inverters' actions are continuous; expected "
                             "continuous_actions=True (an algorithm with continuous actions)")
        config = copy.deepcopy(self.config)

        def make() -> EnvBase:
            env = MicrogridTorchRLEnv(num_envs, device=device, **config)
            env.set_seed(seed)
            return env

        return make

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return env.core.max_cycles

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        """The policies' inputs: ``(group, "observation")`` only (not the trip mask, not the infos)."""
        return self._keep(env, {g: ("observation",) for g in self.group_map(env)})

    def info_spec(self, env: EnvBase) -> Composite | None:
        groups = {g: ("info",) for g in self.group_map(env) if "info" in env.full_observation_spec[g].keys()}
        return self._keep(env, groups) if groups else None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched.clone()

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def _keep(env: EnvBase, groups: dict[str, tuple[str, ...]]) -> Composite:
        """The unbatched observation spec with only the entries ``groups[group]`` of each group
        (the groups keep their agent dimension, as BenchMARL's models check)."""
        spec = env.full_observation_spec_unbatched.clone()
        for key in list(spec.keys()):
            if key not in groups:
                del spec[key]
        for group, keep in groups.items():
            for key in list(spec[group].keys()):
                if key not in keep:
                    del spec[group][key]
        return spec

    @staticmethod
    def env_name() -> str:
        return "mg_envs"


class MicrogridTask(Task):
    """The microgrid's BenchMARL tasks: one per shipped scenario of :data:`SCENARIOS`, and
    ``MICROGRID`` (the scenario and every other env keyword from the config)."""

    MICROGRID = None
    LOAD_STEP = None
    LINE_SWITCH = None
    COMM_CHANGE = None
    RANDOM_TRAIN = None
    RANDOM_TEST = None
    FAULTS_TRIP = None
    FAULTS_RANDOM_TRAIN = None

    @staticmethod
    def associated_class():
        return MicrogridTaskClass

    def get_task(self, config: dict | None = None) -> MicrogridTaskClass:
        """The task with the env keywords ``config`` (None: the env's defaults)."""
        return MicrogridTaskClass(name=self.name, config=config)

    def get_from_yaml(self, path: str | None = None) -> MicrogridTaskClass:
        """The task with the config of the YAML file ``path`` (a mapping of env keywords; its
        ``defaults`` entry, Hydra's, is ignored), or with the env's defaults when ``path`` is None."""
        if path is None:
            return self.get_task()
        import yaml

        with open(path) as f:
            config = yaml.safe_load(f) or {}
        if not isinstance(config, dict):
            raise ValueError(f"{path}: expected a mapping of env keywords ({sorted(ENV_KEYWORDS)}), "
                             f"found {type(config).__name__}")
        config.pop("defaults", None)
        return self.get_task(config)

"""mg-envs: reinforcement-learning and control testbed for voltage control of a droop-controlled
islanded microgrid (Toro et al., Koopman-based distributed MPC).

Importing the package registers ``mg_envs/Microgrid-v0`` (and the voltage-and-frequency task,
``mg_envs/MicrogridVF-v0``) with Gymnasium (``gym.make``, ``gym.make_vec``) and with PettingZoo
(``pettingzoo.make("parallel" | "aec", ...)``), and ``mg_envs/MicrogridRL-v0`` (the voltage env
with keyword defaults under which library-default RL learns, :mod:`mg_envs.envs.rl_preset`) with
Gymnasium. It does not import torch, stable-baselines3 or matplotlib.
"""

from __future__ import annotations

__version__ = "0.1.0"

ENV_ID = "mg_envs/Microgrid-v0"
#: The secondary voltage-and-frequency task (``task="voltage_frequency"``, :mod:`mg_envs.sim.vf_task`).
ENV_ID_VF = "mg_envs/MicrogridVF-v0"
RL_ENV_ID = "mg_envs/MicrogridRL-v0"


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="mg_envs.envs.gym_env:MicrogridEnv",
            vector_entry_point="mg_envs.envs.vector_env:MicrogridVectorEnv",
        )
    if ENV_ID_VF not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID_VF,
            entry_point="mg_envs.envs.gym_env:MicrogridEnv",
            vector_entry_point="mg_envs.envs.vector_env:MicrogridVectorEnv",
            kwargs={"task": "voltage_frequency"},
        )
    if RL_ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=RL_ENV_ID,
            entry_point="mg_envs.envs.rl_preset:make_env",
            vector_entry_point="mg_envs.envs.rl_preset:make_vector_env",
        )
    try:
        import pettingzoo
        from pettingzoo.env_registry.registration import aec_registry, parallel_registry
    except ImportError:  # pragma: no cover - PettingZoo < 1.27 has no registry
        return
    if ENV_ID not in parallel_registry:
        pettingzoo.register("parallel", ENV_ID, entry_point="mg_envs.envs.pettingzoo_env:parallel_env")
    if ENV_ID not in aec_registry:
        pettingzoo.register("aec", ENV_ID, entry_point="mg_envs.envs.pettingzoo_env:env")
    if ENV_ID_VF not in parallel_registry:
        pettingzoo.register("parallel", ENV_ID_VF, entry_point="mg_envs.envs.pettingzoo_env:parallel_env_vf")
    if ENV_ID_VF not in aec_registry:
        pettingzoo.register("aec", ENV_ID_VF, entry_point="mg_envs.envs.pettingzoo_env:env_vf")


_register()

from mg_envs.grids.grid import Grid  # noqa: E402
from mg_envs.grids.grid_io import load_grid  # noqa: E402
from mg_envs.grids.presets import PRESETS, Preset, get_preset  # noqa: E402
from mg_envs.scenarios.scenario import Scenario  # noqa: E402
from mg_envs.scenarios.shipped import load_scenario, scenario_path, shipped_scenarios  # noqa: E402

__all__ = [
    "ENV_ID", "ENV_ID_VF", "RL_ENV_ID", "Grid", "load_grid", "PRESETS", "Preset", "get_preset", "Scenario", "load_scenario",
    "scenario_path", "shipped_scenarios", "__version__",
]

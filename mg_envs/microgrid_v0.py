"""PettingZoo environment ``mg_envs/Microgrid-v0``: every droop-controlled inverter is an agent.

The public module of the env, thin as PettingZoo's ``pistonball_v6``: ``from mg_envs import
microgrid_v0; env = microgrid_v0.parallel_env(scenario="load_step")``. The env, its spaces,
reward, termination, arguments and version history are documented in
:mod:`mg_envs.envs.pettingzoo_env`, where the code lives.
"""

from mg_envs.envs.faces import INFO_KEYS
from mg_envs.envs.pettingzoo_env import ENV_ID, CheckedAecWrapper, env, parallel_env, raw_env

__all__ = ["ENV_ID", "INFO_KEYS", "CheckedAecWrapper", "env", "parallel_env", "raw_env"]

"""``mg_envs/MicrogridRL-v0``: the same env, with keyword defaults under which library-default RL learns.

Description:
    The droop microgrid of ``mg_envs/Microgrid-v0`` (same physics, scenarios, observation and
    infos), with three keywords changed from that env's defaults (:data:`RL_DEFAULTS`):

    * ``u_max_frac = 0.01``: the action a in [-1, 1] commands u = 0.01 V_ref a (about 1.7 V on
      the paper's grid instead of 17 V). The paper preset needs about 0.5 V of secondary input;
      at 17 V per action unit a default Gaussian policy (sigma = 1) explores with inputs some
      30 times larger than the whole correction, and its mean must be right to within 0.03
      action units before it does better than doing nothing.
    * ``reward_weights.r = 0.2`` on (u_k - u_{k-1})^2 instead of 5: with R = 5 an exploring
      policy learns to park its inputs at a bound, where clipping makes u constant and the
      penalty vanishes.
    * ``reward_weights.cost_scale_v2 = 28.8`` instead of 2.88: the cost is divided by ten, so
      that returns of the first, exploring episodes are tens rather than hundreds and PPO's
      value function (whose output moves by about the learning rate per update) can follow them.

    docs/agents.md ("Defaults that learn") shows the measurements behind each choice. The
    evaluation metrics (:mod:`mg_envs.evaluation.metrics`) are computed from the physical
    signals with the default weights whatever the env's reward, so runs of either id compare
    like for like.

Arguments:
    Every keyword of ``mg_envs/Microgrid-v0``. A keyword given replaces its default here, except
    ``reward_weights`` given as a dict, which is merged into :data:`RL_DEFAULTS`' weights key by
    key (``reward_weights={"q": 2.0}`` keeps ``r`` and ``cost_scale_v2``).

Version history:
    v0: first release.
"""

from __future__ import annotations

from mg_envs.envs.faces import check_keywords
from mg_envs.envs.gym_env import MicrogridEnv
from mg_envs.envs.vector_env import MicrogridVectorEnv

RL_ENV_ID = "mg_envs/MicrogridRL-v0"
#: the keywords of ``mg_envs/MicrogridRL-v0`` that differ from ``mg_envs/Microgrid-v0``'s defaults
RL_DEFAULTS = {"u_max_frac": 0.01, "reward_weights": {"r": 0.2, "cost_scale_v2": 28.8}}


def rl_kwargs(**kwargs) -> dict:
    """The keywords of an env with :data:`RL_DEFAULTS` under ``kwargs``, for any face.

    ``microgrid_v0.parallel_env(**rl_kwargs(scenario="random"))`` is the PettingZoo env of
    ``gym.make("mg_envs/MicrogridRL-v0", scenario="random")``; a dict of ``reward_weights`` is
    merged key by key, anything else given replaces the default.
    """
    check_keywords({k: v for k, v in kwargs.items() if k != "render_mode"}, RL_ENV_ID)
    out = {**RL_DEFAULTS, **kwargs}
    weights = kwargs.get("reward_weights")
    if isinstance(weights, dict):
        out["reward_weights"] = {**RL_DEFAULTS["reward_weights"], **weights}
    return out


def make_env(**kwargs) -> MicrogridEnv:
    """The entry point of ``gym.make("mg_envs/MicrogridRL-v0", ...)``."""
    return MicrogridEnv(**rl_kwargs(**kwargs))


def make_vector_env(num_envs: int = 1, **kwargs) -> MicrogridVectorEnv:
    """The vector entry point of ``gym.make_vec("mg_envs/MicrogridRL-v0", num_envs=N, ...)``."""
    return MicrogridVectorEnv(num_envs, **rl_kwargs(**kwargs))

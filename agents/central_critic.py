"""A centralised critic for shared PPO: the critic sees the env's global state, the actor does not.

Used with :class:`agents.shared_vec_env.SharedPolicyVecEnv` built with ``global_state=True``,
whose observation of inverter i in row r is ``[obs_i (OBS_DIM) | id_i (N) | state_r (OBS_DIM N)]``. The
actor reads the leading ``actor_dim = 9 + N`` entries (its own observation and id, exactly what
the plain shared policy reads), the critic reads ``[id_i | state_r]``: the whole grid, plus
which inverter's return it estimates (the rewards are per inverter). Training is centralised,
execution stays distributed: at run time only the actor is used, on each inverter's own
observation.

The module names follow stable-baselines3's :class:`~stable_baselines3.common.torch_layers.MlpExtractor`
(``policy_net``, ``value_net``), so the actor's weights of a centralised-critic checkpoint have
the same names and shapes as those of a plain shared-PPO checkpoint.
"""

from __future__ import annotations

import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from mg_envs.sim.observation import OBS_DIM


def _mlp(in_dim: int, sizes: list[int], activation_fn: type[nn.Module]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for size in sizes:
        layers += [nn.Linear(in_dim, size), activation_fn()]
        in_dim = size
    return nn.Sequential(*layers), in_dim


class SplitMlpExtractor(nn.Module):
    """Actor MLP on ``features[:, :actor_dim]``, critic MLP on ``features[:, OBS_DIM:]``.

    Args:
        feature_dim: size of the whole observation (``OBS_DIM + N + OBS_DIM N`` with ids).
        actor_dim: size of the actor's part (``9 + N`` with ids, ``9`` without).
        net_arch: hidden sizes, a list (both nets) or ``{"pi": [...], "vf": [...]}``.
        activation_fn: the activation between layers.
    """

    def __init__(self, feature_dim: int, actor_dim: int, net_arch, activation_fn: type[nn.Module]):
        super().__init__()
        if feature_dim <= OBS_DIM:
            raise ValueError(f"feature_dim={feature_dim!r}: a centralised critic needs the global state appended "
                             f"(more than the {OBS_DIM} own-observation entries); build the VecEnv with global_state=True")
        if not OBS_DIM <= actor_dim < feature_dim:
            raise ValueError(f"actor_dim={actor_dim!r}: expected {OBS_DIM}..{feature_dim - 1} (the own observation, "
                             f"optionally with the id, of the {feature_dim}-entry observation)")
        pi = net_arch.get("pi", []) if isinstance(net_arch, dict) else net_arch
        vf = net_arch.get("vf", []) if isinstance(net_arch, dict) else net_arch
        self.actor_dim = int(actor_dim)
        self.policy_net, self.latent_dim_pi = _mlp(self.actor_dim, list(pi), activation_fn)
        self.value_net, self.latent_dim_vf = _mlp(feature_dim - OBS_DIM, list(vf), activation_fn)

    def forward(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: th.Tensor) -> th.Tensor:
        return self.policy_net(features[..., :self.actor_dim])

    def forward_critic(self, features: th.Tensor) -> th.Tensor:
        return self.value_net(features[..., OBS_DIM:])


class CentralCriticPolicy(ActorCriticPolicy):
    """SB3's actor-critic policy with :class:`SplitMlpExtractor` (``policy_kwargs={"actor_dim": 9 + N}``)."""

    def __init__(self, *args, actor_dim: int, **kwargs):
        self.actor_dim = int(actor_dim)
        super().__init__(*args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = SplitMlpExtractor(self.features_dim, self.actor_dim, self.net_arch,
                                               self.activation_fn).to(self.device)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["actor_dim"] = self.actor_dim
        return data

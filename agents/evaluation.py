"""Episode returns of a shared actor on fixed episodes of the batched simulator, for learning curves.

Training runs and benchmarks compare policies by the return they reach on the evaluation split
(``random_test``): the same episodes every time, grid r of the evaluation env running the
episode seeded ``seeds[r]`` (the episode ``mg-eval run ... --scenario random_test --seed s``
runs). :func:`episode_returns` runs one episode per grid, all grids in one batched loop, and
returns each episode's return per inverter (the mean over inverters of the summed rewards, in
the env's reward weights: the training reward in a training run). A grid whose episode ends
early (a failure) contributes the rewards up to its end.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["episode_returns", "policy_actor", "EvalSpec"]


def episode_returns(act: Callable[[np.ndarray], np.ndarray], env, seeds) -> dict[str, np.ndarray]:
    """Run ``act`` (observations (num_envs, dim) float32 -> actions (num_envs,) or (num_envs, 1)
    in [-1, 1]) for one episode per grid of ``env`` (a :class:`~agents.shared_vec_env.SharedPolicyVecEnv`
    with one grid per seed). Returns ``{"returns": (n_grids,), "failed": (n_grids,) bool}``."""
    g, n = env.n_grids, env.n_inv
    obs = env.reset_seeded(seeds)
    active = np.ones(g, dtype=bool)
    failed = np.zeros(g, dtype=bool)
    total = np.zeros(g)
    while active.any():
        obs, rew, term, trunc, _ = env.step_arrays(np.asarray(act(obs), dtype=np.float32).reshape(-1))
        total += np.where(active, rew.reshape(g, n).astype(np.float64).mean(axis=1), 0.0)
        failed |= active & term
        active &= ~(term | trunc)
    return {"returns": total, "failed": failed}


def policy_actor(policy) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic actions of an SB3 ``ActorCriticPolicy`` (its Gaussian's mean, clipped to
    [-1, 1], as ``predict(deterministic=True)``), for observations of the VecEnv's layout."""
    import torch

    from agents.fast_tanh import sequential_forward
    from agents.lean_ppo import extractor_inputs

    pi_in, _ = extractor_inputs(policy)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))[:, pi_in]
            mu = sequential_forward(policy.action_net, sequential_forward(policy.mlp_extractor.policy_net, x))
        return mu.numpy().reshape(-1).clip(-1.0, 1.0)

    return act


class EvalSpec:
    """A reusable evaluation: ``n_episodes`` fixed episodes of ``scenario`` (seeds ``seed0 ..``).

    ``spec(policy)`` returns :func:`episode_returns` of :func:`policy_actor` of ``policy`` (or of
    any callable actor). ``env_keywords`` are the training env's (preset, reward weights, ...);
    ``global_state`` gives the observations the policy was built for.
    """

    def __init__(self, scenario: str = "random_test", n_episodes: int = 32, seed0: int = 0,
                 global_state: bool = False, **env_keywords):
        from agents.shared_vec_env import SharedPolicyVecEnv

        if n_episodes < 1:
            raise ValueError(f"n_episodes={n_episodes!r}: expected an integer >= 1")
        self.scenario, self.seeds = scenario, list(range(seed0, seed0 + n_episodes))
        self.env = SharedPolicyVecEnv(n_episodes, global_state=global_state, scenario=scenario, **env_keywords)

    def __call__(self, policy_or_actor) -> dict[str, np.ndarray]:
        act = policy_or_actor if not hasattr(policy_or_actor, "mlp_extractor") else policy_actor(policy_or_actor)
        return episode_returns(act, self.env, self.seeds)

"""RL agents for mg-envs: a parameter-sharing stable-baselines3 VecEnv, training and loading.

Needs the ``rl`` extra (``pip install torch==2.13.0 'mg-envs[rl]'``); importing this package
does not import torch — :func:`load_policy` and the training script do.
"""

from __future__ import annotations


def load_policy(path):
    """A :class:`mg_envs.policy.Policy` from a stable-baselines3 checkpoint saved by ``agents.train``."""
    from agents.sb3_policy import load_policy as _load

    return _load(path)


__all__ = ["load_policy"]

"""RL agents for mg-envs: a parameter-sharing stable-baselines3 VecEnv, training and loading.

Training needs the ``rl`` extra (``pip install torch==2.13.0 'mg-envs[rl]'``); importing this
package does not import torch. Inference does not need it either: every checkpoint that
``agents.train`` writes, the shipped ones included, has its actor's weights in a ``.npz`` file
beside the ``.zip`` (:mod:`agents.export_actors`), and :func:`load_policy` runs that file in
numpy when torch or stable-baselines3 is not installed.
"""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path


def rl_extra_installed() -> bool:
    """Whether torch and stable-baselines3 can be imported (checked without importing them)."""
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "stable_baselines3"))


def actor_file(checkpoint: "str | Path") -> Path:
    """The actor file (``.npz``) that belongs beside ``checkpoint`` (``.zip``)."""
    return Path(checkpoint).with_suffix(".npz")


def file_sha256(path: "str | Path") -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_policy(path, inference: str = "auto"):
    """A :class:`mg_envs.policy.Policy` from a checkpoint saved by ``agents.train``, named by its file.

    ``path`` is the ``.zip`` (or its ``.npz`` actor file). ``inference``: ``"auto"`` (default:
    the actor's forward pass in numpy when supported), ``"numpy"`` or ``"sb3"`` (SB3's own
    ``predict``); see :class:`agents.sb3_policy.SB3Policy`. Without torch or stable-baselines3
    the ``.npz`` beside the ``.zip`` is run (:class:`agents.actor_policy.ActorPolicy`, the same
    weights and arithmetic as the numpy path with them), after checking that it was written from
    this very ``.zip``. The policy's name is the file's stem (``my_ppo.zip`` -> ``my_ppo``).
    """
    from agents.checkpoint_check import CheckpointError, load_checked, read_metadata
    from agents.sb3_policy import INFERENCE
    from agents.sb3_policy import load_policy as _load
    from mg_envs.errors import did_you_mean

    if not isinstance(inference, str) or inference not in INFERENCE:
        raise ValueError(f"inference={inference!r}{did_you_mean(str(inference), INFERENCE)}; expected one of {INFERENCE}")
    path = Path(path)
    if path.suffix == ".npz":
        if inference == "sb3":
            raise ValueError(f"inference='sb3' needs the checkpoint's .zip, not its actor file {path}")
        from agents.actor_policy import load_actor_policy

        return load_actor_policy(path)
    if inference != "sb3" and not rl_extra_installed():
        read_metadata(path)  # a missing or corrupt .zip is named first
        npz = actor_file(path)
        if not npz.is_file():
            raise ImportError(f"loading RL checkpoint {path} needs the rl extra (pip install torch==2.13.0 "
                              f"'mg-envs[rl]'), or its actor file {npz.name} beside it (python -m agents.export_actors "
                              f"{path} writes it, with the rl extra)")
        from agents.actor_policy import load_actor_policy
        from agents.numpy_actor import NumpyActor

        _, meta = NumpyActor.load(npz)
        if meta.get("source_sha256") != file_sha256(path):
            raise CheckpointError(f"actor file {npz} was not written from {path} (its checksum differs: the "
                                  f"checkpoint changed after the export); rerun python -m agents.export_actors {path} "
                                  "(needs the rl extra)")
        return load_actor_policy(npz, name=path.stem)
    # a corrupt file or a policy of the wrong shape is a CheckpointError naming it (not SB3's own error)
    return load_checked(path, inference, _load)


__all__ = ["load_policy", "actor_file", "rl_extra_installed"]

"""Wrap a trained stable-baselines3 model as a :class:`mg_envs.policy.Policy`.

The shared network acts for every inverter from that inverter's own observation (plus its
one-hot id when the model was trained with one), so the trained agent is as distributed as
Koopman-DMPC and is evaluated through the same rollout and metrics.

Inference: by default (``inference="auto"``) the actor runs as numpy
(:class:`agents.numpy_actor.NumpyActor`, weights extracted once at load, the one-hot ids folded
into per-inverter first-layer biases at ``reset``), which equals SB3's deterministic
``predict`` to float32 precision without its per-call overhead; ``inference="sb3"`` calls
``model.predict(obs, deterministic=True)``. One batched call serves the whole fleet, so the
policy reports the fleet's time (``last_act_time_s``), never a per-inverter one.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from agents.actor_policy import ActorPolicy, checkpoint_fields
from agents.numpy_actor import NumpyActor, UnsupportedActor
from mg_envs.errors import did_you_mean
from mg_envs.sim.observation import BASE_OBS_FIELDS

ALGOS = ("ppo", "sac", "td3")
INFERENCE = ("auto", "numpy", "sb3")


class SB3Policy(ActorPolicy):
    """A policy backed by an SB3 model (deterministic actions).

    Args:
        model: the SB3 model (``PPO``, ``SAC``, ``TD3``).
        name: the policy's name in tables.
        agent_id: the model was trained with a one-hot inverter id after each observation.
        inference: ``"auto"`` (numpy when the actor is supported, else SB3's ``predict``),
            ``"numpy"`` (numpy, an error if the actor is not supported) or ``"sb3"``.
        obs_fields: the observation fields the model was trained on (default: the nine base fields).

    Attributes:
        inference: the path in use, ``"numpy"`` or ``"sb3"`` (``unsupported_reason`` says why
            ``"auto"`` fell back to ``"sb3"``).
        last_act_time_s: wall time of the last ``act`` for the whole fleet (s): one batched
            forward pass serves every inverter, so there is no per-inverter time.
    """

    def __init__(self, model, name: str, agent_id: bool, inference: str = "auto", obs_fields=BASE_OBS_FIELDS):
        if inference not in INFERENCE:
            raise ValueError(f"inference={inference!r}{did_you_mean(str(inference), INFERENCE)}; "
                             f"expected one of {INFERENCE}")
        actor: NumpyActor | None = None
        reason = None
        if inference != "sb3":
            try:
                actor = NumpyActor.from_sb3(model)
            except UnsupportedActor as exc:
                if inference == "numpy":
                    raise UnsupportedActor(f"{name}: no numpy inference for this model: {exc}; "
                                           "use inference='sb3'") from None
                reason = str(exc)
        super().__init__(actor, name, agent_id, obs_fields)
        self.model = model
        self.unsupported_reason = reason
        self.inference = "sb3" if self.actor is None else "numpy"

    def _input_size(self) -> int:
        return int(np.prod(self.model.observation_space.shape))

    def _predict(self, obs: np.ndarray) -> np.ndarray:
        return self.model.predict(obs, deterministic=True)[0]


def load_policy(path, inference: str = "auto") -> SB3Policy:
    """Load a checkpoint written by ``python -m agents.train`` (a zip with an ``mg_envs.json`` entry).

    ``inference`` selects the forward pass (see :class:`SB3Policy`): numpy by default. The
    policy is named by the file's stem.
    """
    if inference not in INFERENCE:
        raise ValueError(f"inference={inference!r}{did_you_mean(str(inference), INFERENCE)}; "
                         f"expected one of {INFERENCE}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read("mg_envs.json")) if "mg_envs.json" in zf.namelist() else None
    except zipfile.BadZipFile:
        raise ValueError(f"checkpoint {path} is not a stable-baselines3 zip file") from None
    if meta is None:
        raise ValueError(f"checkpoint {path} has no mg_envs.json entry; save checkpoints with python -m agents.train")
    algo = meta.get("algo")
    if algo not in ALGOS:
        raise ValueError(f"checkpoint {path}: algo {algo!r} is not one of {ALGOS}")
    try:
        import stable_baselines3 as sb3
    except ImportError as exc:
        raise ImportError("loading RL checkpoints needs the rl extra: pip install torch==2.13.0 'mg-envs[rl]'") from exc
    cls = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]
    model = cls.load(str(path), device="cpu")
    # named by its file, never by the name it was trained under (a copy of a shipped checkpoint
    # must not take the shipped name)
    return SB3Policy(model, path.stem, bool(meta.get("agent_id", True)), inference,
                     checkpoint_fields(meta, f"checkpoint {path}"))

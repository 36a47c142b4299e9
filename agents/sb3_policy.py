"""Wrap a trained stable-baselines3 model as a :class:`mg_envs.policy.Policy`.

The shared network acts for every inverter from that inverter's own observation (plus its
one-hot id when the model was trained with one), so the trained agent is as distributed as
Koopman-DMPC and is evaluated through the same rollout and metrics.
"""

from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path

import numpy as np

from mg_envs.observation import OBS_DIM
from mg_envs.policy import PolicyContext

ALGOS = ("ppo", "sac", "td3")


class SB3Policy:
    """A policy backed by an SB3 model (deterministic actions)."""

    def __init__(self, model, name: str, agent_id: bool):
        self.model = model
        self.name = name
        self.agent_id = agent_id

    def reset(self, context: PolicyContext) -> None:
        self.agents = context.agents
        n = len(self.agents)
        expected = OBS_DIM + (n if self.agent_id else 0)
        got = int(np.prod(self.model.observation_space.shape))
        if got != expected:
            raise ValueError(f"{self.name}: the checkpoint expects observations of size {got} but this env "
                             f"gives {expected} ({n} inverters{', with agent ids' if self.agent_id else ''})")
        self._eye = np.eye(n, dtype=np.float32)

    def act(self, observations):
        t0 = time.perf_counter()
        obs = np.stack([observations[a] for a in self.agents]).astype(np.float32)
        if self.agent_id:
            obs = np.concatenate([obs, self._eye], axis=1)
        actions, _ = self.model.predict(obs, deterministic=True)
        actions = np.asarray(actions, dtype=np.float32).reshape(len(self.agents), 1)
        # one batched forward pass serves every inverter: each is charged the whole pass
        self.last_cycle_time_s = np.full(len(self.agents), time.perf_counter() - t0)
        return {a: actions[i] for i, a in enumerate(self.agents)}


def load_policy(path) -> SB3Policy:
    """Load a checkpoint written by ``python -m agents.train`` (a zip with an ``mg_envs.json`` entry)."""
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
    return SB3Policy(model, meta.get("name", f"{algo}-shared"), bool(meta.get("agent_id", True)))

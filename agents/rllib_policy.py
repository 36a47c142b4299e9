"""Wrap an RLlib checkpoint of ``python -m agents.rllib_train`` as a :class:`mg_envs.policy.Policy`.

Only the trained RLModules are restored (``RLModule.from_checkpoint`` on the learner's module
folders), so inference needs torch and ray installed but no Ray cluster or ``ray.init``. Actions
are the deterministic forward pass (the mean of the Gaussian, clipped to [-1, 1]). The modules
see the observation fields recorded in the checkpoint's ``mg_envs.json`` (``obs_fields``; the nine
base fields when absent), selected by name.
"""

from __future__ import annotations

import json
import logging
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from agents.actor_policy import checkpoint_fields
from mg_envs.policy import PolicyContext
from mg_envs.sim.observation import BASE_OBS_FIELDS, field_indices

#: the folders inside an RLlib algorithm checkpoint that hold the trained RLModules
MODULE_DIR = ("learner_group", "learner", "rl_module")
META_FILE = "mg_envs.json"
CHECKPOINT_FORMAT = "rllib"
RLLIB_EXTRA_HINT = "pip install torch==2.13.0 'mg-envs[rllib]'"


class RLlibPolicy:
    """A policy backed by RLlib PPO modules: one shared by every inverter, or one per inverter.

    Args:
        modules: RLModule id -> torch RLModule (``forward_inference`` on {"obs": (B, len(obs_fields))}).
        agent_modules: agent name -> RLModule id, for the agents the checkpoint was trained on.
        name: the label in results tables.
        obs_fields: the observation fields the modules were trained on (default: the nine base fields).
    """

    def __init__(self, modules: dict, agent_modules: dict[str, str], name: str, obs_fields=BASE_OBS_FIELDS):
        self.modules = modules
        self.obs_fields = tuple(obs_fields)
        self._cols = field_indices(self.obs_fields)
        self.agent_modules = dict(agent_modules)
        self.name = name
        self.shared = len(set(self.agent_modules.values())) == 1
        self._dist = {m: mod.get_inference_action_dist_cls() for m, mod in modules.items()}

    def reset(self, context: PolicyContext) -> None:
        self.agents = tuple(context.agents)
        if not self.shared and set(self.agents) != set(self.agent_modules):
            raise ValueError(f"{self.name}: the checkpoint has one network per inverter for "
                             f"{sorted(self.agent_modules)} but this env's agents are {list(self.agents)}")
        for m, mod in self.modules.items():
            got = int(np.prod(mod.observation_space.shape))
            if got != len(self.obs_fields):
                raise ValueError(f"{self.name}: module {m!r} expects observations of size {got}, the checkpoint "
                                 f"records {len(self.obs_fields)} fields {list(self.obs_fields)}")
        only = next(iter(self.modules))
        self._groups = ({only: list(range(len(self.agents)))} if self.shared else
                        {self.agent_modules[a]: [i] for i, a in enumerate(self.agents)})

    def _forward(self, module_id: str, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.modules[module_id].forward_inference({"obs": torch.from_numpy(obs)})
            dist = self._dist[module_id].from_logits(out["action_dist_inputs"]).to_deterministic()
            return dist.sample().numpy()

    def act(self, observations):
        """observations: agent -> (OBS_DIM,) float32; returns agent -> (1,) float32 in [-1, 1]."""
        t0 = time.perf_counter()
        obs = np.stack([observations[a] for a in self.agents]).astype(np.float32)[:, self._cols]
        actions = np.empty((len(self.agents), 1), dtype=np.float32)
        for module_id, rows in self._groups.items():
            actions[rows] = self._forward(module_id, obs[rows]).reshape(len(rows), 1)
        np.clip(actions, -1.0, 1.0, out=actions)
        # the shared module serves every inverter in one pass: each is charged the whole pass
        self.last_cycle_time_s = np.full(len(self.agents), time.perf_counter() - t0)
        return {a: actions[i] for i, a in enumerate(self.agents)}


@contextmanager
def _quiet(logger_name: str):
    logger = logging.getLogger(logger_name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def read_meta(path) -> dict:
    """The ``mg_envs.json`` of an RLlib checkpoint folder; ValueError when ``path`` is not one."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"checkpoint {path} is not an RLlib checkpoint folder")
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise ValueError(f"checkpoint folder {path} has no {META_FILE}; save RLlib checkpoints with "
                         "python -m agents.rllib_train")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint folder {path}: {META_FILE} has format {meta.get('format')!r}, "
                         f"expected {CHECKPOINT_FORMAT!r}")
    modules = meta.get("modules")
    if not isinstance(modules, dict) or not modules:
        raise ValueError(f"checkpoint folder {path}: {META_FILE} has no agent -> module map ('modules')")
    return meta


def load_policy(path) -> RLlibPolicy:
    """Load a checkpoint folder written by ``python -m agents.rllib_train``."""
    path = Path(path)
    meta = read_meta(path)
    try:
        import torch  # noqa: F401
        from ray.rllib.core.rl_module.rl_module import RLModule
    except ImportError as exc:
        raise ImportError(f"loading RLlib checkpoints needs the rllib extra: {RLLIB_EXTRA_HINT}") from exc
    root = path.joinpath(*MODULE_DIR)
    modules = {}
    for module_id in sorted(set(meta["modules"].values())):
        folder = root / module_id
        if not folder.is_dir():
            raise ValueError(f"checkpoint folder {path}: module {module_id!r} is missing ({folder} does not exist)")
        with _quiet("ray._common.deprecation"):  # RLlib warns about its own internal use of RLModuleConfig
            module = RLModule.from_checkpoint(str(folder.resolve()))
        module.eval()
        modules[module_id] = module
    return RLlibPolicy(modules, meta["modules"], str(meta.get("name", "rllib-ppo")),
                       checkpoint_fields(meta, f"checkpoint folder {path}"))


#: tells mg-eval that this loader takes checkpoint folders (RLlib checkpoints are folders)
load_policy.loads_folders = True

"""Wrap an RLlib checkpoint folder as a :class:`mg_envs.policy.Policy`.

Only the trained RLModules are restored (``RLModule.from_checkpoint`` on the learner's module
folders), so inference needs torch and ray installed but no Ray cluster or ``ray.init``. Actions
are the deterministic forward pass (the mean of the Gaussian, clipped to [-1, 1]). The modules
see the observation fields recorded in the checkpoint's ``mg_envs.json`` (``obs_fields``; the nine
base fields when absent), selected by name.

A checkpoint of ``python -m agents.rllib_train`` carries ``mg_envs.json`` (its agent -> module
map, name and observation fields). A plain one, saved by a user's own script with ``algo.save()``
(new API stack), has only RLlib's files; its modules are then matched to the env's agents at
``reset``, from the env the caller builds (``mg-eval run <folder> --grid ... --preset ...
--scenario ...``), and see every observation field of this version of the env (``OBS_DIM``):

* one module observing one inverter (``OBS_DIM`` values): shared by every inverter;
* several such modules: one per inverter, each named after its agent (``inverter_1``, ...);
* one module observing the joint observation of the Gymnasium face (``OBS_DIM`` N values, N
  actions): it drives all N inverters at once, from their observations concatenated in agent order.

Anything else is an error that names the modules found, the agents of the env and how to write
the missing ``mg_envs.json``.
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
from mg_envs.sim.observation import BASE_OBS_FIELDS, OBS_DIM, OBS_FIELDS, field_indices

#: the folders inside an RLlib algorithm checkpoint that hold the trained RLModules
MODULE_DIR = ("learner_group", "learner", "rl_module")
META_FILE = "mg_envs.json"
CHECKPOINT_FORMAT = "rllib"
RLLIB_EXTRA_HINT = "pip install torch==2.13.0 'mg-envs[rllib]'"


def _size(space) -> int:
    return int(np.prod(space.shape)) if getattr(space, "shape", None) is not None else -1


class RLlibPolicy:
    """A policy backed by RLlib PPO modules: one shared by every inverter, one per inverter, or
    one joint module over all of them.

    Args:
        modules: RLModule id -> torch RLModule (``forward_inference`` on {"obs": (B, len(obs_fields))}).
        agent_modules: agent name -> RLModule id, for the agents the checkpoint was trained on;
            None for a plain checkpoint, whose modules are matched to the agents at ``reset``
            (the rules of the module docstring).
        name: the label in results tables.
        obs_fields: the observation fields the modules were trained on (default: the nine base
            fields; every field of the env for a plain checkpoint).
        source: where the modules came from (named in errors).
    """

    def __init__(self, modules: dict, agent_modules: dict[str, str] | None, name: str, obs_fields=BASE_OBS_FIELDS,
                 source: str = ""):
        self.modules = modules
        self.obs_fields = tuple(obs_fields)
        self._cols = field_indices(self.obs_fields)
        self.agent_modules = None if agent_modules is None else dict(agent_modules)
        self.name = name
        self.source = source or name
        self.shared = agent_modules is not None and len(set(self.agent_modules.values())) == 1
        #: True while one module drives every inverter from the joint observation
        self.joint = False
        self._dist = {m: mod.get_inference_action_dist_cls() for m, mod in modules.items()}

    def reset(self, context: PolicyContext) -> None:
        self.agents = tuple(context.agents)
        if self.agent_modules is None:
            self._match_plain()
            return
        if not self.shared and set(self.agents) != set(self.agent_modules):
            raise ValueError(f"{self.name}: the checkpoint has one network per inverter for "
                             f"{sorted(self.agent_modules)} but this env's agents are {list(self.agents)}")
        for m, mod in self.modules.items():
            got = _size(mod.observation_space)
            if got != len(self.obs_fields):
                raise ValueError(f"{self.name}: module {m!r} expects observations of size {got}, the checkpoint "
                                 f"records {len(self.obs_fields)} fields {list(self.obs_fields)}")
        only = next(iter(self.modules))
        self._groups = ({only: list(range(len(self.agents)))} if self.shared else
                        {self.agent_modules[a]: [i] for i, a in enumerate(self.agents)})

    def _match_plain(self) -> None:
        """Match a plain checkpoint's modules to this env's agents (see the module docstring)."""
        n = len(self.agents)
        sizes = {m: (_size(mod.observation_space), _size(mod.action_space)) for m, mod in self.modules.items()}
        found = ", ".join(f"{m!r} (observation {o}, action {a})" for m, (o, a) in sorted(sizes.items()))
        where = (f"{self.name}: the RLlib checkpoint {self.source} has no {META_FILE} and the modules {found}; "
                 f"this env has {n} inverters ({', '.join(self.agents)}), each observing {OBS_DIM} values")
        self.joint = False
        if len(self.modules) == 1:
            (only, (obs, act)), = sizes.items()
            if (obs, act) == (OBS_DIM, 1):
                self._groups = {only: list(range(n))}
                return
            if obs == OBS_DIM * n and act == n:
                self.joint = True
                self._groups = {only: list(range(n))}
                return
            raise ValueError(f"{where}. One module must observe one inverter ({OBS_DIM} values, 1 action) or "
                             f"all of them ({OBS_DIM * n} values, {n} actions): evaluate it on the grid it was "
                             "trained on (mg-eval --grid)")
        wrong = sorted(m for m, s in sizes.items() if s != (OBS_DIM, 1))
        missing = [a for a in self.agents if a not in self.modules]
        if wrong or missing:
            why = (f"module(s) {wrong} do not observe one inverter ({OBS_DIM} values, 1 action)" if wrong else
                   f"no module is named after {missing}")
            raise ValueError(f"{where}; {why}. Several modules are matched to the inverters by name; for any other "
                             f"mapping write {META_FILE} beside the checkpoint: "
                             '{"format": "rllib", "modules": {"inverter_1": "<module id>", ...}}')
        self._groups = {a: [i] for i, a in enumerate(self.agents)}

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
        if self.joint:
            (module_id,) = self._groups
            actions[:, 0] = self._forward(module_id, obs.reshape(1, -1)).reshape(-1)
        for module_id, rows in ([] if self.joint else self._groups.items()):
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


def plain_module_ids(path) -> list[str]:
    """The RLModule ids of a checkpoint folder without ``mg_envs.json`` (the folders RLlib's
    ``algo.save()`` writes under ``learner_group/learner/rl_module``); ValueError when there are none."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"checkpoint {path} is not an RLlib checkpoint folder")
    root = path.joinpath(*MODULE_DIR)
    ids = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if not ids:
        raise ValueError(f"checkpoint folder {path} has neither {META_FILE} (written by python -m agents.rllib_train) "
                         f"nor RLlib's module folders {'/'.join(MODULE_DIR)}/<module id> (what algo.save() writes "
                         "on RLlib's new API stack)")
    return ids


def load_policy(path) -> RLlibPolicy:
    """Load an RLlib checkpoint folder: one of ``python -m agents.rllib_train`` or a plain one
    saved by ``algo.save()`` (its modules matched to the env's agents at ``reset``)."""
    path = Path(path)
    meta = read_meta(path) if (path / META_FILE).is_file() else None
    ids = sorted(set(meta["modules"].values())) if meta is not None else plain_module_ids(path)
    try:
        import torch  # noqa: F401
        from ray.rllib.core.rl_module.rl_module import RLModule
    except ImportError as exc:
        raise ImportError(f"loading RLlib checkpoints needs the rllib extra: {RLLIB_EXTRA_HINT}") from exc
    root = path.joinpath(*MODULE_DIR)
    modules = {}
    for module_id in ids:
        folder = root / module_id
        if not folder.is_dir():
            raise ValueError(f"checkpoint folder {path}: module {module_id!r} is missing ({folder} does not exist)")
        with _quiet("ray._common.deprecation"):  # RLlib warns about its own internal use of RLModuleConfig
            module = RLModule.from_checkpoint(str(folder.resolve()))
        module.eval()
        modules[module_id] = module
    if meta is None:
        return RLlibPolicy(modules, None, path.resolve().name, OBS_FIELDS, source=str(path))
    return RLlibPolicy(modules, meta["modules"], str(meta.get("name", "rllib-ppo")),
                       checkpoint_fields(meta, f"checkpoint folder {path}"), source=str(path))


#: tells mg-eval that this loader takes checkpoint folders (RLlib checkpoints are folders)
load_policy.loads_folders = True

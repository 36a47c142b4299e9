"""A natively batched TorchRL environment over the batched simulator: N microgrids, one group of agents.

``MicrogridTorchRLEnv(num_envs=N, **env_keywords)`` is a :class:`torchrl.envs.EnvBase` with
``batch_size=[N]`` over :class:`mg_envs.sim.core.MicrogridCore` (``n_envs=N``). A step is one simulator
call for every row; observations, rewards and flags are the simulator's batch-first arrays,
wrapped as tensors without a Python loop over rows or agents.

Layout (TorchRL's multi-agent convention, one group, ``"agents"`` by default; n inverters,
``OBS_DIM`` observation fields, :data:`mg_envs.sim.observation.OBS_FIELDS`)::

    ("agents", "action")        (N, n, 1) float32 in [-1, 1]    u_i = u_max,i * a_i
    ("agents", "observation")   (N, n, OBS_DIM) float32         the PettingZoo env's per-agent observation
    ("agents", "mask")          (N, n)    bool                  the observation's alive field: False while tripped
    ("agents", "info", key)     (N, n)    float32               v (V), p (W), q (var), omega (rad/s), u (V); info=True only
    ("agents", "reward")        (N, n, 1) float32               the PettingZoo env's per-agent reward
    ("agents", "done" | "terminated" | "truncated")  (N, n, 1) bool   the row's flags, for every agent
    "done" | "terminated" | "truncated"              (N, 1)    bool   the row's flags
    "state"                     (N, n * OBS_DIM) float32        every agent's observation, concatenated

The agents are the grid's inverters (``env.group_map``: ``{"agents": ["inverter_1", ...]}``) and
stay in the group for the whole episode. A tripped inverter (fault scenarios) keeps its slot: its
action is ignored by the simulator, its reward is 0, its observation is all zeros with
``degree = -1`` and ``alive = 0``, and its ``mask`` is False until it reconnects: the names,
flags and zeros of the PettingZoo env's default (``agent_names="fixed"``). An agent is done only when its row
is: truncation when the scenario's time is up (``max_cycles``), termination on a failure (a
voltage outside the failure band, a diverged state); a row's failure reason is in
``env.core.failure[row]``.

Resets are partial: ``_reset`` resets the rows where the root ``"_reset"`` (or any agent's
``("agents", "_reset")``) is True, as TorchRL's collectors and ``rollout`` ask after a row ends,
and every row when no mask is given. Stepping a row that has ended and was not reset raises
:class:`gymnasium.error.ResetNeeded`.

Seeding: ``env.set_seed(s)`` seeds row r with ``s + r`` (the convention of
:class:`mg_envs.envs.vector_env.MicrogridVectorEnv`), so after ``set_seed(s)`` and ``reset()`` row r runs
exactly the episode of ``microgrid_v0.parallel_env(**env_keywords).reset(seed=s + r)``; later
episodes of a row draw from that row's generator. The device is the CPU.

This module is the only one of ``agents`` that reaches the simulator for TorchRL
(:mod:`agents.benchmarl_task` builds on it).
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium.error import ResetNeeded
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

try:  # the name since torchrl 0.11 (BenchMARL accepts torchrl 0.10, which has only the older one)
    from torchrl.collectors import Collector as SyncCollector
except ImportError:  # pragma: no cover - torchrl 0.10
    from torchrl.collectors import SyncDataCollector as SyncCollector

from mg_envs.envs.faces import CORE_KEYWORDS, alive_rows, check_keywords
from mg_envs.sim.actions import check_seed
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ActionError
from mg_envs.sim.observation import OBS_CLIP, OBS_DIM

__all__ = ["MicrogridTorchRLEnv", "SyncCollector", "make_collector", "INFO_KEYS", "ENV_KEYWORDS", "check_env_keywords"]

#: The env keywords the TorchRL env (and the BenchMARL tasks) accept: those of the PettingZoo env.
ENV_KEYWORDS = CORE_KEYWORDS

#: The physical signals of ``("agents", "info")`` (``info=True``): the simulator's arrays, SI units.
INFO_KEYS = ("v", "p", "q", "omega", "u")
FLAG_KEYS = ("done", "terminated", "truncated")


def make_collector(env, policy, **kwargs):
    """TorchRL's single-process collector of ``env`` and ``policy`` (``kwargs``: frames_per_batch,
    total_frames, ...). torchrl 0.15 warns that any env without an ``is_init`` entry misses
    transforms a policy needs (recurrent ones); these policies are not recurrent, so the collector
    is told to add none where it has that switch."""
    import inspect

    if "auto_register_policy_transforms" in inspect.signature(SyncCollector.__init__).parameters:
        kwargs.setdefault("auto_register_policy_transforms", False)
    return SyncCollector(env, policy, **kwargs)


def check_env_keywords(kwargs: dict, where: str) -> None:
    """Refuse a key of ``kwargs`` that is not in :data:`ENV_KEYWORDS`, with a "did you mean"."""
    check_keywords(kwargs, where)


class MicrogridTorchRLEnv(EnvBase):
    """``num_envs`` microgrids stepped together, every inverter an agent of one TorchRL group.

    Args:
        num_envs: microgrid rows simulated together (the env's ``batch_size``).
        group: the name of the group of agents (TorchRL's default ``"agents"``).
        info: add ``(group, "info")`` with the physical signals :data:`INFO_KEYS` per agent.
        device: ``"cpu"`` (the simulator runs on the CPU; move data with a transform if needed).
        **env_keywords: the env keywords of ``microgrid_v0.parallel_env`` (scenario, preset,
            physics, grid, max_cycles, max_episode_steps, reward_weights, u_max_frac,
            max_substep_s, backend, network); unknown keywords are an error.
    """

    def __init__(self, num_envs: int = 1, *, group: str = "agents", info: bool = False, device="cpu",
                 **env_keywords):
        check_env_keywords(env_keywords, "MicrogridTorchRLEnv")
        if torch.device(device).type != "cpu":
            raise ValueError(f"device={device!r}: the simulator runs on the CPU; expected 'cpu' (move the data "
                             "with a DeviceCastTransform or the collector's device arguments)")
        if not isinstance(group, str) or not group or group.startswith("_") or group in (*FLAG_KEYS, "state"):
            raise ValueError(f"group={group!r}: expected a non-empty name that is not a root key "
                             f"({', '.join(map(repr, (*FLAG_KEYS, 'state')))}) and does not start with '_'")
        core = MicrogridCore(num_envs, **env_keywords)
        super().__init__(device="cpu", batch_size=torch.Size([core.n_envs]))
        self.core = core
        self.group = group
        self.info = bool(info)
        self.n_agents = core.n_inv
        self._make_specs()

    @property
    def group_map(self) -> dict[str, list[str]]:
        """``{group: [inverter names]}``, TorchRL's map of groups to agents."""
        return {self.group: list(self.core.agents)}

    @property
    def agent_names(self) -> list[str]:
        return list(self.core.agents)

    def _make_specs(self) -> None:
        nb, n, g = self.core.n_envs, self.n_agents, self.group
        flag = lambda *shape: Categorical(n=2, shape=torch.Size(shape), dtype=torch.bool)  # noqa: E731
        agents_obs = {
            "observation": Bounded(low=-OBS_CLIP, high=OBS_CLIP, shape=(nb, n, OBS_DIM), dtype=torch.float32),
            "mask": flag(nb, n),
        }
        if self.info:
            agents_obs["info"] = Composite({k: Unbounded(shape=(nb, n), dtype=torch.float32) for k in INFO_KEYS},
                                           shape=(nb, n))
        self.observation_spec = Composite({
            g: Composite(agents_obs, shape=(nb, n)),
            "state": Bounded(low=-OBS_CLIP, high=OBS_CLIP, shape=(nb, n * OBS_DIM), dtype=torch.float32),
        }, shape=(nb,))
        self.action_spec = Composite({
            g: Composite({"action": Bounded(low=-1.0, high=1.0, shape=(nb, n, 1), dtype=torch.float32)},
                         shape=(nb, n)),
        }, shape=(nb,))
        self.reward_spec = Composite({
            g: Composite({"reward": Unbounded(shape=(nb, n, 1), dtype=torch.float32)}, shape=(nb, n)),
        }, shape=(nb,))
        self.done_spec = Composite({
            "done": flag(nb, 1), "terminated": flag(nb, 1), "truncated": flag(nb, 1),
            g: Composite({"done": flag(nb, n, 1), "terminated": flag(nb, n, 1), "truncated": flag(nb, n, 1)},
                         shape=(nb, n)),
        }, shape=(nb,))

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        """Row r's generator from ``seed + r`` (fresh entropy for every row when ``seed`` is None)."""
        seed = check_seed(seed, "MicrogridTorchRLEnv.set_seed(seed)")
        for r in range(self.core.n_envs):
            self.core.seed_row(r, None if seed is None else seed + r)

    # ------------------------------------------------------------------ reset / step
    def _rows_to_reset(self, tensordict: TensorDictBase | None) -> np.ndarray:
        nb = self.core.n_envs
        if tensordict is None:
            return np.arange(nb)
        root = tensordict.get("_reset", None)
        nested = tensordict.get((self.group, "_reset"), None)
        if root is None and nested is None:
            return np.arange(nb)
        mask = torch.zeros(nb, dtype=torch.bool)
        if root is not None:
            mask |= root.reshape(nb, -1).any(-1)
        if nested is not None:
            mask |= nested.reshape(nb, -1).any(-1)
        return np.flatnonzero(mask.numpy())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        rows = self._rows_to_reset(tensordict)
        if rows.size:
            self.core.reset_rows(rows)
        nb, n = self.core.n_envs, self.n_agents
        # one array per flag: TorchRL may write into one of them in place
        no = [np.zeros((nb, 1), dtype=bool) for _ in range(3)]
        no_agents = [np.zeros((nb, n, 1), dtype=bool) for _ in range(3)]
        return self._output(None, no, no_agents)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        core = self.core
        nb, n = core.n_envs, self.n_agents
        action = tensordict.get((self.group, "action"))
        if action.shape != (nb, n, 1):
            raise ActionError(f"({self.group!r}, 'action') has shape {tuple(action.shape)}; expected {(nb, n, 1)} "
                              f"({nb} rows x {n} agents x 1)")
        steps = tensordict.get("_step", None)
        if steps is not None and not bool(steps.all()):
            raise ValueError("MicrogridTorchRLEnv: partial steps (a '_step' mask with False rows) are not supported; "
                             "every row steps together (reset the rows that should start over instead)")
        if core.needs_reset.any():
            rows = np.flatnonzero(core.needs_reset).tolist()
            raise ResetNeeded(f"MicrogridTorchRLEnv: rows {rows} have ended (or never started); reset them "
                              "(reset() or a '_reset' mask) before step()")
        rew, term, trunc, _, _ = core.step(action.detach().reshape(nb, n).cpu().numpy())
        flags = (term | trunc, term, trunc)  # done, terminated, truncated
        return self._output(rew, [f[:, None] for f in flags], [np.repeat(f[:, None, None], n, axis=1) for f in flags])

    def _output(self, rew, flags, agent_flags) -> TensorDict:
        """The tensordict of a reset (``rew`` None) or of a step from numpy arrays: ``flags`` are the
        rows' (done, terminated, truncated), (N, 1) each, ``agent_flags`` the agents' (N, n, 1)."""
        core = self.core
        nb, n = core.n_envs, self.n_agents
        obs = torch.from_numpy(core.observations())
        mask = alive_rows(core)  # the infos' alive of the PettingZoo env, the observation's alive field
        flag = torch.from_numpy
        agents = {
            "observation": obs,
            "mask": flag(mask),
            **{k: flag(f) for k, f in zip(FLAG_KEYS, agent_flags)},
        }
        if rew is not None:
            agents["reward"] = torch.from_numpy(rew.astype(np.float32)).reshape(nb, n, 1)
        if self.info:
            agents["info"] = TensorDict({k: torch.from_numpy(getattr(core, k).astype(np.float32)) for k in INFO_KEYS},
                                        batch_size=(nb, n))
        return TensorDict({
            self.group: TensorDict(agents, batch_size=(nb, n)),
            "state": obs.reshape(nb, n * OBS_DIM),
            **{k: flag(f) for k, f in zip(FLAG_KEYS, flags)},
        }, batch_size=(nb,))

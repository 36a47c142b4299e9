"""A parameter-sharing stable-baselines3 ``VecEnv`` over the batched simulator.

Every (microgrid row, inverter) pair is one SB3 environment, so one policy network is shared by
all inverters and trained on all of their experience. The VecEnv is a thin view of the arrays
of :class:`mg_envs.sim.core.MicrogridCore` (batch-first, ``(n_grids, n_inverters, ...)``):
observations, rewards and done flags are reshaped to ``(n_grids * n_inverters, ...)`` without a
Python loop over agents; only the rows whose episode ended are visited, to fill SB3's per-env
info dicts.

Observation of sub-environment ``k = r * N + i`` (row r, inverter i), float32::

    [ obs_i (OBS_DIM) | one-hot id of i (N, when agent_id) | state of row r (OBS_DIM N, when global_state) ]

``obs_i`` is inverter i's PettingZoo observation and the state is the PettingZoo env's
``state()`` (every inverter's observation, concatenated); the state block is for a centralised
critic (:mod:`agents.central_critic`), an actor reads only the leading ``actor_dim`` entries.

Truncation is not termination: when the scenario's time is up every sub-environment of the row
reports ``done`` with ``infos[k]["TimeLimit.truncated"] = True`` and the last observation in
``infos[k]["terminal_observation"]``, so SB3 bootstraps the value there; a failure (a voltage
outside the failure band, a diverged state) is a true termination (``TimeLimit.truncated``
False, the reason in ``infos[k]["failure"]``). Rows reset on their own as soon as they end.
``seed(s)`` then ``reset()`` seeds row r with ``s + r * N`` (SB3's ``seed + env index`` for the
row's first sub-environment); later resets draw from the row's own generator.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from mg_envs.envs.faces import check_keywords
from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ActionError
from mg_envs.sim.observation import OBS_CLIP, OBS_DIM


def observation_layout(n_inv: int, agent_id: bool, global_state: bool) -> dict[str, int]:
    """Sizes of the observation blocks: ``own``, ``id``, ``state``, ``actor_dim`` and ``dim``."""
    ids = n_inv if agent_id else 0
    state = n_inv * OBS_DIM if global_state else 0
    return {"own": OBS_DIM, "id": ids, "state": state, "actor_dim": OBS_DIM + ids, "dim": OBS_DIM + ids + state}


class SharedPolicyVecEnv(VecEnv):
    """``n_grids`` microgrids x N inverters as ``n_grids * N`` SB3 environments.

    Args:
        n_grids: microgrid rows simulated together.
        agent_id: append a one-hot inverter id to each observation.
        global_state: append the row's global state (for a centralised critic).
        **kwargs: the env keywords (scenario, preset, physics, grid, max_cycles, reward_weights, ...).
    """

    def __init__(self, n_grids: int = 1, agent_id: bool = True, global_state: bool = False, **kwargs):
        check_keywords(kwargs, "SharedPolicyVecEnv")
        self.core = MicrogridCore(n_grids, **kwargs)
        self.n_grids = self.core.n_envs
        self.render_mode = None
        n = self.n_inv = self.core.n_inv
        self.agent_id = bool(agent_id)
        self.global_state = bool(global_state)
        self.layout = observation_layout(n, self.agent_id, self.global_state)
        obs_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (self.layout["dim"],), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        super().__init__(self.n_grids * n, obs_space, act_space)
        self._ids = np.eye(n, dtype=np.float32) if self.agent_id else np.zeros((n, 0), np.float32)
        self._actions = np.zeros((self.n_grids, n))
        self._episode_return = np.zeros(self.num_envs)
        self._episode_len = np.zeros(self.num_envs, dtype=np.int64)
        self.last_failures: list[str | None] = [None] * self.n_grids

    def _obs(self) -> np.ndarray:
        """(num_envs, dim) float32, a fresh array (SB3 keeps the previous one)."""
        own = self.core.observations()
        g, n = self.n_grids, self.n_inv
        out = np.empty((g, n, self.layout["dim"]), dtype=np.float32)
        out[..., :OBS_DIM] = own
        out[..., OBS_DIM:self.layout["actor_dim"]] = self._ids
        if self.global_state:
            out[..., self.layout["actor_dim"]:] = own.reshape(g, 1, n * OBS_DIM)
        return out.reshape(self.num_envs, -1)

    def reset(self) -> np.ndarray:
        seeds = [None] * self.n_grids
        if self._seeds:
            seeds = [self._seeds[r * self.n_inv] for r in range(self.n_grids)]
        self.core.reset_rows(np.arange(self.n_grids), seeds)
        self._reset_seeds()
        self._episode_return[:] = 0.0
        self._episode_len[:] = 0
        return self._obs()

    def reset_seeded(self, seeds) -> np.ndarray:
        """Reset every grid, grid r from ``seeds[r]`` (one integer per grid: the episode that
        ``microgrid_v0.parallel_env(...).reset(seed=seeds[r])`` runs); returns the observations.
        For evaluation on fixed episodes (:func:`agents.evaluation.episode_returns`)."""
        seeds = [int(s) for s in seeds]
        if len(seeds) != self.n_grids:
            raise ValueError(f"expected {self.n_grids} seeds (one per grid) but found {len(seeds)}")
        self.core.reset_rows(np.arange(self.n_grids), seeds)
        self._episode_return[:] = 0.0
        self._episode_len[:] = 0
        return self._obs()

    def step_async(self, actions) -> None:
        a = np.asarray(actions, dtype=np.float64)
        if a.size != self.num_envs:
            raise ActionError(f"expected {self.num_envs} actions (shape ({self.num_envs}, 1): {self.n_grids} grids x "
                              f"{self.n_inv} inverters) but found shape {a.shape}")
        self._actions = a.reshape(self.n_grids, self.n_inv)

    def step_arrays(self, actions: np.ndarray):
        """One step of every grid on plain arrays, without SB3's per-env info dicts.

        ``actions``: (n_grids, N) or (num_envs, 1) normalised actions (float32 or float64).
        Returns ``(obs, rewards, terminated, truncated, terminal_obs)``: ``obs`` (num_envs, dim)
        float32, the new episode's first observation for rows that ended (they are reset here);
        ``rewards`` (num_envs,) float32; ``terminated`` and ``truncated`` (n_grids,) bool per row
        (a failure terminates, the scenario's end truncates; never both); ``terminal_obs``
        (n_ended, N, dim) float32, the last observation of each ended row in ``np.flatnonzero(
        terminated | truncated)`` order; :attr:`last_failures` holds each row's failure reason
        of this step (None where it did not fail). :meth:`step_wait` is this plus the info dicts; the lean
        PPO loop (:mod:`agents.lean_ppo`) and the imitation loop call it directly.
        """
        a = np.asarray(actions, dtype=np.float64)
        if a.size != self.num_envs:
            raise ActionError(f"expected {self.num_envs} actions (shape ({self.num_envs}, 1): {self.n_grids} grids x "
                              f"{self.n_inv} inverters) but found shape {a.shape}")
        rew, term, trunc, _, _ = self.core.step(a.reshape(self.n_grids, self.n_inv))
        obs = self._obs()
        rewards = rew.reshape(-1).astype(np.float32)
        trunc = trunc & ~term
        rows = np.flatnonzero(term | trunc)
        terminal = obs.reshape(self.n_grids, self.n_inv, -1)[rows]
        self.last_failures = list(self.core.failure)  # the reasons, before the reset clears them
        if rows.size:
            self.core.reset_rows(rows)
            obs = self._obs()
        return obs, rewards, term, trunc, terminal

    def step_wait(self):
        obs, rewards, term, trunc, terminal = self.step_arrays(self._actions)
        done_rows = term | trunc
        dones = np.repeat(done_rows, self.n_inv)
        self._episode_return += rewards
        self._episode_len += 1
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        rows = np.flatnonzero(done_rows)
        if rows.size:
            n = self.n_inv
            envs = (rows[:, None] * n + np.arange(n)).reshape(-1)
            truncated = np.repeat(trunc[rows], n).tolist()
            returns = self._episode_return[envs].tolist()
            lengths = self._episode_len[envs].tolist()
            failures = [self.last_failures[r] for r in rows.tolist() for _ in range(n)]
            terminal = terminal.reshape(-1, terminal.shape[-1])
            for j, k in enumerate(envs.tolist()):
                info = infos[k]
                info["terminal_observation"] = terminal[j]
                info["TimeLimit.truncated"] = truncated[j]
                info["episode"] = {"r": returns[j], "l": lengths[j]}
                if failures[j] is not None:
                    info["failure"] = failures[j]
            self._episode_return[envs] = 0.0
            self._episode_len[envs] = 0
        return obs, rewards, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self, method_name)(*args, **kwargs)] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices

"""A parameter-sharing stable-baselines3 ``VecEnv`` over the batched simulator.

Every (microgrid row, inverter) pair is one SB3 environment, so one policy network is shared by
all inverters and trained on all of their experience. Each sub-environment sees exactly the
inverter's PettingZoo observation (optionally followed by a one-hot agent id) and sends its
(1,) action. Written here instead of SuperSuit, which breaks SB3 seeding and reports truncation
as termination: here a truncated episode sets ``infos[k]["TimeLimit.truncated"] = True`` and
stores ``terminal_observation``, so SB3 bootstraps from it.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from mg_envs._faces import check_keywords
from mg_envs.core import MicrogridCore
from mg_envs.observation import OBS_CLIP, OBS_DIM


class SharedPolicyVecEnv(VecEnv):
    """``n_grids`` microgrids x N inverters as ``n_grids * N`` SB3 environments.

    Args:
        n_grids: microgrid rows simulated together.
        agent_id: append a one-hot inverter id to each observation.
        **kwargs: the env keywords (scenario, preset, physics, grid, max_cycles, ...).
    """

    def __init__(self, n_grids: int = 1, agent_id: bool = True, **kwargs):
        check_keywords(kwargs, "SharedPolicyVecEnv")
        self.core = MicrogridCore(n_grids, **kwargs)
        self.n_grids = n_grids
        self.render_mode = None
        self.n_inv = self.core.n_inv
        self.agent_id = agent_id
        dim = OBS_DIM + (self.n_inv if agent_id else 0)
        obs_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (dim,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        super().__init__(n_grids * self.n_inv, obs_space, act_space)
        self._eye = np.eye(self.n_inv, dtype=np.float32)
        self._actions = np.zeros((n_grids, self.n_inv))
        self._episode_return = np.zeros(self.num_envs)
        self._episode_len = np.zeros(self.num_envs, dtype=int)

    def _obs(self) -> np.ndarray:
        obs = self.core.observations()
        if self.agent_id:
            ids = np.broadcast_to(self._eye, (self.n_grids, self.n_inv, self.n_inv))
            obs = np.concatenate([obs, ids], axis=-1)
        return obs.reshape(self.num_envs, -1).astype(np.float32)

    def reset(self):
        seeds = getattr(self, "_seeds", None) or [None] * self.num_envs
        for r in range(self.n_grids):
            seed = seeds[r * self.n_inv] if len(seeds) > r * self.n_inv else None
            self.core.reset_row(r, seed)
        self._reset_seeds()
        self._episode_return[:] = 0
        self._episode_len[:] = 0
        return self._obs()

    def step_async(self, actions) -> None:
        a = np.asarray(actions, dtype=np.float64).reshape(self.n_grids, self.n_inv)
        self._actions = a

    def step_wait(self):
        rew, term, trunc, _, _ = self.core.step(self._actions)
        obs = self._obs()
        rewards = rew.reshape(-1).astype(np.float32)
        done_rows = term | trunc
        dones = np.repeat(done_rows, self.n_inv)
        self._episode_return += rewards
        self._episode_len += 1
        infos = [{} for _ in range(self.num_envs)]
        for r in np.flatnonzero(done_rows):
            for i in range(self.n_inv):
                k = r * self.n_inv + i
                infos[k]["terminal_observation"] = obs[k].copy()
                infos[k]["TimeLimit.truncated"] = bool(trunc[r] and not term[r])
                infos[k]["episode"] = {"r": float(self._episode_return[k]), "l": int(self._episode_len[k])}
                if self.core.failure[r]:
                    infos[k]["failure"] = self.core.failure[r]
                self._episode_return[k] = 0
                self._episode_len[k] = 0
            self.core.reset_row(int(r))
        if done_rows.any():
            obs = self._obs()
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

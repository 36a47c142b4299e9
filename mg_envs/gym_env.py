"""Gymnasium environment ``mg_envs/Microgrid-v0``: centralized control with the joint action.

Description:
    The same droop microgrid as :mod:`mg_envs.microgrid_v0`, seen by one controller.

Action space:
    ``Box(-1, 1, (N,), float32)``: one normalised secondary input per inverter (u = u_max * a).

Observation space:
    ``Box(-100, 100, (9 N,), float32)``: the agents' observations concatenated in agent order.

Reward:
    The sum over inverters of the per-agent reward of :mod:`mg_envs.microgrid_v0`.

Termination and truncation, arguments:
    As in :mod:`mg_envs.microgrid_v0`. ``info`` holds arrays over inverters: ``v`` (V),
    ``p`` (W), ``q`` (var), ``omega`` (rad/s), ``u`` (V), plus ``t`` (s), ``events``,
    ``clipped``, ``clip_count``, ``failure`` and ``dropped_buses``.

Version history:
    v0: first release.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from mg_envs._faces import check_keywords, check_render_mode, row_info
from mg_envs.core import MicrogridCore
from mg_envs.errors import ActionError
from mg_envs.observation import OBS_CLIP, OBS_DIM
from mg_envs.render import ansi_table, rgb_plot


class MicrogridEnv(gym.Env):
    """Gymnasium single-agent face (see the module docstring)."""

    metadata = {"render_modes": ["human", "ansi", "rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs):
        check_keywords(kwargs, "mg_envs/Microgrid-v0 (gymnasium)")
        check_render_mode(render_mode)
        self.render_mode = render_mode
        self.core = MicrogridCore(1, **kwargs)
        n = self.core.n_inv
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (n * OBS_DIM,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (n,), np.float32)
        self.agents = self.core.agents
        self.obs_spec = self.core.obs_spec
        self._history: list[tuple[float, np.ndarray]] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        labels = self.core.reset_row(0, seed)
        self._history = [(0.0, self.core.v[0].copy())]
        info = row_info(self.core, 0, labels, np.zeros(self.core.n_inv, bool))
        if self.render_mode == "human":
            self.render()
        return self.core.observations()[0].reshape(-1), info

    def step(self, action):
        if self.core.needs_reset[0]:
            raise ResetNeeded("mg_envs/Microgrid-v0: call reset() before step() (the episode has ended or not started)")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.core.n_inv,):
            raise ActionError(f"expected an action of shape ({self.core.n_inv},) (one per inverter) but found {a.shape}")
        rew, term, trunc, events, clipped = self.core.step(a[None, :])
        info = row_info(self.core, 0, events.get(0, ()), clipped[0])
        if self.render_mode is not None:
            self._history.append((self.core.time_s(0), self.core.v[0].copy()))
        if self.render_mode == "human":
            self.render()
        return (self.core.observations()[0].reshape(-1), float(rew[0].sum()), bool(term[0]),
                bool(trunc[0]), info)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='ansi', 'human' or 'rgb_array'")
            return None
        if self.core.compiled[0] is None:
            raise ResetNeeded("call reset() before render()")
        if self.render_mode == "rgb_array":
            return rgb_plot(self.core, self._history)
        text = ansi_table(self.core)
        if self.render_mode == "human":
            print(text, end="")
            return None
        return text

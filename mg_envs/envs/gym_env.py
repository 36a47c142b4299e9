"""Gymnasium environment ``mg_envs/Microgrid-v0``: centralized control with the joint action.

Description:
    The same droop microgrid as :mod:`mg_envs.microgrid_v0`, seen by one controller.

Action space:
    ``Box(-1, 1, (N,), float32)``: one normalised secondary input per inverter (u = u_max * a).
    ``mg_envs/MicrogridVF-v0`` (``task="voltage_frequency"``): ``Box(-1, 1, (2 N,), float32)``,
    (a_V, a_omega) of inverter 1, then of inverter 2, ...; observation ``(14 N,)``; ``u_omega``
    (rad/s) in the infos.

Observation space:
    ``Box(-100, 100, (11 N,), float32)``: the agents' observations concatenated in agent order
    (``observation_fields`` names the fields of each; entries ``ALIVE::OBS_DIM`` are the alive mask).

Reward:
    The sum over inverters of the per-agent reward of :mod:`mg_envs.microgrid_v0`.

Termination and truncation, arguments:
    As in :mod:`mg_envs.microgrid_v0`. ``gym.make(..., max_episode_steps=n)`` sets the env's
    own episode length to n as well (Gymnasium's ``TimeLimit`` and the env agree), so episodes
    have n steps also beyond the scenario's duration.

Infos:
    ``v`` (V), ``p`` (W), ``q`` (var), ``omega`` (rad/s), ``u`` (V), ``clipped`` (bool),
    ``clip_count`` (int), ``alive`` (bool, False while tripped) and ``loading`` (|S| / S_n) as (N,) arrays over inverters; ``t`` (s), ``event_fired``, ``failed``
    (bool) and ``n_dropped_buses`` (int) scalars, on every reset and step. The text lives in
    ``last_events()``, ``failure_reason()`` and ``dropped_buses()`` (in ``gym.make_vec``'s
    sync/async modes: ``envs.call("failure_reason")``).

Version history:
    v0: first release.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from mg_envs.envs.faces import RENDER_MODES, check_keywords, check_render_mode, joint_names, obs_dim, row_info
from mg_envs.sim.actions import check_seed, joint_actions
from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.fault_channel import fault_status
from mg_envs.sim.observation import OBS_CLIP, OBS_DIM, OBS_FIELDS
from mg_envs.envs.render import render_face


def time_limit_of_make(depth: int = 8) -> int | None:
    """The ``max_episode_steps`` of the ``gymnasium.make`` call that is creating an env, or None.

    ``gym.make`` (and ``gym.make_vec``'s sync and async modes, which call it once per env)
    keeps ``max_episode_steps`` for its ``TimeLimit`` wrapper and never passes it to the env,
    so the env would still end at its own ``max_cycles``. The call's value is read from its
    frame (at most ``depth`` frames up) so that the env's episodes have the same length.
    """
    from gymnasium.envs import registration

    code = registration.make.__code__
    frame = sys._getframe(1)
    for _ in range(depth):
        if frame is None:
            return None
        if frame.f_code is code:
            n = frame.f_locals.get("max_episode_steps")
            if n is None:
                spec = frame.f_locals.get("env_spec")
                n = getattr(spec, "max_episode_steps", None)
            return int(n) if isinstance(n, (int, np.integer)) and n >= 1 else None
        frame = frame.f_back
    return None


class MicrogridEnv(gym.Env):
    """Gymnasium single-agent face (see the module docstring)."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs):
        check_keywords(kwargs, "mg_envs/Microgrid-v0 (gymnasium)")
        check_render_mode(render_mode)
        limit = time_limit_of_make()
        if limit is not None:
            given = kwargs.get("max_cycles", kwargs.get("max_episode_steps"))
            if given is not None and given != limit:
                raise ValueError(
                    f"gym.make(max_episode_steps={limit}) and max_cycles={given!r} disagree; they are "
                    "the same setting, give one"
                )
            kwargs = {**kwargs, "max_cycles": limit}
        self.render_mode = render_mode
        self.core = MicrogridCore(1, **kwargs)
        n = self.core.n_inv
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (n * obs_dim(self.core),), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (n * (2 if self.core.vf else 1),), np.float32)
        self.agents = self.core.agents
        self._names = joint_names(self.core)
        self.obs_spec = self.core.obs_spec
        #: the names of each agent's observation fields, in order
        self.observation_fields = self.core.obs_spec.fields
        self._history: list[tuple[float, np.ndarray]] = []
        self._last_events: list[str] = []

    def reset(self, *, seed=None, options=None):
        seed = check_seed(seed)  # the faces' one rule: numpy integers too, which Gymnasium refuses
        super().reset(seed=seed)
        labels = self.core.reset_row(0, seed)
        self._history = [(0.0, self.core.v[0].copy())]
        self._last_events = list(labels)
        info = row_info(self.core, 0, labels, np.zeros(self.core.n_inv, bool))
        if self.render_mode == "human":
            self.render()
        return self.core.observations()[0].reshape(-1), info

    def step(self, action):
        if self.core.needs_reset[0]:
            raise ResetNeeded("mg_envs/Microgrid-v0: call reset() before step() (the episode has ended or not started)")
        a = joint_actions(action, self._names, (len(self._names),), check_finite=False)  # the core checks NaN/inf
        if self.core.vf:  # (a_V, a_omega) interleaved per inverter
            a = a.reshape(self.core.n_inv, 2)
        rew, term, trunc, events, clipped = self.core.step(a[None])
        self._last_events = list(events.get(0, ()))
        info = row_info(self.core, 0, self._last_events, clipped[0])
        if self.render_mode is not None:
            self._history.append((self.core.time_s(0), self.core.v[0].copy()))
        if self.render_mode == "human":
            self.render()
        return (self.core.observations()[0].reshape(-1), float(rew[0].sum()), bool(term[0]),
                bool(trunc[0]), info)

    def render(self):
        return render_face(self.core, self.render_mode, self._history)

    # the text behind the info's flags, as in the PettingZoo face
    def last_events(self) -> list[str]:
        """Labels of the events that fired at the start of the last step (after reset: at t = 0)."""
        return list(self._last_events)

    def failure_reason(self) -> str | None:
        """Why the episode terminated at the last step; None while it runs."""
        return self.core.failure[0]

    def fault_status(self) -> dict:
        """Trips, lost links, packet drop probability, delays, noise stds and ``spanning_tree``.

        Fixed shapes: a tripped inverter's action is ignored and its observation is all zeros
        but ``degree = -1``, ``alive = 0`` (:mod:`mg_envs.sim.fault_channel`)."""
        return fault_status(self.core, 0)

    def dropped_buses(self) -> list[int]:
        """1-based buses currently cut off from every inverter (dropped with their loads)."""
        return list(self.core.dropped[0])

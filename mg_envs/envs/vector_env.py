"""A natively batched Gymnasium ``VectorEnv`` over the one simulator (``gym.make_vec``).

Every row is an independent microgrid with the Gymnasium face's spaces; all rows are stepped
by one call of the RK4 kernel. Autoreset is per row in Gymnasium's ``NEXT_STEP`` mode: the step
after a row ends resets that row (its action is ignored, reward 0, not done). ``reset(seed=s)``
seeds row r with ``s + r``, so row r of the vector env follows exactly the trajectory of a single
env reset with seed ``s + r``. ``reset(options={"reset_mask": mask})`` resets only the rows where
the bool (num_envs,) ``mask`` is True, as Gymnasium's sync vector env (see :meth:`reset`).

The voltage-and-frequency task (``task="voltage_frequency"``, ``mg_envs/MicrogridVF-v0``) takes
(num_envs, 2 N) actions, (a_V, a_omega) interleaved per inverter, and adds ``u_omega`` (rad/s) to
the infos.

Infos, on every reset and step: ``v`` (V), ``p`` (W), ``q`` (var), ``omega`` (rad/s), ``u`` (V),
``clipped`` (bool), ``clip_count`` (int), ``alive`` (bool, False while tripped) as (num_envs, N)
arrays; ``t`` (s), ``event_fired``,
``failed`` (bool) and ``n_dropped_buses`` (int) as (num_envs,) arrays. The text lives in
``last_events()``, ``failure_reason()`` and ``dropped_buses()``, tuples with one entry per row.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space

from mg_envs.envs.faces import alive_rows, check_keywords, check_render_mode, joint_names, obs_dim
from mg_envs.sim.actions import check_seed, joint_actions
from mg_envs.sim.core import MicrogridCore
from mg_envs.sim.fault_channel import fault_status
from mg_envs.sim.observation import OBS_CLIP, OBS_DIM, OBS_FIELDS
from mg_envs.envs.render import ansi_table

try:
    from gymnasium.vector import AutoresetMode

    _NEXT_STEP = AutoresetMode.NEXT_STEP
except ImportError:  # pragma: no cover - gymnasium 1.0 has no AutoresetMode
    _NEXT_STEP = "NextStep"


class MicrogridVectorEnv(VectorEnv):
    """``num_envs`` microgrids stepped together (see the module docstring)."""

    metadata = {"render_modes": ["ansi"], "autoreset_mode": _NEXT_STEP, "render_fps": 10}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None, **kwargs):
        check_keywords(kwargs, "mg_envs/Microgrid-v0 (vector)")
        check_render_mode(render_mode)
        if render_mode not in (None, "ansi"):
            raise ValueError(f"the vector env renders only render_mode='ansi' (a table per row), got {render_mode!r}")
        self.render_mode = render_mode
        self.core = MicrogridCore(num_envs, **kwargs)
        n = self.core.n_inv
        self.num_envs = self.core.n_envs
        self.single_observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (n * obs_dim(self.core),), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (n * (2 if self.core.vf else 1),), np.float32)
        self._names = joint_names(self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.agents = self.core.agents
        self.obs_spec = self.core.obs_spec
        #: the names of each agent's observation fields, in order
        self.observation_fields = self.core.obs_spec.fields
        self._started = False
        self._events: dict[int, list[str]] = {}

    def _obs(self) -> np.ndarray:
        return self.core.observations().reshape(self.num_envs, -1)

    def _info(self, events: dict[int, list[str]], clipped) -> dict:
        c = self.core
        self._events = {r: list(labels) for r, labels in events.items() if labels}
        fired = np.zeros(self.num_envs, dtype=bool)
        fired[list(self._events)] = True
        info = {
            "v": c.v.copy(), "p": c.p.copy(), "q": c.q.copy(), "omega": c.omega.copy(), "u": c.u.copy(),
            "t": c.steps * c.dt, "clipped": clipped.copy(), "clip_count": c.clip_total.copy(),
            "event_fired": fired, "failed": np.array([f is not None for f in c.failure], dtype=bool),
            "n_dropped_buses": np.array([len(d) for d in c.dropped], dtype=np.int64),
            "alive": alive_rows(c).copy(),
            "loading": c.loading(),
        }
        if c.vf:
            info["u_omega"] = c.u_omega.copy()
        return info

    # the text behind the infos' flags, one entry per row
    def last_events(self) -> tuple[list[str], ...]:
        """Per row, the labels of the events that fired at the start of the last step (a row's
        reset, or the step that autoreset it: its t = 0 events)."""
        return tuple(list(self._events.get(r, ())) for r in range(self.num_envs))

    def failure_reason(self) -> tuple[str | None, ...]:
        """Per row, why it terminated at the last step (None for rows that did not)."""
        return tuple(self.core.failure)

    def fault_status(self) -> tuple[dict, ...]:
        """Per row: trips, lost links, drop probability, delays, noise stds and ``spanning_tree``
        (a tripped inverter's action is ignored, its observation all zeros but ``degree = -1``,
        ``alive = 0``)."""
        return tuple(fault_status(self.core, r) for r in range(self.num_envs))

    def dropped_buses(self) -> tuple[list[int], ...]:
        """Per row, the 1-based buses currently cut off from every inverter."""
        return tuple(list(d) for d in self.core.dropped)

    def reset(self, *, seed=None, options=None):
        """Reset every row, or with ``options={"reset_mask": mask}`` only the rows where ``mask``
        (bool, (num_envs,), at least one True) is True, as Gymnasium's sync vector env: the other
        rows keep their state and return their current observation, and the infos hold the reset
        rows only, each key with its ``_key`` mask (the other rows' entries are zero). ``seed`` is
        None, an integer (row r gets ``seed + r``) or one seed (or None) per row; a masked reset
        uses the seeds of the reset rows."""
        mask = self._reset_mask(options)
        # every seed is checked before any row is re-seeded or redrawn (all rows reset, or none)
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (list, tuple)) or (isinstance(seed, np.ndarray) and seed.ndim > 0):
            seeds = [check_seed(s, f"reset(seed=[...]) for row {r}") for r, s in enumerate(seed)]
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds (one per row) but found {len(seeds)}")
        else:
            seeds = [check_seed(seed) + r for r in range(self.num_envs)]
        rows = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        labels = self.core.reset_rows(rows, [seeds[r] for r in rows.tolist()])
        self._started = True
        if mask is None:
            return self._obs(), self._info(labels, np.zeros((self.num_envs, self.core.n_inv), bool))
        kept = {r: labels for r, labels in self._events.items() if not mask[r]}
        info = self._info(labels, np.zeros((self.num_envs, self.core.n_inv), bool))
        self._events.update(kept)
        for key in list(info):
            info[key][~mask] = 0
            info[f"_{key}"] = mask.copy()
        return self._obs(), info

    def _reset_mask(self, options) -> np.ndarray | None:
        """The ``reset_mask`` of ``options`` (None: reset every row), checked as Gymnasium checks it."""
        if options is None:
            return None
        if not isinstance(options, dict):
            raise TypeError(f"reset(options={options!r}): expected None or a dict such as "
                            "{'reset_mask': np.array([True, False, ...])}")
        if "reset_mask" not in options:
            return None
        mask = options["reset_mask"]
        where = "reset(options={'reset_mask': ...})"
        if not isinstance(mask, np.ndarray):
            raise TypeError(f"{where}: reset_mask={mask!r} is a {type(mask).__name__}; expected a numpy bool "
                            f"array of shape ({self.num_envs},)")
        if mask.shape != (self.num_envs,):
            raise ValueError(f"{where}: reset_mask has shape {mask.shape}; expected ({self.num_envs},) (one flag per row)")
        if mask.dtype != np.bool_:
            raise TypeError(f"{where}: reset_mask has dtype {mask.dtype}; expected dtype=np.bool_")
        if not mask.any():
            raise ValueError(f"{where}: reset_mask={mask.tolist()} resets no row; expected at least one True")
        if not self._started and not mask.all():
            raise ValueError(f"{where}: rows {np.flatnonzero(~mask).tolist()} have never been reset; the first "
                             "reset must reset every row (call reset() without a mask)")
        return mask.copy()

    def step(self, actions):
        if not self._started:
            raise ResetNeeded("mg_envs/Microgrid-v0 (vector): call reset() before step()")
        # real numbers of the right shape; NaN/inf is refused by the core (but ignored in autoreset rows)
        a = joint_actions(actions, self._names, (self.num_envs, len(self._names)), check_finite=False)
        autoreset = self.core.needs_reset.copy()
        if autoreset.any():
            a = np.where(autoreset[:, None], 0.0, a)  # ignored rows: keep a NaN there from raising
        if self.core.vf:  # (a_V, a_omega) interleaved per inverter
            a = a.reshape(self.num_envs, self.core.n_inv, 2)
        rew, term, trunc, events, clipped = self.core.step(a)
        reward = rew.sum(axis=1)
        rows = np.flatnonzero(autoreset)
        if rows.size:
            for r in rows.tolist():
                events.pop(r, None)
            events.update(self.core.reset_rows(rows))
            reward[rows] = 0.0
            term[rows] = trunc[rows] = False
            clipped[rows] = False
        return self._obs(), reward, term, trunc, self._info(events, clipped)

    def render(self):
        if self.render_mode is None:
            return None
        return tuple(ansi_table(self.core, r) for r in range(self.num_envs))

    def close_extras(self, **kwargs):
        pass

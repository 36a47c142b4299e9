"""The batched environment logic behind all three faces (PettingZoo, Gymnasium, vector env).

A face only converts between its library's API and these arrays: the dynamics, events,
observation, reward and termination are computed here once, for ``n_envs`` rows at a time.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from mg_envs.errors import ActionError, did_you_mean
from mg_envs.grid import Grid, load_grid
from mg_envs.network import laplacian, reduce_network
from mg_envs.observation import OBS_CLIP, OBS_DIM, OMEGA_SCALE_RAD_S, P_SCALE_W, Q_SCALE_VAR, ObservationSpec
from mg_envs.physics import PHYSICS, DroopParams, bus_powers, rk4_step
from mg_envs.presets import Preset, get_preset
from mg_envs.reward import RewardWeights, reward
from mg_envs.scenarios import Scenario, load_scenario
from mg_envs.schedule import CompiledScenario, NetworkConfig, apply_event, compile_scenario, sample_scenario

#: Default bound on the RK4 substep (s): 5 ms keeps the error against a 1 ms reference below
#: 1e-6 V on every shipped scenario and preset (docs/model.md, tests/test_physics.py).
DEFAULT_MAX_SUBSTEP_S = 0.005
_CACHE_SIZE = 512


class MicrogridCore:
    """``n_envs`` independent microgrids stepped together.

    Args:
        n_envs: number of rows.
        scenario: a shipped name, a path to a JSON file, a dict or a :class:`Scenario`.
        preset: ``"paper"``, ``"stressed"``, a dict of overrides or a :class:`Preset`.
        physics: ``"phasor"`` (Schiffer's full droop model) or ``"paper"`` (voltage only).
        grid: a shipped grid name, a JSON path, a dict or a :class:`Grid` (default: the paper's).
        max_cycles: truncate after this many control steps (default: the scenario's duration).
        reward_weights: a dict or :class:`RewardWeights`.
        u_max_frac: action scale as a fraction of V_ref (default: the preset's, 0.1).
        max_substep_s: upper bound of the RK4 substep (s).
        backend: ``"auto"``, ``"numba"`` or ``"numpy"``.
    """

    def __init__(self, n_envs: int = 1, *, scenario="load_step", preset="paper", physics="phasor",
                 grid=None, max_cycles=None, reward_weights=None, u_max_frac=None,
                 max_substep_s=DEFAULT_MAX_SUBSTEP_S, backend="auto"):
        if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
            raise ValueError(f"n_envs={n_envs!r}: expected an integer >= 1")
        if physics not in PHYSICS:
            raise ValueError(f"physics={physics!r}{did_you_mean(str(physics), PHYSICS)}; expected one of {PHYSICS}")
        if backend not in ("auto", "numba", "numpy"):
            raise ValueError(f"backend={backend!r}; expected 'auto', 'numba' or 'numpy'")
        if not (isinstance(max_substep_s, (int, float)) and math.isfinite(max_substep_s) and max_substep_s > 0):
            raise ValueError(f"max_substep_s={max_substep_s!r}: expected a positive number of seconds")
        self.n_envs = int(n_envs)
        self.grid: Grid = load_grid(grid)
        self.preset: Preset = get_preset(preset)
        if u_max_frac is not None:
            self.preset = self.preset.with_overrides(u_max_frac=float(u_max_frac))
        self.scenario: Scenario = load_scenario(scenario)
        self.physics = physics
        self.phasor = physics == "phasor"
        self.backend = backend
        self.weights = RewardWeights.from_any(reward_weights)
        n = self.n_inv = self.grid.n_inverters
        ip = self.preset.per_inverter(n)
        self.params = DroopParams(ip.p_ref_w, ip.q_ref_var, ip.m_rad_s_per_w, ip.n_v_per_var, ip.v_ref_v, ip.tau_s)
        self.v_ref = ip.v_ref_v
        self.u_max = self.preset.u_max_frac * ip.v_ref_v
        self.obs_spec = ObservationSpec(self.v_ref, self.u_max, n)
        self.dt = self.scenario.control_period_s
        self.n_sub = max(1, int(math.ceil(self.dt / max_substep_s - 1e-9)))
        self._fixed = None if self.scenario.random is not None else compile_scenario(self.scenario, self.grid, self.preset)
        if self._fixed is None:  # validate the base of a random scenario once
            compile_scenario(self.scenario, self.grid, self.preset)
        self.max_cycles = max_cycles
        self._network_cache: OrderedDict[bytes, tuple] = OrderedDict()
        shape = (self.n_envs, n)
        self.zr = np.ones(shape)
        self.zi = np.zeros(shape)
        self.omega = np.zeros(shape)
        self.v = np.tile(self.v_ref, (self.n_envs, 1))
        self.p = np.zeros(shape)
        self.q = np.zeros(shape)
        self.u = np.zeros(shape)
        self.u_prev = np.zeros(shape)
        self.g = np.zeros((self.n_envs, n, n))
        self.b = np.zeros((self.n_envs, n, n))
        self.adjacency = np.zeros((self.n_envs, n, n))
        self.lap = np.zeros((self.n_envs, n, n))
        self.degree = np.zeros(shape)
        self.steps = np.zeros(self.n_envs, dtype=np.int64)
        self.clip_total = np.zeros(shape, dtype=np.int64)
        self.compiled: list[CompiledScenario | None] = [None] * self.n_envs
        self.config: list[NetworkConfig | None] = [None] * self.n_envs
        self.dropped: list[tuple[int, ...]] = [()] * self.n_envs
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(self.n_envs)]
        self.needs_reset = np.ones(self.n_envs, dtype=bool)
        self.failure: list[str | None] = [None] * self.n_envs

    # ------------------------------------------------------------------ configuration
    @property
    def max_cycles(self) -> int:
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value) -> None:
        if value is None:
            value = self.scenario.n_steps
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1):
            raise ValueError(f"max_cycles={value!r}: expected an integer >= 1 (control steps per episode)")
        self._max_cycles = int(value)

    @property
    def agents(self) -> tuple[str, ...]:
        return self.grid.agents

    def _network(self, config: NetworkConfig):
        key = config.network_key()
        hit = self._network_cache.get(key)
        if hit is None:
            red = reduce_network(self.grid, config.line_closed, config.load_p_w, config.load_q_var, float(self.v_ref[0]))
            hit = (np.ascontiguousarray(red.y_red.real), np.ascontiguousarray(red.y_red.imag), red.dropped_buses)
            self._network_cache[key] = hit
            if len(self._network_cache) > _CACHE_SIZE:
                self._network_cache.popitem(last=False)
        else:
            self._network_cache.move_to_end(key)
        return hit

    def _set_config(self, r: int, config: NetworkConfig) -> None:
        self.config[r] = config
        g, b, dropped = self._network(config)
        self.g[r] = g
        self.b[r] = b
        self.dropped[r] = dropped
        self.adjacency[r] = config.adjacency
        self.lap[r] = laplacian(config.adjacency)
        self.degree[r] = config.adjacency.sum(axis=1)

    # ------------------------------------------------------------------ reset / step
    def seed_row(self, r: int, seed) -> None:
        self.rngs[r] = np.random.default_rng(seed)

    def reset_row(self, r: int, seed=None) -> list[str]:
        """Reset row ``r`` (re-seeding its generator when ``seed`` is given); returns t = 0 event labels."""
        if seed is not None:
            self.seed_row(r, seed)
        rng = self.rngs[r]
        if self._fixed is not None:
            compiled = self._fixed
        else:
            salt = self.scenario.random.salt
            draw = np.random.default_rng([salt, int(rng.integers(0, 2**63 - 1))])
            compiled = compile_scenario(sample_scenario(self.scenario, self.grid, draw), self.grid, self.preset)
        self.compiled[r] = compiled
        self._set_config(r, compiled.initial)
        sc = compiled.scenario
        if sc.initial_voltage == "uniform":
            lo, hi = sc.initial_voltage_frac
            self.v[r] = rng.uniform(lo, hi, self.n_inv) * self.v_ref
        else:
            self.v[r] = self.v_ref
        self.zr[r] = 1.0
        self.zi[r] = 0.0
        self.omega[r] = 0.0
        self.u[r] = 0.0
        self.u_prev[r] = 0.0
        self.steps[r] = 0
        self.clip_total[r] = 0
        self.needs_reset[r] = False
        self.failure[r] = None
        p, q = bus_powers(self.zr[r:r + 1], self.zi[r:r + 1], self.v[r:r + 1], self.g[r:r + 1], self.b[r:r + 1])
        self.p[r] = p[0]
        self.q[r] = q[0]
        return list(compiled.initial_labels)

    def check_actions(self, actions: np.ndarray) -> None:
        """Raise :class:`ActionError` for a wrong shape or a non-finite entry, naming the agent."""
        if actions.shape != (self.n_envs, self.n_inv):
            raise ActionError(
                f"expected actions of shape {(self.n_envs, self.n_inv)} (n_envs, n_inverters) but found {actions.shape}"
            )
        bad = ~np.isfinite(actions)
        if bad.any():
            r, i = map(int, np.argwhere(bad)[0])
            where = f"row {r}, " if self.n_envs > 1 else ""
            raise ActionError(
                f"action for {where}agent {self.agents[i]!r} is {actions[r, i]!r}; expected a finite number in [-1, 1]"
            )

    def step(self, actions: np.ndarray, rows=None):
        """Advance every row by one control period with normalised ``actions`` (n_envs, n_inv).

        Returns ``(reward (n_envs, n_inv), terminated (n_envs,), truncated (n_envs,), events, clipped)``
        where ``events[r]`` lists the labels of the events that fired at the start of the step and
        ``clipped`` (n_envs, n_inv) flags actions that were outside [-1, 1]. State, observation
        and info arrays are updated in place.
        """
        actions = np.asarray(actions, dtype=np.float64)
        self.check_actions(actions)
        clipped = np.abs(actions) > 1.0
        a = np.clip(actions, -1.0, 1.0)
        self.clip_total += clipped
        events: list[list[str]] = [[] for _ in range(self.n_envs)]
        for r in range(self.n_envs):
            fired = self.compiled[r].events_by_step.get(int(self.steps[r]))
            if fired:
                config = self.config[r]
                for ev in fired:
                    config = apply_event(config, ev, self.grid, self.preset)
                    events[r].append(ev.label)
                self._set_config(r, config)
        self.u_prev[:] = self.u
        self.u[:] = a * self.u_max
        self.zr, self.zi, self.omega, self.v, self.p, self.q = rk4_step(
            self.zr, self.zi, self.omega, self.v, self.u, self.g, self.b, self.params,
            self.dt, self.n_sub, self.phasor, self.backend,
        )
        self.steps += 1
        lv = np.einsum("bij,bj->bi", self.lap, self.v)
        rew = reward(self.v, self.u, self.u_prev, lv, self.v_ref, self.weights)
        terminated, failures = self.failures()
        rew = np.where(np.isfinite(rew), rew, -1e6)
        truncated = (self.steps >= self._max_cycles) & ~terminated
        self.needs_reset |= terminated | truncated
        self.failure = failures
        return rew, terminated, truncated, events, clipped

    def failures(self):
        """(terminated (n_envs,), reasons) for non-finite states or voltages outside the failure band."""
        finite = np.isfinite(self.v).all(1) & np.isfinite(self.omega).all(1) & np.isfinite(self.p).all(1)
        terminated = ~finite
        reasons: list[str | None] = [None] * self.n_envs
        for r in np.flatnonzero(~finite):
            reasons[r] = "non-finite state (the simulation diverged)"
        for r in range(self.n_envs):
            band = self.compiled[r].scenario.failure_band_frac
            if band is None or terminated[r]:
                continue
            ratio = self.v[r] / self.v_ref
            out = (ratio < band[0]) | (ratio > band[1])
            if out.any():
                i = int(np.flatnonzero(out)[0])
                terminated[r] = True
                reasons[r] = (
                    f"voltage collapse: {self.agents[i]} at {self.v[r, i]:.2f} V is outside "
                    f"{band[0]:g}-{band[1]:g} x V_ref"
                )
        return terminated, reasons

    # ------------------------------------------------------------------ observation / info
    def observations(self) -> np.ndarray:
        """(n_envs, n_inv, OBS_DIM) float32 observations (see :mod:`mg_envs.observation`)."""
        v = self.v
        vs = 0.05 * self.v_ref
        deg = self.degree
        nbr_sum = np.einsum("bij,bj->bi", self.adjacency, v)
        v_nbr = np.where(deg > 0, nbr_sum / np.maximum(deg, 1.0), v)
        lv = deg * v - nbr_sum
        nq = self.params.n_v_per_var * self.q
        qs = np.einsum("bij,bj->bi", self.lap, nq)
        obs = np.empty((self.n_envs, self.n_inv, OBS_DIM))
        obs[..., 0] = (v - self.v_ref) / vs
        obs[..., 1] = self.p / P_SCALE_W
        obs[..., 2] = self.q / Q_SCALE_VAR
        obs[..., 3] = self.omega / OMEGA_SCALE_RAD_S
        obs[..., 4] = self.u / self.u_max
        obs[..., 5] = (v_nbr - self.v_ref) / vs
        obs[..., 6] = lv / vs
        obs[..., 7] = qs / vs
        obs[..., 8] = deg / max(1, self.n_inv - 1)
        np.nan_to_num(obs, copy=False, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP)
        np.clip(obs, -OBS_CLIP, OBS_CLIP, out=obs)
        return obs.astype(np.float32)

    def time_s(self, r: int) -> float:
        return float(self.steps[r]) * self.dt

    def consensus_error(self) -> np.ndarray:
        return np.einsum("bij,bj->bi", self.lap, self.v)

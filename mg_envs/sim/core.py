"""The batched simulator behind all three faces (PettingZoo, Gymnasium, vector env): state and stepping.

A face only converts between its library's API and these arrays: the dynamics, events,
observation, reward and termination are computed here once, for ``n_envs`` rows at a time. The
core holds the state and steps it; the network in force in each row is :mod:`mg_envs.sim.networks`,
each row's episode bookkeeping (its scenario draw, reset, events, end) :mod:`mg_envs.sim.rows`, its
substep count :mod:`mg_envs.sim.row_substeps` and the rows a batched step must redo
:mod:`mg_envs.sim.uneven_rows`, the keywords' checks :mod:`mg_envs.sim.settings`, the fault models
:mod:`mg_envs.sim.fault_channel`, the voltage-and-frequency task :mod:`mg_envs.sim.vf_core`.
"""

from __future__ import annotations

import numpy as np

from mg_envs.errors import ActionError
from mg_envs.grids.grid import Grid
from mg_envs.grids.grid_io import load_grid
from mg_envs.grids.presets import Preset, get_preset
from mg_envs.scenarios.faults import has_faults, may_trip
from mg_envs.scenarios.scenario import Scenario
from mg_envs.scenarios.schedule import CompiledScenario, NetworkConfig, compile_scenario
from mg_envs.scenarios.shipped import load_scenario
from mg_envs.sim import rows as row_book
from mg_envs.sim.actions import REAL_KINDS, joint_actions
from mg_envs.sim.current_limit import rk4_step_limited
from mg_envs.sim.fault_channel import FaultRuntime
from mg_envs.sim.networks import RowNetworks
from mg_envs.sim.observation import (
    OBS_CLIP, OMEGA_SCALE_RAD_S, P_SCALE_W, Q_SCALE_VAR, ObservationSpec, observe_numpy,
)
from mg_envs.sim.post_step import post_step_numba
from mg_envs.sim.physics import HAVE_NUMBA, DroopParams, pack_params, rk4_step, rk4_step_into, rk4_step_sparse
from mg_envs.sim.reward import RewardWeights, reward
from mg_envs.sim.row_substeps import RowSubsteps
from mg_envs.sim.substep import fastest_eigenvalue, fastest_eigenvalue_sparse, refine_substep, substep_for
from mg_envs.sim import settings, uneven_rows, vf_core, vf_task
from mg_envs.validate import checked_substeps, substep_count


class MicrogridCore:
    """``n_envs`` independent microgrids stepped together.

    Args:
        n_envs: number of rows.
        scenario: a shipped name, a path to a JSON file, a dict or a :class:`Scenario`.
        preset: ``"paper"``, ``"stressed"``, a preset of the grid, a dict of overrides or a
            :class:`Preset` (default: the grid's default preset, ``"paper"`` for the paper grid).
        physics: ``"phasor"`` (Schiffer's full droop model) or ``"paper"`` (voltage only).
        grid: a shipped grid name, a JSON path, a dict or a :class:`Grid` (default: the paper's).
        max_cycles: truncate after this many control steps (default: the scenario's duration).
        max_episode_steps: the same as ``max_cycles`` (Gymnasium's name); give one of the two.
        reward_weights: a dict or :class:`RewardWeights`.
        u_max_frac: action scale as a fraction of V_ref (default: the preset's, 0.1).
        max_substep_s: upper bound of the RK4 substep (s), or ``"auto"`` (default): chosen from
            the stiffness of the grid and preset and checked by a probe run (:mod:`mg_envs.sim.substep`).
        backend: ``"auto"``, ``"numba"`` or ``"numpy"``.
        network: ``"dense"`` (the Kron-reduced n x n matrix), ``"sparse"`` (the sparse LU of the
            internal buses, O(nnz) per evaluation; needs numba) or ``"auto"`` (default): sparse
            from :data:`mg_envs.sim.networks.SPARSE_MIN_INVERTERS` inverters on when numba is available,
            dense below, built by a sparse LU on large grids (:func:`mg_envs.sim.networks.auto_network`). In sparse
            mode ``g``, ``b``, ``g_t``, ``b_t`` are None and ``nets[r]`` holds row r's network.
        current_limit: apply each inverter's grid-forming current limit, ``i_max_pu`` times its rated
            current S_n / V_ref (:mod:`mg_envs.sim.current_limit`; needs a preset with ``s_rated_va``
            and runs on the dense network; the voltage task only). Default False: the paper's model,
            bit for bit. With it on, the reward's band penalty also applies to every inverter loaded
            above its rating.
        task: ``"voltage"`` (one input per inverter, the default) or ``"voltage_frequency"`` (the
            inputs (a_V, a_omega) per inverter, :mod:`mg_envs.sim.vf_task`); None (default): the
            scenario's ``task``, else ``"voltage"``. A task other than the scenario's is an error.
        u_omega_max_rad_s: the V+f task's frequency-input scale (rad/s; default 2).
    """

    def __init__(self, n_envs: int = 1, *, scenario="load_step", preset=None, physics="phasor",
                 grid=None, max_cycles=None, max_episode_steps=None, reward_weights=None,
                 u_max_frac=None, max_substep_s="auto", backend="auto", network="auto", current_limit=False,
                 task=None, u_omega_max_rad_s=None):
        settings.check_keywords(n_envs, u_max_frac, max_substep_s, physics, backend, network, current_limit)
        self.n_envs = int(n_envs)
        self.grid: Grid = load_grid(grid)
        self.preset: Preset = get_preset(preset, self.grid)
        if u_max_frac is not None:
            self.preset = self.preset.with_overrides(u_max_frac=float(u_max_frac))
        self.scenario: Scenario = load_scenario(scenario, self.grid)
        self.physics = physics
        self.phasor = physics == "phasor"
        self.backend = backend
        self.task = vf_core.task_of(task, self.scenario)
        #: True in the voltage-and-frequency task: actions (n_envs, n_inv, 2), the frequency input u_omega
        self.vf = self.task == vf_task.VOLTAGE_FREQUENCY
        if u_omega_max_rad_s is not None and not self.vf:
            raise ValueError(f"u_omega_max_rad_s={u_omega_max_rad_s!r} is the frequency input's scale of "
                             "task='voltage_frequency'; the voltage task has no frequency input")
        if self.vf:
            # the V+f reward's weights: the keyword, else the scenario's task_weights
            self.vf_weights = vf_task.VfWeights.from_any(
                reward_weights if reward_weights is not None else self.scenario.task_weights)
            reward_weights = None
        self.weights = RewardWeights.from_any(reward_weights)
        n = self.n_inv = self.grid.n_inverters
        ip = self.preset.per_inverter(n)
        #: the inverters' ratings S_n (VA, (n_inv,)) and current limits (|S| = |E| |I| units, (n_inv,));
        #: None for an unrated preset / with the limit off
        self.s_rated = ip.s_rated_va
        self.current_limit = bool(current_limit)
        network, self.i_max = settings.network_and_limit(network, n, backend, may_trip(self.scenario), self.current_limit,
                                                         self.vf, ip, self.preset.name, self.scenario.name)
        #: the fault models (noise, delays, faulty channel, trips), None without faults
        self.faults: FaultRuntime | None = None
        self.network = network
        self.sparse = network == "sparse"
        self.params = DroopParams(ip.p_ref_w, ip.q_ref_var, ip.m_rad_s_per_w, ip.n_v_per_var, ip.v_ref_v, ip.tau_s)
        self.v_ref = ip.v_ref_v
        #: the voltage at which every load draws its rated power (the mean V_ref; one value for
        #: the whole network since loads sit at buses, not at inverters)
        self.v_nominal = float(np.mean(ip.v_ref_v))
        self.u_max = self.preset.u_max_frac * ip.v_ref_v
        if self.vf:
            self.u_omega_max = vf_task.check_u_omega_max(
                vf_task.U_OMEGA_MAX_RAD_S if u_omega_max_rad_s is None else u_omega_max_rad_s)
            self.obs_spec = vf_task.VfObservationSpec(self.v_ref, self.u_max, n, self.u_omega_max)
        else:
            self.obs_spec = ObservationSpec(self.v_ref, self.u_max, n)
        self.dt = self.scenario.control_period_s
        self._fixed = None if self.scenario.random is not None else compile_scenario(self.scenario, self.grid, self.preset)
        base = self._fixed or compile_scenario(self.scenario, self.grid, self.preset)  # validates a random base too
        #: the configuration in force in every row and the network arrays built from it
        self.networks = RowNetworks(self.grid, self.n_envs, self.sparse, self.v_nominal)
        auto = max_substep_s == "auto"
        if auto:
            if self.sparse:
                lam = fastest_eigenvalue_sparse(self.networks.build(base.initial)[0], self.params, self.phasor)
            else:
                g, b = self.networks.build(base.initial)[:2]  # (a trip at t = 0 adds the bus map)
                lam = fastest_eigenvalue(g, b, self.params, self.phasor)
            self.fastest_eigenvalue = lam
            max_substep_s = substep_for(lam, float(np.max(self.v_ref)))
        self.max_substep_s = float(max_substep_s)
        self.n_sub = substep_count(self.dt, self.max_substep_s, self.fastest_eigenvalue if auto else None)
        #: the probe's error estimate (V) of the chosen n_sub (None unless max_substep_s="auto")
        self.substep_probe_error_v: float | None = None
        self.max_cycles = settings.episode_steps(max_cycles, max_episode_steps)
        shape = (self.n_envs, n)
        # the state (zr, zi, omega, v, p, q) as views of one block, so that a step saves its start in
        # one copy (the numba kernels step in place; the numpy backend's step returns new arrays)
        self._state = np.zeros((6, *shape))
        self.zr, self.zi, self.omega, self.v, self.p, self.q = self._state
        self.zr[:] = 1.0
        self.v[:] = self.v_ref
        #: |I| of every inverter at the end of the last step with the current limit on
        self._i_mag = np.zeros(shape)
        self.u = np.zeros(shape)
        self.u_prev = np.zeros(shape)
        #: the V+f task's frequency input (rad/s) and its previous value; None in the voltage task,
        #: whose kernels then run their own specialisation (:mod:`mg_envs.sim.kernels`)
        self.u_omega = np.zeros(shape) if self.vf else None
        self.u_omega_prev = np.zeros(shape) if self.vf else None
        self._a_omega: np.ndarray | None = None
        if has_faults(self.scenario):
            self.faults = FaultRuntime(self)
        self.steps = np.zeros(self.n_envs, dtype=np.int64)
        self.clip_total = np.zeros(shape, dtype=np.int64)
        self.compiled: list[CompiledScenario | None] = [None] * self.n_envs
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(self.n_envs)]
        self.needs_reset = np.ones(self.n_envs, dtype=bool)
        self.failure: list[str | None] = [None] * self.n_envs
        # per-row failure band (fractions of V_ref; +-inf when the scenario disables the check)
        self.band_lo = np.full(self.n_envs, -np.inf)
        self.band_hi = np.full(self.n_envs, np.inf)
        # the next step index at which a row has events (a large number when none is left)
        self.next_event = np.full(self.n_envs, row_book.NO_EVENT, dtype=np.int64)
        # numba post-step kernel (observation, reward, failure in one call) unless backend="numpy"
        self._fast = HAVE_NUMBA and backend != "numpy"
        self._last_obs: np.ndarray | None = None
        self._par = pack_params(self.params)
        w = self.weights
        self._post_consts = np.array([
            P_SCALE_W, Q_SCALE_VAR, OMEGA_SCALE_RAD_S, float(max(1, n - 1)), OBS_CLIP, w.q, w.r, w.s,
            1.0 if w.input_term == "delta_u" else 0.0, w.band_frac, w.band_penalty, w.cost_scale_v2,
        ])
        if auto:
            self.n_sub, self.max_substep_s, self.substep_probe_error_v = refine_substep(self)
            checked_substeps(self.n_sub, self.dt, self.fastest_eigenvalue)
        #: RK4 substeps of each row (n_envs,): ``n_sub``, or more while the row's network is stiffer
        #: than the one n_sub was sized for (set at every network change: an event, a trip or
        #: reconnection, a configuration drawn at reset; :func:`mg_envs.sim.substep.substeps_after_change`).
        #: A row that would need more than MAX_SUBSTEPS is not stepped: its episode ends with the reason.
        self.substeps = RowSubsteps(self.n_envs, self.n_sub, self.dt, self.params, self.phasor, self.sparse,
                                    float(np.max(self.v_ref)), self.networks.lookup, base.initial,
                                    self.fastest_eigenvalue if auto else None)
        self.row_sub = self.substeps.row_sub
        # the state at the start of the step (zr, zi, omega, v, p, q), restored in a row that diverged
        self._pre = np.empty((6, self.n_envs, n))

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

    # the configuration in force, per row (held by self.networks; see RowNetworks for shapes)
    g = property(lambda self: self.networks.g, doc="(n_envs, n_inv, n_inv) conductances G (S); None when sparse")
    b = property(lambda self: self.networks.b, doc="(n_envs, n_inv, n_inv) susceptances B (S); None when sparse")
    g_t = property(lambda self: self.networks.g_t, doc="G with rows innermost, (n_inv, n_inv, n_envs)")
    b_t = property(lambda self: self.networks.b_t, doc="B with rows innermost, (n_inv, n_inv, n_envs)")
    nets = property(lambda self: self.networks.nets, doc="each row's SparseNetwork (sparse mode)")
    adjacency = property(lambda self: self.networks.adjacency, doc="(n_envs, n_inv, n_inv) communication graph")
    lap = property(lambda self: self.networks.lap, doc="(n_envs, n_inv, n_inv) its Laplacian")
    degree = property(lambda self: self.networks.degree, doc="(n_envs, n_inv) neighbours per inverter")
    config = property(lambda self: self.networks.config, doc="each row's NetworkConfig in force")
    dropped = property(lambda self: self.networks.dropped, doc="each row's buses cut off from every inverter")

    def _set_config(self, rows, config: NetworkConfig) -> None:
        """Give ``rows`` (an index or an index array) the network configuration ``config``."""
        hit = self.networks.assign(rows, config)
        if self.faults is not None:
            self.faults.set_config(rows, config, hit)
        self.substeps.adapt(rows, config, hit)

    # ------------------------------------------------------------------ reset / step
    def seed_row(self, r: int, seed) -> None:
        self.rngs[r] = np.random.default_rng(seed)

    def reset_row(self, r: int, seed=None) -> list[str]:
        """Reset row ``r`` (re-seeding its generator when ``seed`` is given); returns t = 0 event labels."""
        return self.reset_rows([r], [seed])[r]

    def reset_rows(self, rows, seeds=None) -> dict[int, list[str]]:
        """Reset several rows at once; ``seeds[k]`` (or None) re-seeds row ``rows[k]``.

        Returns the labels of the t = 0 events of every reset row. Rows that share a compiled
        scenario are configured together (one network lookup, one assignment).
        """
        return row_book.reset_rows(self, rows, seeds)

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
                f"action for {where}agent {self.agents[i]!r} is {float(actions[r, i])!r}; expected a finite number in [-1, 1]"
            )

    def step(self, actions: np.ndarray):
        """Advance every row by one control period with normalised ``actions`` (n_envs, n_inv).

        Returns ``(reward (n_envs, n_inv), terminated (n_envs,), truncated (n_envs,), events, clipped)``
        where ``events`` maps a row to the labels of the events that fired at the start of the
        step (rows without events are absent) and
        ``clipped`` (n_envs, n_inv) flags actions that were outside [-1, 1]. State, observation
        and info arrays are updated in place. In the V+f task ``actions`` is (n_envs, n_inv, 2),
        (a_V, a_omega) per inverter, and ``clipped`` flags either component.
        """
        a_omega = clipped_omega = None
        if self.vf:
            actions, a_omega, clipped_omega = vf_core.split_actions(self, actions)
        if type(actions) is not np.ndarray or actions.dtype.kind not in REAL_KINDS or actions.dtype.itemsize > 8:
            # "0.5", True, objects, longdouble beyond float64
            actions = joint_actions(actions, self.agents, (self.n_envs, self.n_inv), check_finite=False)
        actions = np.asarray(actions, dtype=np.float64)
        self.check_actions(actions)
        clipped = np.abs(actions) > 1.0
        a = np.clip(actions, -1.0, 1.0)
        if a_omega is not None:
            clipped = clipped | clipped_omega
        if self.faults is not None:  # a tripped inverter's action is ignored
            a, clipped = self.faults.ignore_tripped(a, clipped)
            if a_omega is not None:
                a_omega = np.where(self.faults.tripped, 0.0, a_omega)
        events = row_book.fire_events(self)
        if self.substeps.pending:  # the networks the events moved rows to
            self.substeps.flush()
        self.u_prev[:] = self.u
        np.multiply(a, self.u_max, out=self.u)
        if a_omega is not None:
            self.u_omega_prev[:] = self.u_omega
            np.multiply(a_omega, self.u_omega_max, out=self.u_omega)
        if self._fast:  # the six arrays are still views of self._state
            np.copyto(self._pre, self._state)
        else:
            for k, a in enumerate((self.zr, self.zi, self.omega, self.v, self.p, self.q)):
                self._pre[k] = a
        if self.current_limit:
            self._step_limited(slice(None), self.n_sub)
        elif self.sparse:
            rk4_step_sparse(self.zr, self.zi, self.omega, self.v, self.u, self.networks.groups(), self._par,
                            self.dt, self.n_sub, self.phasor, self.p, self.q, u_omega=self.u_omega)
        elif self._fast:
            rk4_step_into(self.zr, self.zi, self.omega, self.v, self.u, self.g, self.b, self._par,
                          self.dt, self.n_sub, self.phasor, self.p, self.q, self.g_t, self.b_t, u_omega=self.u_omega)
        else:
            self.zr, self.zi, self.omega, self.v, self.p, self.q = rk4_step(
                self.zr, self.zi, self.omega, self.v, self.u, self.g, self.b, self.params,
                self.dt, self.n_sub, self.phasor, self.backend, u_omega=self.u_omega,
            )
        if self.substeps.uneven:
            uneven_rows.rerun_uneven_rows(self)
        self.steps += 1
        self.clip_total += clipped  # counted only once the step has run (a refused step counts nothing)
        if self._fast:
            obs, rew, _, bad = self._post_step_numba()
            self._last_obs = obs
            terminated = bad != 0
            failures = self._reasons(bad)
        else:
            self._last_obs = None
            lv = np.einsum("bij,bj->bi", self.lap, self.v)
            rew = reward(self.v, self.u, self.u_prev, lv, self.v_ref, self.weights)
            terminated, failures = self.failures()
            rew = np.where(np.isfinite(rew), rew, -1e6)
        if self.substeps.uneven or failures.count(None) != self.n_envs:
            uneven_rows.end_failed_rows(self, terminated, failures)
        if self.vf:
            rew = vf_core.reward(self)
        if self.current_limit:  # the band penalty covers loading above the rating too
            rew = rew - self.weights.band_penalty * (self.loading() > 1.0)
        if self.faults is not None:
            rew = self.faults.after_step(rew)
        truncated = (self.steps >= self._max_cycles) & ~terminated
        self.needs_reset |= terminated | truncated
        self.failure = failures
        return rew, terminated, truncated, events, clipped

    def _step_limited(self, rows, n_sub: int) -> None:
        """RK4 of ``rows`` (a slice or an index array) with the current limit, in place."""
        out = rk4_step_limited(self.zr[rows], self.zi[rows], self.omega[rows], self.v[rows], self.u[rows],
                               self.g[rows], self.b[rows], self.params, self.i_max, self.dt, n_sub, self.phasor,
                               self._fast)
        for dst, src in zip((self.zr, self.zi, self.omega, self.v, self.p, self.q, self._i_mag), out):
            dst[rows] = src

    def loading(self) -> np.ndarray:
        """(n_envs, n_inv) loading |S| / S_n of every inverter (NaN for an unrated preset)."""
        if self.s_rated is None:
            return np.full(self.v.shape, np.nan)
        return np.hypot(self.p, self.q) / self.s_rated

    def current(self) -> np.ndarray:
        """(n_envs, n_inv) current magnitude |I| = |S| / |E| of every inverter (model units: |S| = |E| |I|);
        with the limit on, at most ``i_max`` (the terminal voltage of a limited inverter is the
        network's, not its droop voltage)."""
        if self.current_limit:
            return self._i_mag.copy()
        return np.hypot(self.p, self.q) / np.abs(self.v)

    def _post_step_numba(self):
        """(obs, reward, (L V), bad codes) from the numba kernel (:func:`mg_envs.sim.post_step.post_step_numba`)."""
        return post_step_numba(self)

    def _reasons(self, bad: np.ndarray) -> list[str | None]:
        """Each row's reason from the post-step kernel's codes (:func:`mg_envs.sim.rows.kernel_reasons`)."""
        return row_book.kernel_reasons(bad, self.agents, self.v, self.v_ref, self.band_lo, self.band_hi)

    def failures(self):
        """(terminated (n_envs,), reasons) for non-finite states or voltages outside the failure band
        (the numpy twin of the kernel's codes, :func:`mg_envs.sim.rows.failures`)."""
        return row_book.failures(self.agents, self.v, self.omega, self.p, self.q, self.v_ref, self.band_lo,
                                 self.band_hi)

    # ------------------------------------------------------------------ observation / info
    def observations(self) -> np.ndarray:
        """(n_envs, n_inv, OBS_DIM) float32 observations (see :mod:`mg_envs.sim.observation`); in the
        V+f task (n_envs, n_inv, VF_OBS_DIM), the fields of :data:`mg_envs.sim.vf_task.VF_FIELDS` appended.

        Computed by the numba post-step kernel (during ``step``, or here after a reset), or by the
        numpy reference :meth:`observations_numpy` when ``backend="numpy"``.
        """
        obs = self._voltage_observations()
        if not self.vf:
            return obs
        return np.concatenate([obs, vf_core.fields(self)], axis=2)

    def _voltage_observations(self) -> np.ndarray:
        if self.faults is not None:
            return self.faults.observe()
        if not self._fast:
            return self.observations_numpy()
        if self._last_obs is None:
            self._last_obs = self._post_step_numba()[0]
        return self._last_obs

    def observations_numpy(self) -> np.ndarray:
        """The numpy reference of the observation (the kernel's twin; the tests compare them)."""
        net = self.networks
        return observe_numpy(self.v, self.p, self.q, self.omega, self.u, net.adjacency, net.lap, net.degree,
                             self.params.n_v_per_var, self.v_ref, self.u_max, self.s_rated)

    def time_s(self, r: int) -> float:
        return float(self.steps[r]) * self.dt

    def consensus_error(self) -> np.ndarray:
        """(L V)_i per row and inverter (V), float64."""
        return np.einsum("bij,bj->bi", self.lap, self.v)

    def sharing_terms(self):
        """((L m P)_i in rad/s, (L n Q)_i in V), each (n_envs, n_inv), of the true state on the graph in force."""
        return vf_core.sharing_terms(self)

"""The run-time fault models of a :class:`mg_envs.sim.core.MicrogridCore`: noisy, late measurements,
a lossy, late communication channel and tripped inverters.

Used only when the scenario has faults (:func:`mg_envs.scenarios.faults.has_faults`); without them the
core never builds a :class:`FaultRuntime` and its step is unchanged.

Per row and control step k (after the physics of step k):

* measurement: ``m_i(k) = x_i(k - d_m) + N(0, std^2)`` for x in (V, P, Q, omega), d_m the
  measurement delay; the noise is drawn from a generator seeded from the row's generator at
  reset (the same seed gives the same noisy trajectory);
* the message inverter j sends at step k is ``(m_V,j(k), n_j m_Q,j(k))``; the message that
  inverter i holds from j is replaced by the one sent at step ``k - d_c`` (d_c the
  communication delay) when the link (i, j) is up and the packet is not dropped (probability
  ``packet_drop_prob``, independent per directed link and step); otherwise i keeps the last
  value it received from j;
* a tripped inverter sends nothing, and its links leave the communication graph.

The drop draw of a link and step is made once, here, and kept in :attr:`FaultRuntime.delivered`
(with the graph and the link state: the links whose message arrived). The plans a distributed
policy exchanges during the next control step travel the same links with the same mask and the
same delay (:mod:`mg_envs.policy.messages`): no second draw, no generator of their own.

The observation is then built from these values: fields v_dev, p, q, omega from the own
measurement; v_nbr_dev, consensus_err and q_share_err from the received neighbour values; a
tripped inverter's observation is all zeros except ``degree = -1`` (a value no connected
inverter has); ``alive`` is 1 while an inverter is connected and 0 while it is tripped. The
reward and termination stay those of the true state (a tripped inverter's reward is 0).
"""

from __future__ import annotations

import numpy as np

from mg_envs.scenarios.faults import FaultSpec
from mg_envs.sim.observation import (
    ALIVE, LOADING, OBS_CLIP, OBS_DIM, OMEGA_SCALE_RAD_S, P_SCALE_W, Q_SCALE_VAR, loading_column,
)

#: The most memory the channel's buffers may take (bytes); more is refused at construction.
MAX_CHANNEL_BYTES = 2 * 10**9
#: The normalised ``degree`` observation of a tripped inverter.
TRIPPED_DEGREE = -1.0


def _max_delays(scenario) -> tuple[int, int]:
    f = scenario.faults or FaultSpec()
    comm = f.comm_delay_steps
    if f.random is not None and f.random.kinds.get("delay", 0) > 0:
        comm = max(comm, f.random.delay_steps[1])
    return f.measurement_delay_steps, comm


class FaultRuntime:
    """Measurement and channel state of every row of ``core`` (see the module docstring).

    Attributes:
        meas: (n_envs, n_inv, 4) the current measurement of (V, P, Q, omega) (V, W, var, rad/s).
        recv: (n_envs, n_inv, n_inv, 2) ``recv[r, i, j]`` is what inverter i last received from
            j: (V_j in V, n_j Q_j in V); in the voltage-and-frequency task (n_envs, n_inv, n_inv, 4),
            also (omega_j in rad/s, m_j P_j in rad/s).
        tripped: (n_envs, n_inv) bool.
        link_up: (n_envs, n_inv, n_inv) bool, False for a lost link.
        delivered: (n_envs, n_inv, n_inv) bool, the links whose message arrived at the last step
            (edge of the graph in force, link up, packet not dropped); the plans of the next
            control step use the same mask (:mod:`mg_envs.policy.messages`).
    """

    def __init__(self, core):
        self.core = core
        nb, n = core.n_envs, core.n_inv
        self.dm, self.dc = _max_delays(core.scenario)
        ch = self.channels = 4 if getattr(core, "vf", False) else 2  # what a message carries
        need = 8 * ((self.dm + 1) * nb * n * 4 + (self.dc + 1) * nb * n * ch + nb * n * n * ch) + 3 * nb * n * n
        if need > MAX_CHANNEL_BYTES:
            raise ValueError(
                f"scenario {core.scenario.name!r}: the fault channel of n_envs={nb} rows x {n} inverters with "
                f"comm_delay_steps up to {self.dc} and measurement_delay_steps={self.dm} needs {need / 1e9:.3g} GB "
                f"(a value per link and row); expected at most {MAX_CHANNEL_BYTES / 1e9:.3g} GB: use fewer rows "
                "or shorter delays")
        self.hist_true = np.zeros((self.dm + 1, nb, n, 4))
        self.hist_sent = np.zeros((self.dc + 1, nb, n, ch))
        self.meas = np.zeros((nb, n, 4))
        self.recv = np.zeros((nb, n, n, ch))
        self.tripped = np.zeros((nb, n), dtype=bool)
        self.bus_map: list[np.ndarray | None] = [None] * nb
        self.link_up = np.ones((nb, n, n), dtype=bool)
        self.delivered = np.ones((nb, n, n), dtype=bool)
        self.drop = np.zeros(nb)
        self.cdelay = np.zeros(nb, dtype=np.int64)
        self.mdelay = np.zeros(nb, dtype=np.int64)
        self.std = np.zeros((nb, 4))
        self.meas_rng = [np.random.default_rng(0) for _ in range(nb)]
        self.chan_rng = [np.random.default_rng(0) for _ in range(nb)]
        self._obs: np.ndarray | None = None

    # ------------------------------------------------------------------ configuration
    def set_config(self, rows, config, network) -> None:
        """Take the trips and lost links of ``config`` for ``rows`` (``network``: the core's
        cached network of ``config``, with the bus map of :func:`mg_envs.grids.network.reduce_without`
        when inverters are tripped)."""
        c = self.core
        active = np.ones(c.n_inv, dtype=bool) if config.active is None else config.active
        for r in np.atleast_1d(rows).tolist():
            self.tripped[r] = ~active
            self.bus_map[r] = network[2] if config.active is not None else None
            self.link_up[r] = True if config.link_up is None else config.link_up
        self._obs = None

    def follow_bus(self) -> None:
        """A tripped inverter's state follows its bus: V and phase of the bus voltage, the mean
        frequency of the connected inverters (V_ref and its own phase if the bus is dropped).
        It injects nothing, so this changes no other signal; it reports the bus voltage, and a
        reconnection starts in step with the network."""
        c = self.core
        for r in np.flatnonzero(self.tripped.any(axis=1)).tolist():
            off = self.tripped[r]
            vb = self.bus_map[r] @ (c.v[r] * (c.zr[r] + 1j * c.zi[r]))
            mag = np.abs(vb)
            ok = off & np.isfinite(mag) & (mag > 0)
            c.v[r, ok] = mag[ok]
            c.zr[r, ok], c.zi[r, ok] = vb[ok].real / mag[ok], vb[ok].imag / mag[ok]
            c.v[r, off & ~ok] = c.v_ref[off & ~ok]
            c.omega[r, off] = np.mean(c.omega[r, ~off])

    def ignore_tripped(self, a: np.ndarray, clipped: np.ndarray):
        """Actions with the tripped inverters' set to 0 and their clipping flags cleared."""
        if not self.tripped.any():
            return a, clipped
        return np.where(self.tripped, 0.0, a), clipped & ~self.tripped

    # ------------------------------------------------------------------ reset / step
    def _true(self) -> np.ndarray:
        c = self.core
        return np.stack([c.v, c.p, c.q, c.omega], axis=-1)

    def reset_rows(self, rows) -> None:
        """Start the channel of ``rows``: every history slot and every link holds the t = 0 values."""
        c = self.core
        true = self._true()
        for r in np.atleast_1d(rows).tolist():
            spec = c.compiled[r].scenario.faults or FaultSpec()
            self.drop[r] = spec.packet_drop_prob
            self.cdelay[r] = spec.comm_delay_steps
            self.mdelay[r] = spec.measurement_delay_steps
            self.std[r] = spec.noise.stds
            # three seeds are drawn and the third is unused: drawing two would shift the row
            # generator's stream, and with it every recorded fault trajectory
            seeds = c.rngs[r].integers(0, 2**63 - 1, size=3)
            self.meas_rng[r], self.chan_rng[r] = (np.random.default_rng(int(s)) for s in seeds[:2])
            self.hist_true[:, r] = true[r]
            self.meas[r] = self._noisy(r, true[r])
            sent = self._sent(r)
            self.hist_sent[:, r] = sent
            self.recv[r] = sent[None, :, :]
            self.delivered[r] = True
        self._obs = None

    def _noisy(self, r: int, x: np.ndarray) -> np.ndarray:
        std = self.std[r]
        if not std.any():
            return x.copy()
        return x + std * self.meas_rng[r].standard_normal(x.shape)

    def _sent(self, r: int) -> np.ndarray:
        m = self.meas[r]
        if self.channels == 4:
            par = self.core.params
            return np.stack([m[:, 0], par.n_v_per_var * m[:, 2], m[:, 3], par.m_rad_s_per_w * m[:, 1]], axis=-1)
        return np.stack([m[:, 0], self.core.params.n_v_per_var * m[:, 2]], axis=-1)

    def after_step(self, rew: np.ndarray) -> np.ndarray:
        """Measure, send and receive after a step; returns ``rew`` with 0 for tripped inverters."""
        c = self.core
        if self.tripped.any():
            self.follow_bus()
        true = self._true()
        k = c.steps
        rows = np.arange(c.n_envs)
        self.hist_true[k % (self.dm + 1), rows] = true
        self.meas[:] = self.hist_true[(k - self.mdelay) % (self.dm + 1), rows]
        for r in np.flatnonzero(self.std.any(axis=1)).tolist():
            self.meas[r] += self.std[r] * self.meas_rng[r].standard_normal(self.meas[r].shape)
        self.hist_sent[k % (self.dc + 1), rows, :, 0] = self.meas[..., 0]
        self.hist_sent[k % (self.dc + 1), rows, :, 1] = c.params.n_v_per_var * self.meas[..., 2]
        if self.channels == 4:
            self.hist_sent[k % (self.dc + 1), rows, :, 2] = self.meas[..., 3]
            self.hist_sent[k % (self.dc + 1), rows, :, 3] = c.params.m_rad_s_per_w * self.meas[..., 1]
        sent = self.hist_sent[(k - self.cdelay) % (self.dc + 1), rows]  # (n_envs, n_inv, channels)
        ok = self.link_up & (c.adjacency > 0)
        for r in np.flatnonzero(self.drop > 0).tolist():
            ok[r] &= self.chan_rng[r].random(ok[r].shape) >= self.drop[r]
        self.delivered[:] = ok
        np.copyto(self.recv, np.broadcast_to(sent[:, None, :, :], self.recv.shape), where=ok[..., None])
        self._obs = None
        return np.where(self.tripped, 0.0, rew) if self.tripped.any() else rew

    # ------------------------------------------------------------------ observation
    def observe(self) -> np.ndarray:
        """(n_envs, n_inv, OBS_DIM) float32 observations from the measured and received values."""
        if self._obs is not None:
            return self._obs
        c = self.core
        vs = 0.05 * c.v_ref
        a = c.adjacency
        deg = a.sum(axis=2)
        vm, nqm = self.meas[..., 0], c.params.n_v_per_var * self.meas[..., 2]
        s_v = np.einsum("bij,bij->bi", a, self.recv[..., 0])
        s_q = np.einsum("bij,bij->bi", a, self.recv[..., 1])
        obs = np.empty((c.n_envs, c.n_inv, OBS_DIM))
        obs[..., 0] = (vm - c.v_ref) / vs
        obs[..., 1] = self.meas[..., 1] / P_SCALE_W
        obs[..., 2] = self.meas[..., 2] / Q_SCALE_VAR
        obs[..., 3] = self.meas[..., 3] / OMEGA_SCALE_RAD_S
        obs[..., 4] = c.u / c.u_max
        obs[..., 5] = (np.where(deg > 0, s_v / np.maximum(deg, 1.0), vm) - c.v_ref) / vs
        obs[..., 6] = (deg * vm - s_v) / vs
        obs[..., 7] = (deg * nqm - s_q) / vs
        obs[..., 8] = deg / max(1, c.n_inv - 1)
        obs[..., ALIVE] = 1.0
        obs[..., LOADING] = loading_column(self.meas[..., 1], self.meas[..., 2], c.s_rated)  # measured P, Q
        obs[self.tripped] = 0.0
        obs[self.tripped, 8] = TRIPPED_DEGREE
        np.nan_to_num(obs, copy=False, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP)
        np.clip(obs, -OBS_CLIP, OBS_CLIP, out=obs)
        self._obs = obs.astype(np.float32)
        return self._obs

    def status(self, r: int) -> dict:
        """Row ``r``'s faults now: tripped agents, lost links, drop probability, delays, noise
        stds and whether the communication graph (without tripped inverters) has a spanning tree."""
        c = self.core
        up = self.link_up[r]
        lost = [(int(i) + 1, int(j) + 1) for i, j in zip(*np.nonzero(np.triu(~up & (c.adjacency[r] > 0), 1)))]
        return {
            "tripped": [c.agents[i] for i in np.flatnonzero(self.tripped[r])],
            "links_down": lost,
            "packet_drop_prob": float(self.drop[r]),
            "comm_delay_steps": int(self.cdelay[r]),
            "measurement_delay_steps": int(self.mdelay[r]),
            "noise_std": dict(zip(("v", "p", "q", "omega"), self.std[r].tolist())),
            "spanning_tree": has_spanning_tree(c.adjacency[r], ~self.tripped[r]),
        }


def has_spanning_tree(adjacency: np.ndarray, nodes: np.ndarray | None = None) -> bool:
    """True when the undirected graph ``adjacency`` restricted to ``nodes`` (bool) is connected."""
    a = np.asarray(adjacency) > 0
    idx = np.flatnonzero(np.ones(a.shape[0], dtype=bool) if nodes is None else nodes)
    if idx.size <= 1:
        return True
    sub = a[np.ix_(idx, idx)]
    seen = np.zeros(idx.size, dtype=bool)
    stack = [0]
    seen[0] = True
    while stack:
        i = stack.pop()
        for j in np.flatnonzero(sub[i] & ~seen):
            seen[j] = True
            stack.append(int(j))
    return bool(seen.all())


def fault_status(core, r: int) -> dict:
    """:meth:`FaultRuntime.status` of row ``r``, or the fault-free status of a core without faults."""
    if core.faults is not None:
        return core.faults.status(r)
    return {"tripped": [], "links_down": [], "packet_drop_prob": 0.0, "comm_delay_steps": 0,
            "measurement_delay_steps": 0, "noise_std": dict.fromkeys(("v", "p", "q", "omega"), 0.0),
            "spanning_tree": has_spanning_tree(core.adjacency[r])}

"""Identification data for the Koopman models (paper section 4.2), collected from the simulator.

The ``identification`` scenario: 10 s windows sampled at 1 ms; every u_i piecewise constant,
redrawn uniformly in [low_v, high_v] (paper: [-1, 1] V) every 1.7 s; initial voltages drawn in
[0, V_ref]. All windows run as rows of one batched :class:`mg_envs.sim.core.MicrogridCore` (the
physics is not re-implemented here). Each window's generator is seeded from ``seed`` so the data
set is reproducible.

Any grid works: a grid that ships its own ``identification`` scenario (the benchmark grids, with
an excitation scaled to their voltage level) uses it; any other grid runs the paper's windows on
its default communication graph. Every inverter of one simulation of the whole
grid gets its own local data set, so the data cost one batched simulation whatever the number of
inverters. ``sample_period_s`` samples directly at the controller's period instead of at 1 ms
(the inputs are held for 1.7 s, a multiple of 0.1 s, so the samples are the same up to the
integrator's error); that is what large grids use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mg_envs.sim.core import MicrogridCore
from mg_envs.errors import ScenarioError
from mg_envs.grids.grid import Grid
from mg_envs.grids.grid_io import load_grid
from mg_envs.scenarios import Excitation, Scenario, load_scenario


@dataclass
class IdentificationData:
    """Voltages and inputs of every window at the sampling period ``dt_s``.

    Attributes:
        v: (n_windows, T + 1, n_inv) inverter voltages (V).
        vbar: (n_windows, T + 1, n_inv) mean voltage of each inverter's communication neighbours (V).
        u: (n_windows, T, n_inv) secondary inputs held over each sample interval (V).
        dt_s: sampling period (s).
        adjacency: (n_inv, n_inv) the communication graph used for vbar.
        preset, physics: what produced the data.
        grid: name of the grid that produced the data.
        excitation_v: the inputs were drawn in [-excitation_v, excitation_v] (V).
    """

    v: np.ndarray
    vbar: np.ndarray
    u: np.ndarray
    dt_s: float
    adjacency: np.ndarray
    preset: str
    physics: str
    grid: str = "ieee14_paper"
    excitation_v: float = 1.0

    @property
    def n_windows(self) -> int:
        return self.v.shape[0]

    def resample(self, dt_s: float) -> "IdentificationData":
        """Keep every k-th sample, k = dt_s / self.dt_s (an integer); inputs are zero-order held."""
        k = dt_s / self.dt_s
        if abs(k - round(k)) > 1e-9 or round(k) < 1:
            raise ValueError(
                f"resample: dt_s={dt_s} is not an integer multiple of the sampling period {self.dt_s}"
            )
        k = int(round(k))
        n = (self.u.shape[1] // k) * k
        return replace(self, v=self.v[:, : n + 1 : k], vbar=self.vbar[:, : n + 1 : k], u=self.u[:, :n:k], dt_s=dt_s)

    def split(self, validation_fraction: float) -> tuple["IdentificationData", "IdentificationData"]:
        """(fit, validation) by whole windows; the last ``validation_fraction`` of windows validate."""
        n_val = int(round(validation_fraction * self.n_windows))
        n_val = min(max(n_val, 1 if validation_fraction > 0 else 0), self.n_windows - 1)
        cut = self.n_windows - n_val
        return (
            replace(self, v=self.v[:cut], vbar=self.vbar[:cut], u=self.u[:cut]),
            replace(self, v=self.v[cut:], vbar=self.vbar[cut:], u=self.u[cut:]),
        )

    def local(self, i: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per-window local states x = [V_i, Vbar_i] (T + 1, 2) and inputs (T, 1) of inverter i."""
        xs = [np.stack([self.v[w, :, i], self.vbar[w, :, i]], axis=1) for w in range(self.n_windows)]
        us = [self.u[w, :, i : i + 1] for w in range(self.n_windows)]
        return xs, us


def identification_scenario(scenario, grid: Grid) -> Scenario:
    """The grid's own scenario of that name, else the (paper grid's) file made grid-generic."""
    try:
        return load_scenario(scenario, grid)
    except ScenarioError:
        if not isinstance(scenario, str):
            raise
    sc = load_scenario(scenario)
    return replace(sc, grid=None, comm_graph=None)  # the paper's windows on this grid's default graph


def collect_identification_data(preset: str | None = "paper", physics: str = "phasor", *, seed: int = 0,
                                n_windows: int | None = None, amplitude_v: float | None = None,
                                scenario="identification", grid=None, sample_period_s: float | None = None,
                                progress: bool = False) -> IdentificationData:
    """Simulate the identification windows and return their signals at the scenario's period.

    Args:
        preset, physics, grid: the microgrid that produces the data (``preset=None``: the grid's
            default preset).
        seed: window w is reset with seed ``[seed, w]`` (its initial voltages) and its inputs are
            drawn from ``np.random.default_rng([seed, w, 1])``: data sets of different seeds share
            no draws.
        n_windows: number of 10 s windows (default: the scenario's ``excitation.n_windows``).
        amplitude_v: if given, inputs are drawn in [-amplitude_v, amplitude_v] instead of the
            scenario's range (the stressed grid needs inputs up to about 10 V).
        sample_period_s: simulate and sample at this period (s) instead of the scenario's; it
            must divide the window length and the input hold time.
    """
    grid_obj = load_grid(grid)
    sc = identification_scenario(scenario, grid_obj)
    ex = sc.excitation or Excitation()
    if sample_period_s is not None:
        dt = float(sample_period_s)
        k = ex.hold_s / dt if dt > 0 else math.nan
        if not (math.isfinite(k) and abs(k - round(k)) < 1e-9 and round(k) >= 1):
            raise ValueError(f"sample_period_s={sample_period_s!r}: expected a positive period that divides "
                             f"the input hold time {ex.hold_s} s (e.g. 0.1)")
        sc = replace(sc, control_period_s=dt)  # Scenario validates that it divides the duration
    if amplitude_v is not None:
        if not (np.isfinite(amplitude_v) and amplitude_v > 0):
            raise ValueError(f"amplitude_v={amplitude_v!r}: expected a positive voltage")
        ex = replace(ex, low_v=-float(amplitude_v), high_v=float(amplitude_v))
    n_windows = ex.n_windows if n_windows is None else int(n_windows)
    if n_windows < 2:
        raise ValueError(f"n_windows={n_windows}: expected at least 2 (one to fit, one to validate)")
    core = MicrogridCore(n_windows, scenario=sc, preset=preset, physics=physics, grid=grid_obj)
    for w in range(n_windows):
        core.reset_row(w, [seed, w])
    n_steps = sc.n_steps
    hold = max(1, int(round(ex.hold_s / sc.control_period_s)))
    n = core.n_inv
    rngs = [np.random.default_rng([seed, w, 1]) for w in range(n_windows)]
    adj = core.adjacency[0].copy()
    deg = np.maximum(adj.sum(axis=1), 1.0)
    v = np.empty((n_windows, n_steps + 1, n))
    u = np.empty((n_windows, n_steps, n))
    v[:, 0] = core.v
    u_now = np.zeros((n_windows, n))
    steps = range(n_steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc=f"identification data ({grid_obj.name}, {core.preset.name})", leave=False)
    for k in steps:
        if k % hold == 0:
            u_now = np.stack([rng.uniform(ex.low_v, ex.high_v, n) for rng in rngs])
        u[:, k] = u_now
        core.step(u_now / core.u_max)
        v[:, k + 1] = core.v
    vbar = np.einsum("ij,wtj->wti", adj, v) / deg[None, None, :]
    return IdentificationData(v=v, vbar=vbar, u=u, dt_s=sc.control_period_s, adjacency=adj,
                              preset=core.preset.name, physics=physics, grid=grid_obj.name,
                              excitation_v=float(max(abs(ex.low_v), abs(ex.high_v))))

"""Row bookkeeping of the simulator: what each row's episode is, when its next event comes, why it ends.

Every row of :class:`mg_envs.sim.core.MicrogridCore` runs its own episode: at reset it gets a
compiled scenario (the fixed one, or a fresh draw of a randomized scenario from the row's own
generator), during the episode the step of its next event, and at the end the reason why it
ended. These functions hold that bookkeeping; most take the arrays they need and change nothing,
and two act on the core's arrays in place: :func:`reset_rows` (a new episode in some rows) and
:func:`fire_events` (the events due at the start of a step).
"""

from __future__ import annotations

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.presets import Preset
from mg_envs.scenarios.sampling import sample_scenario
from mg_envs.scenarios.scenario import Scenario
from mg_envs.scenarios.schedule import CompiledScenario, apply_event, compile_scenario
from mg_envs.sim.actions import check_entropy
from mg_envs.sim.current_limit import limited_powers
from mg_envs.sim.physics import bus_powers, sparse_bus_powers
from mg_envs.validate import MAX_SUBSTEPS

#: The next-event step of a row that has no event left.
NO_EVENT = np.iinfo(np.int64).max
#: Appended to the reason of a row whose state was put back to the start of the step.
KEPT_START = "; the infos hold the state at the start of the step"
DIVERGED = "non-finite state (the simulation diverged)"


def episode_scenario(scenario: Scenario, grid: Grid, preset: Preset, fixed: CompiledScenario | None,
                     rng: np.random.Generator) -> CompiledScenario:
    """The compiled scenario of a row's next episode: ``fixed`` when the scenario is not
    randomized, else one concrete scenario drawn with a generator seeded from the row's ``rng``
    (and the scenario's ``random.salt``)."""
    if fixed is not None:
        return fixed
    draw = np.random.default_rng([scenario.random.salt, int(rng.integers(0, 2**63 - 1))])
    return compile_scenario(sample_scenario(scenario, grid, draw), grid, preset)


def next_event_step(compiled: CompiledScenario, after: int = -1) -> int:
    """The first control step after ``after`` at which ``compiled`` has events (:data:`NO_EVENT`: none)."""
    return min((k for k in compiled.events_by_step if k > after), default=NO_EVENT)


def collapse_reason(agents, v_v: np.ndarray, v_ref_v: np.ndarray, band_lo: float, band_hi: float) -> str:
    """Why a row whose voltages ``v_v`` (n_inv,) left the failure band ended: the first inverter outside."""
    ratio = v_v / v_ref_v
    i = int(np.flatnonzero((ratio < band_lo) | (ratio > band_hi))[0])
    return (f"voltage collapse: {agents[i]} at {v_v[i]:.2f} V is outside "
            f"{band_lo:g}-{band_hi:g} x V_ref")


def kernel_reasons(bad: np.ndarray, agents, v_v, v_ref_v, band_lo, band_hi) -> list[str | None]:
    """The reason of every row from the post-step kernel's codes ``bad`` (n_envs,): 0 running,
    1 a non-finite state, 2 a voltage outside the band (:func:`mg_envs.sim.kernels.post_step`)."""
    reasons: list[str | None] = [None] * len(bad)
    for r in np.flatnonzero(bad).tolist():
        reasons[r] = DIVERGED if bad[r] == 1 else collapse_reason(agents, v_v[r], v_ref_v, band_lo[r], band_hi[r])
    return reasons


def failures(agents, v_v, omega, p_w, q_var, v_ref_v, band_lo, band_hi) -> tuple[np.ndarray, list[str | None]]:
    """(terminated (n_envs,), reasons): rows whose state is non-finite or whose voltage left the
    failure band ``band_lo``-``band_hi`` x V_ref (per row); the numpy twin of the kernel's codes."""
    finite = (np.isfinite(v_v).all(1) & np.isfinite(omega).all(1) & np.isfinite(p_w).all(1)
              & np.isfinite(q_var).all(1))
    ratio = v_v / v_ref_v
    out = (ratio < band_lo[:, None]) | (ratio > band_hi[:, None])
    terminated = ~finite | out.any(axis=1)
    reasons: list[str | None] = [None] * len(v_v)
    for r in np.flatnonzero(terminated).tolist():
        reasons[r] = DIVERGED if not finite[r] else collapse_reason(agents, v_v[r], v_ref_v, band_lo[r], band_hi[r])
    return terminated, reasons


def too_stiff_reason(row_sub: int, dt_s: float) -> str:
    """Why a row whose network needs ``row_sub`` RK4 substeps (more than MAX_SUBSTEPS) ended."""
    need = (f"needs {row_sub:.3g} RK4 substeps" if row_sub < 2**62 else
            "has a stiffness that could not be estimated: it would need an unknown number of RK4 substeps")
    return (f"the network in force {need} per control step of {dt_s:g} s (more than "
            f"{MAX_SUBSTEPS}): it is too stiff to simulate, so the episode ends; the infos hold "
            "the state at the start of the step")


def fire_events(core) -> dict[int, list[str]]:
    """Apply the events due at the start of this step in every row of ``core`` (a
    :class:`~mg_envs.sim.core.MicrogridCore`): the new network configuration and each row's next
    event step. Returns row -> the labels of its events (rows without events are absent). Rows
    that share configuration, scenario and step share the event's result: they are configured
    together."""
    events: dict[int, list[str]] = {}
    groups: dict[tuple, list[int]] = {}
    for r in np.flatnonzero(core.steps == core.next_event).tolist():
        key = (id(core.config[r]), id(core.compiled[r]), int(core.steps[r]))
        groups.setdefault(key, []).append(r)
    for members in groups.values():
        r0 = members[0]
        config = core.config[r0]
        fired = []
        for ev in core.compiled[r0].events_by_step[int(core.steps[r0])]:
            config = apply_event(config, ev, core.grid, core.preset)
            fired.append(ev.label)
        core._set_config(np.array(members), config)
        core.next_event[members] = next_event_step(core.compiled[r0], int(core.steps[r0]))
        for r in members:
            events[r] = list(fired)
    return events


def reset_rows(core, rows, seeds=None) -> dict[int, list[str]]:
    """Reset ``rows`` of ``core`` (a :class:`~mg_envs.sim.core.MicrogridCore`): :meth:`~mg_envs.sim.core.MicrogridCore.reset_rows`."""
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    # every seed is checked before any row is re-seeded or redrawn (all rows reset, or none)
    seeds = [None] * len(rows) if seeds is None else [
        check_entropy(s, f"reset(seed=...) for row {r}") for r, s in zip(rows.tolist(), seeds)]
    groups: dict[int, tuple[CompiledScenario, list[int]]] = {}
    for r, seed in zip(rows.tolist(), seeds):
        if seed is not None:
            core.seed_row(r, seed)
        compiled = episode_scenario(core.scenario, core.grid, core.preset, core._fixed, core.rngs[r])
        groups.setdefault(id(compiled), (compiled, []))[1].append(r)
    for compiled, members in groups.values():
        for r in members:
            core.compiled[r] = compiled
    labels = {}
    for compiled, members in groups.values():
        idx = np.array(members)
        core._set_config(idx, compiled.initial)
        sc = compiled.scenario
        if sc.initial_voltage == "uniform":
            lo, hi = sc.initial_voltage_frac
            for r in members:
                core.v[r] = core.rngs[r].uniform(lo, hi, core.n_inv) * core.v_ref
        else:
            core.v[idx] = core.v_ref
        band = sc.failure_band_frac
        core.band_lo[idx], core.band_hi[idx] = (-np.inf, np.inf) if band is None else band
        core.next_event[idx] = next_event_step(compiled)
        for r in members:
            labels[r] = list(compiled.initial_labels)
            core.failure[r] = None
    core.zr[rows] = 1.0
    core.zi[rows] = 0.0
    core.omega[rows] = 0.0
    core.u[rows] = 0.0
    core.u_prev[rows] = 0.0
    if core.vf:
        core.u_omega[rows] = 0.0
        core.u_omega_prev[rows] = 0.0
    core.steps[rows] = 0
    core.clip_total[rows] = 0
    core.needs_reset[rows] = False
    if core.current_limit:
        p, q, i_mag, _ = limited_powers(core.zr[rows], core.zi[rows], core.v[rows], core.g[rows], core.b[rows],
                                        core.i_max)
        core.p[rows], core.q[rows], core._i_mag[rows] = p, q, i_mag
    elif core.sparse:
        sparse_bus_powers(core.zr, core.zi, core.omega, core.v, core.u, core.networks.nets, rows.tolist(),
                          core._par, core.phasor, core.p, core.q)
    else:
        p, q = bus_powers(core.zr[rows], core.zi[rows], core.v[rows], core.g[rows], core.b[rows])
        core.p[rows] = p
        core.q[rows] = q
    if core.faults is not None:
        core.faults.reset_rows(rows)
    if core.substeps.pending:
        core.substeps.flush()
    core._last_obs = None
    return labels


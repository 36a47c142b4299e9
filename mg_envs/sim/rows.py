"""Row bookkeeping of the simulator: what each row's episode is, when its next event comes, why it ends.

Every row of :class:`mg_envs.sim.core.MicrogridCore` runs its own episode: at reset it gets a
compiled scenario (the fixed one, or a fresh draw of a randomized scenario from the row's own
generator), during the episode the step of its next event, and at the end the reason why it
ended. These functions hold that bookkeeping; they take the arrays they need and change nothing.
"""

from __future__ import annotations

import numpy as np

from mg_envs.grids.grid import Grid
from mg_envs.grids.presets import Preset
from mg_envs.scenarios.sampling import sample_scenario
from mg_envs.scenarios.scenario import Scenario
from mg_envs.scenarios.schedule import CompiledScenario, compile_scenario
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

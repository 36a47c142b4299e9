"""What the paper report runs, and the paper's numbers and tolerances it is held to.

Shared by the report's computing (:mod:`baselines.reports.paper_models`,
:mod:`baselines.reports.paper_closed_loop`) and its text (:mod:`baselines.reports.paper_text`),
so that neither needs the other.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Numbers printed in the paper, for the report.
PAPER = {
    "koopman_cycle_s": 0.2098,
    "nmpc_cycle_s": 0.5700,
    "best_horizon": 10,
    "prediction_error_pct": 1.0,
    "prediction_horizon_s": 0.5,
    # appendix: the lifted A_1 of inverter 1 on the basis [V_i, V_j, V_i - V_j, (V_i - V_j)^2]
    "A_1": [[0.6628, 0.3372, 0.3256, 0.0001], [0.3334, 0.6666, -0.3332, -0.0000],
            [0.3294, -0.3294, 0.6588, 0.0002], [0.0017, -0.0016, 0.0033, 0.9780]],
}
CLOSED_LOOP_PERIOD_S = 0.1
DATA_PERIOD_S = 0.001
#: Tolerances that classify an eigenvalue: zero |λ| < EIG_ZERO; outside the unit circle
#: |λ| > 1 + EIG_UNIT_TOL (float64 eigenvalues of a fitted A carry rounding of about 1e-15);
#: at one |λ - 1| <= EIG_ONE and not outside (the paper prints A_1 to 4 decimals, so its own
#: eigenvalue near 1 is known to about 1e-4 only); close to one EIG_NEAR_ONE <= |λ|, neither.
EIG_ZERO, EIG_UNIT_TOL, EIG_ONE, EIG_NEAR_ONE = 1e-3, 1e-9, 1e-4, 0.95
#: A settling band tighter than the metrics' +-0.5 % (the paper preset rarely leaves that one).
TIGHT_BAND_FRAC = 0.0005
#: Horizons whose final error is within this fraction of the best one count as equally good.
HORIZON_TIE_FRAC = 0.01
#: The closed-loop scenarios of items (e), (f), (g), by item letter.
SCENARIO_KEYS = {"load_step": "e", "line_switch": "f", "comm_change": "g"}
#: The matched pairs of item (h): each NMPC has the cost, weights, horizon, bounds and
#: offset-free mechanism of the Koopman-DMPC beside it; only the prediction model differs.
NMPC_PAIRS = (("koopman-dmpc", "nmpc"), ("koopman-dmpc-paper", "nmpc-paper"))


@dataclass(frozen=True)
class ReproduceSettings:
    """What :func:`baselines.reports.paper.reproduce` runs.

    Attributes:
        preset, physics: the microgrid (``paper`` / ``stressed``; ``phasor`` / ``paper``).
        seed: seed of the identification data and of every episode.
        n_windows: identification windows (None: the scenario's, 20).
        scenario_cycles: control steps of load_step / line_switch / comm_change (None: their 10 s).
        nmpc_cycles: control steps of nmpc_compare (None: its 3 s).
        horizons: H_p values of the horizon sweep.
        quick: a shortened run for tests (the report says so).
    """

    preset: str = "paper"
    physics: str = "phasor"
    seed: int = 0
    n_windows: int | None = None
    scenario_cycles: int | None = None
    nmpc_cycles: int | None = None
    horizons: tuple[int, ...] = (2, 5, 10, 15, 20)
    quick: bool = False

    @classmethod
    def make(cls, preset: str = "paper", quick: bool = False, physics: str = "phasor", seed: int = 0):
        """The full reproduction, or with ``quick`` the same code path on less data and time."""
        if quick:
            # 60 steps of 0.1 s still contain the events at t = 5 s
            return cls(preset, physics, seed, n_windows=4, scenario_cycles=60, nmpc_cycles=10,
                       horizons=(2, 10), quick=True)
        return cls(preset, physics, seed)


def fit_label(obs: str, dt: float) -> str:
    """The name of a Koopman fit in tables and results.json: its observables and sampling time."""
    basis = "paper basis" if obs == "paper" else "paper basis + constant"
    return f"{basis}, T_s = {dt * 1e3:g} ms"

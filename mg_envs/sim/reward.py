"""The stage cost, defined once: the env's reward and the evaluation metrics both call it.

Per inverter i and control step k (volts in, V^2 out)::

    cost_i = Q (V_i - V_ref,i)^2 + R (input term)_i^2 + S ((L V)_i)^2

with the input term ``u`` (the paper's MPC) or ``delta_u`` = u_k - u_{k-1} (the default here:
penalising u itself rewards leaving the droop offset in place). The reward is
``-(cost / cost_scale_v2) - band_penalty * [V_i outside 0.95-1.05 V_ref]``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from mg_envs import validate as check
from mg_envs.errors import did_you_mean

INPUT_TERMS = ("u", "delta_u")
#: Largest weight of the cost (and largest 1 / cost_scale_v2): keeps every reward finite for any
#: voltage a grid can reach (the cost of 1e7 V errors times 1e12 over 1e-12 is still finite).
MAX_WEIGHT = 1e12


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the stage cost (the paper's Table "MPC Parameters": Q = 1, R = 5, S = 0.2).

    Attributes:
        q: weight of the voltage error (V - V_ref)^2.
        r: weight of the input term.
        s: weight of the consensus error ((L V)_i)^2.
        input_term: ``"delta_u"`` (default) or ``"u"`` (the paper's).
        band_penalty: reward subtracted per step while V is outside the band.
        band_frac: half-width of the voltage band as a fraction of V_ref (0.05: 0.95-1.05).
        cost_scale_v2: divides the cost so that a 1 % voltage error costs about 1 (V^2).
    """

    q: float = 1.0
    r: float = 5.0
    s: float = 0.2
    input_term: str = "delta_u"
    band_penalty: float = 10.0
    band_frac: float = 0.05
    cost_scale_v2: float = 2.88

    def __post_init__(self) -> None:
        check.string(self.input_term, "reward_weights.input_term", ValueError, choices=INPUT_TERMS)
        for name in ("q", "r", "s", "band_penalty"):
            check.number(getattr(self, name), f"reward_weights.{name}", ValueError, minimum=0.0, maximum=MAX_WEIGHT)
        check.number(self.band_frac, "reward_weights.band_frac", ValueError, minimum=0.0, maximum=1.0, unit="x V_ref")
        check.number(self.cost_scale_v2, "reward_weights.cost_scale_v2", ValueError, minimum=1.0 / MAX_WEIGHT,
                     maximum=MAX_WEIGHT, unit="V^2")

    @classmethod
    def from_any(cls, value: "RewardWeights | dict | None") -> "RewardWeights":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            value = check.mapping(value, "reward_weights", ValueError, '{"q": 1.0, "r": 5.0}')
            allowed = [f.name for f in fields(cls)]
            for key in value:
                if key not in allowed:
                    raise ValueError(
                        f"reward_weights: unknown key {key!r}{did_you_mean(key, allowed)}; "
                        f"expected some of {allowed}"
                    )
            return cls(**value)
        raise TypeError(f"reward_weights must be a dict or RewardWeights, got {type(value).__name__}")


def quadratic_cost(dv, inp, lv, q, r, s):
    """Q dv^2 + R inp^2 + S lv^2, elementwise (V^2).

    Plain arithmetic on purpose: numpy evaluates it on arrays here, and the env's numba kernel
    (:mod:`mg_envs.sim.kernels`) compiles this very function, so the cost exists once.
    """
    return q * dv * dv + r * inp * inp + s * lv * lv


def scaled_reward(cost, outside, cost_scale, band_penalty):
    """The reward of a stage cost: ``-cost / cost_scale - band_penalty * outside`` (elementwise)."""
    return -cost / cost_scale - band_penalty * outside


def stage_cost(v_v, u_v, u_prev_v, lv_v, v_ref_v, weights: RewardWeights):
    """Quadratic stage cost per inverter (V^2); arrays broadcast, e.g. (n_envs, n_inv)."""
    inp = u_v if weights.input_term == "u" else np.subtract(u_v, u_prev_v)
    dv = np.subtract(v_v, v_ref_v)
    return quadratic_cost(dv, inp, np.asarray(lv_v), weights.q, weights.r, weights.s)


def outside_band(v_v, v_ref_v, band_frac: float = 0.05):
    """True where |V - V_ref| > band_frac * V_ref."""
    return np.abs(np.subtract(v_v, v_ref_v)) > band_frac * np.asarray(v_ref_v)


def reward(v_v, u_v, u_prev_v, lv_v, v_ref_v, weights: RewardWeights):
    """The env's per-inverter reward: minus the scaled stage cost minus the band penalty."""
    cost = stage_cost(v_v, u_v, u_prev_v, lv_v, v_ref_v, weights)
    outside = outside_band(v_v, v_ref_v, weights.band_frac)
    return scaled_reward(cost, outside, weights.cost_scale_v2, weights.band_penalty)

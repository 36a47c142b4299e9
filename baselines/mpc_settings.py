"""The settings of the model-predictive controllers, resolved in one place.

Koopman-DMPC (:mod:`baselines.koopman_dmpc`), the centralised MPC (:mod:`baselines.central_mpc`)
and the NMPC (:mod:`baselines.nmpc`) each solve, per inverter and step, a horizon-``H_p``
problem with weights Q, R, S and a soft voltage box. Each setting is taken, at every ``reset``,
from the first of:

1. the controller's **explicit argument** (``horizon=``, ``q_weight=``, ... of its constructor or
   policy function; ``mg-eval --horizon`` is one), when it is not None;
2. the scenario's **controller block**, as the policy receives it in
   :attr:`mg_envs.policy.PolicyContext.controller` (``nmpc_compare``: H_p = 10, Q = R = 1, box
   170-171 V);
3. the **defaults** below: the paper's H_p = 3, Q = 1, R = 5, S = 0.2 and a box of 0.95-1.05 V_ref
   (per inverter).

The same rule, in :func:`resolve_settings`, for all three, whether the controller is built with
the Python API (``koopman_dmpc_policy(...)`` then ``rollout``) or by ``mg-eval``: a controller
run on ``nmpc_compare`` with no arguments is held to that scenario's settings. Keys of the block
that are not these settings belong to other controllers and are ignored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: The settings a scenario's ``controller`` block may give an MPC.
SETTINGS = ("horizon", "q_weight", "r_weight", "s_weight", "v_min_v", "v_max_v")
#: The paper's H_p, Q, R, S (Table "MPC Parameters").
DEFAULTS = {"horizon": 3, "q_weight": 1.0, "r_weight": 5.0, "s_weight": 0.2}
#: The default soft voltage box (v_min_v, v_max_v) as fractions of each inverter's V_ref.
BOX_FRAC_OF_V_REF = (0.95, 1.05)


@dataclass(frozen=True)
class MpcSettings:
    """One inverter's resolved settings: H_p (steps), Q, R, S and the soft box (V)."""

    horizon: int
    q_weight: float
    r_weight: float
    s_weight: float
    v_min_v: float
    v_max_v: float


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


def check_settings(where: str, horizon=None, q_weight=None, r_weight=None, s_weight=None, v_min_v=None,
                   v_max_v=None) -> None:
    """Raise ValueError for a setting that is given (not None) and invalid, naming ``where``."""
    if horizon is not None and not (_is_int(horizon) and horizon >= 1):
        raise ValueError(f"{where}: horizon={horizon!r}; expected an integer >= 1 (prediction steps H_p)")
    for name, w in (("q_weight", q_weight), ("r_weight", r_weight), ("s_weight", s_weight)):
        if w is not None and not (_is_real(w) and w >= 0):
            raise ValueError(f"{where}: {name}={w!r}; expected a finite weight >= 0")
    for name, x in (("v_min_v", v_min_v), ("v_max_v", v_max_v)):
        if x is not None and not (_is_real(x) and x > 0):
            raise ValueError(f"{where}: {name}={x!r}; expected a positive voltage (V) or None")
    if v_min_v is not None and v_max_v is not None and not v_min_v < v_max_v:
        raise ValueError(f"{where}: v_min_v={v_min_v!r} >= v_max_v={v_max_v!r}; expected v_min_v < v_max_v")


def given_settings(where: str, **given) -> dict:
    """The explicit arguments of a controller, checked; None means "not given"."""
    unknown = set(given) - set(SETTINGS)
    if unknown:
        raise TypeError(f"{where}: unknown settings {sorted(unknown)}; expected some of {list(SETTINGS)}")
    check_settings(where, **given)
    return {k: given.get(k) for k in SETTINGS}


def resolve_settings(context, index: int, given: Mapping, where: str) -> MpcSettings:
    """Inverter ``index``'s settings: ``given`` (not None) > ``context.controller`` > :data:`DEFAULTS`.

    ``context`` is the :class:`mg_envs.policy.PolicyContext` of the episode; the default box is
    :data:`BOX_FRAC_OF_V_REF` of that inverter's V_ref.
    """
    block: Mapping = context.controller or {}
    out = {}
    for key in SETTINGS:
        value = given.get(key)
        if value is None:
            value = block.get(key)
        if value is None:
            value = DEFAULTS.get(key)
        out[key] = value
    check_settings(f"{where} (settings from the scenario's controller block)", **out)
    v_ref = float(context.v_ref_v[index])
    for key, frac in (("v_min_v", BOX_FRAC_OF_V_REF[0]), ("v_max_v", BOX_FRAC_OF_V_REF[1])):
        out[key] = frac * v_ref if out[key] is None else float(out[key])
    if not out["v_min_v"] < out["v_max_v"]:
        raise ValueError(f"{where}: inverter {index + 1}'s box [{out['v_min_v']}, {out['v_max_v']}] V is empty; "
                         "expected v_min_v < v_max_v (one bound given, the other the default of V_ref)")
    return MpcSettings(int(out["horizon"]), float(out["q_weight"]), float(out["r_weight"]), float(out["s_weight"]),
                       out["v_min_v"], out["v_max_v"])

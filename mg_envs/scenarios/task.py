"""The control task a scenario is written for, and the weights of the V+f task's reward (scenario data).

A scenario file may say ``"task": "voltage_frequency"`` (or ``"voltage"``); without it the
scenario runs under either task, the env's ``task`` keyword choosing (the voltage task by
default). Its ``"task_weights"`` block sets the V+f reward's weights (:class:`VfWeights`, the cost
in :mod:`mg_envs.sim.vf_task`); unknown keys and out-of-range values are errors naming them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from mg_envs import validate as check
from mg_envs.errors import did_you_mean

VOLTAGE = "voltage"
VOLTAGE_FREQUENCY = "voltage_frequency"
TASKS = (VOLTAGE, VOLTAGE_FREQUENCY)


def check_task(task, error=ValueError, where: str = "task") -> str:
    """``task`` if it is one of :data:`TASKS`, else ``error`` naming it."""
    if not isinstance(task, str) or task not in TASKS:
        raise error(f"{where}={task!r}{did_you_mean(str(task), TASKS)}; expected one of {TASKS}")
    return task


@dataclass(frozen=True)
class VfWeights:
    """Weights of the V+f stage cost (:func:`mg_envs.sim.vf_task.vf_stage_cost`); a scenario's ``task_weights`` block.

    Defaults: frequency restoration and active-power sharing first (w_freq = w_p_share = 1),
    voltage regulation as much (w_volt = 1), reactive sharing a tenth (w_q_share = 0.1: exact
    voltage regulation and exact reactive sharing conflict on a network with line impedances, and
    the voltage band matters more), and input changes lightly (w_effort = 0.1).
    """

    w_freq: float = 1.0
    w_p_share: float = 1.0
    w_volt: float = 1.0
    w_q_share: float = 0.1
    w_effort: float = 0.1
    band_penalty: float = 10.0
    band_frac: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "band_frac":
                check.number(self.band_frac, "task_weights.band_frac", ValueError, minimum=0.0, maximum=1.0,
                             unit="x V_ref")
            else:
                check.number(getattr(self, f.name), f"task_weights.{f.name}", ValueError, minimum=0.0, maximum=1e12)

    @classmethod
    def from_any(cls, value, error=ValueError) -> "VfWeights":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            allowed = [f.name for f in fields(cls)]
            for key in value:
                if key not in allowed:
                    raise error(f"task_weights: unknown key {key!r}{did_you_mean(str(key), allowed)}; "
                                f"expected some of {allowed}")
            return cls(**value)
        raise TypeError(f"task_weights must be a dict or VfWeights, got {type(value).__name__}")

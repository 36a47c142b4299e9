"""Droop only: the primary control alone, u = 0 for every inverter."""

from __future__ import annotations

from mg_envs.policy import DistributedPolicy, PolicyContext


class _ZeroInput:
    def reset(self, context: PolicyContext, index: int) -> None:
        pass

    def act(self, observation) -> float:
        return 0.0


def droop_policy() -> DistributedPolicy:
    """The droop-only baseline (every secondary input held at zero)."""
    return DistributedPolicy("droop", _ZeroInput)

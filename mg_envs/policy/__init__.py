"""mg_envs.policy: one protocol for every controller, and a rollout that runs any policy on any scenario.

One job: the boundary between a controller and the simulated microgrid. The protocol
(:class:`Policy`, :class:`LocalController`, :class:`DistributedPolicy`: :mod:`~mg_envs.policy.protocol`),
what a controller may know before the episode (:class:`PolicyContext`, :class:`NominalModel`:
:mod:`~mg_envs.policy.context`), the messages distributed controllers exchange
(:mod:`~mg_envs.policy.messages`), the rollout and its per-step harness (:func:`rollout`,
:class:`PolicyStepper`: :mod:`~mg_envs.policy.harness`), the record of an episode
(:class:`Trajectory`: :mod:`~mg_envs.policy.trajectory`) and the metrics it computes
(:mod:`~mg_envs.policy.metrics`, handed on to users as :mod:`mg_envs.evaluation.metrics`).

May import: :mod:`mg_envs.envs`, :mod:`mg_envs.sim`, :mod:`mg_envs.scenarios`, :mod:`mg_envs.grids`,
:mod:`mg_envs.errors`, :mod:`mg_envs.validate` and its own modules; never the evaluation (checked
by ``tests/test_layers.py``). This package face hands on the names users import
(``from mg_envs.policy import rollout, make_context, PolicyContext, DistributedPolicy``).
"""

from mg_envs.policy.context import NominalModel, PolicyContext, make_context, nominal_model
from mg_envs.policy.protocol import DistributedPolicy, LocalController, Policy, check_exchange_rounds
from mg_envs.policy.harness import PolicyStepper, rollout
from mg_envs.policy.trajectory import Trajectory

__all__ = [
    "DistributedPolicy", "LocalController", "NominalModel", "Policy", "PolicyContext", "PolicyStepper", "Trajectory",
    "check_exchange_rounds", "make_context", "nominal_model", "rollout",
]

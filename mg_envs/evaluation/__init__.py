"""mg_envs.evaluation: ``mg-eval`` and what it writes, the metrics, and every policy by name.

One job: evaluate policies. It runs any policy through :func:`mg_envs.policy.rollout` and finds
every policy by name through entry points (:mod:`~mg_envs.evaluation.registry`), so it imports no
policy package: the reference controllers (``baselines``), the trained agents (``agents``) and
third-party packages register their policies, checkpoint loaders and reports there.

Modules: :mod:`~mg_envs.evaluation.cli` (the ``mg-eval`` command), :mod:`~mg_envs.evaluation.arguments`
(its arguments, checked), :mod:`~mg_envs.evaluation.runs` (running policies and writing their
files), :mod:`~mg_envs.evaluation.policies` (a POLICY argument to a policy),
:mod:`~mg_envs.evaluation.registry` (entry points, the request objects),
:mod:`~mg_envs.evaluation.metrics` (every metric, and the table), :mod:`~mg_envs.evaluation.output`
(files), :mod:`~mg_envs.evaluation.plots` (figures, needs the ``plot`` extra).

May import every layer below: :mod:`mg_envs.policy`, :mod:`mg_envs.envs`, :mod:`mg_envs.sim`,
:mod:`mg_envs.scenarios`, :mod:`mg_envs.grids`, :mod:`mg_envs.errors`, :mod:`mg_envs.validate`;
nothing imports it but the ``mg-eval`` entry point and the packages that plug into it (checked by
``tests/test_layers.py``).
"""

from mg_envs.evaluation.output import (
    EvaluationError, UsageError, json_safe, trajectory_columns, write_json, write_signals,
)
from mg_envs.evaluation.policies import PolicySource, RunSpec, resolve_policy
from mg_envs.evaluation.registry import (
    PolicyRequest, ReportRequest, installed_policies, installed_reports, policy_descriptions, policy_factory,
)

__all__ = ["EvaluationError", "PolicyRequest", "PolicySource", "ReportRequest", "RunSpec", "UsageError",
           "installed_policies", "installed_reports", "json_safe", "policy_descriptions", "policy_factory",
           "resolve_policy", "trajectory_columns", "write_json", "write_signals"]

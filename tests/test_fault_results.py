"""The fault results skip a policy only when an optional extra is missing, and compare exchange.

Any other failure of a policy (a bad checkpoint, a bug, an import of a module that is not an
optional extra) propagates with its message instead of turning into "skipped".
"""

from __future__ import annotations

import pytest

import baselines.reports.faults as fr
import mg_envs.evaluation
from mg_envs.evaluation import EvaluationError
from mg_envs.evaluation import policies as evaluation_policies


class _Source:
    def __init__(self, fail: BaseException | None):
        self.fail = fail

    def make(self, run):
        if self.fail is not None:
            raise self.fail
        return object()


def _resolving_to(monkeypatch, fail):
    monkeypatch.setattr(mg_envs.evaluation, "resolve_policy", lambda spec, *a, **k: _Source(fail))


def _missing(module: str, wrap: bool = False) -> BaseException:
    exc = ModuleNotFoundError(f"No module named {module!r}", name=module)
    if not wrap:
        return exc
    try:
        try:
            raise exc
        except ImportError as inner:
            raise ImportError("loading RL checkpoints needs the rl extra: pip install 'mg-envs[rl]'") from inner
    except ImportError as outer:
        return outer


@pytest.mark.parametrize(("module", "wrap", "extra"), [("torch", False, "rl"), ("stable_baselines3", True, "rl"),
                                                       ("casadi", False, "nmpc"), ("ray.rllib", False, "rllib")])
def test_a_missing_optional_extra_skips_the_policy_and_says_which(monkeypatch, module, wrap, extra):
    _resolving_to(monkeypatch, _missing(module, wrap))
    src, why = fr.policy_source("ppo-shared", "paper")
    assert src is None
    assert why == f"the {extra} extra is not installed ({module.split('.')[0]} cannot be imported)"


@pytest.mark.parametrize("fail", [ValueError("checkpoint x.zip: the actor has 7 inputs, expected 14"),
                                  RuntimeError("a bug in the factory"),
                                  ModuleNotFoundError("No module named 'baselines.gone'", name="baselines.gone"),
                                  ImportError("cannot import name 'x' from 'numpy'", name="numpy")])
def test_any_other_failure_propagates_with_its_message(monkeypatch, fail):
    _resolving_to(monkeypatch, fail)
    with pytest.raises(type(fail), match=str(fail).replace("(", r"\(").replace(")", r"\)")):
        fr.policy_source("ppo-shared", "paper")


def test_a_registered_policy_whose_module_needs_a_missing_extra_is_skipped(monkeypatch):
    """Through the registry: its ImportError arrives as an EvaluationError, its cause kept."""

    class EntryPoint:
        name, value = "needs-casadi", "somewhere:make"

        def load(self):
            raise ModuleNotFoundError("No module named 'casadi'", name="casadi")

    monkeypatch.setattr(evaluation_policies, "installed_policies", lambda: {"needs-casadi": EntryPoint()})
    with pytest.raises(EvaluationError, match=r"policy needs-casadi: somewhere:make cannot be imported"):
        evaluation_policies.resolve_policy("needs-casadi")
    assert fr.policy_source("needs-casadi", "paper") == (
        None, "the nmpc extra is not installed (casadi cannot be imported)")


def test_a_real_policy_resolves_and_is_not_skipped():
    src, why = fr.policy_source("koopman-dmpc-exchange", "paper")
    assert why is None and src.make is not None


def test_the_exchange_table_sets_koopman_dmpc_exchange_beside_koopman_dmpc():
    def row(cost, lv, cycle):
        return {"episode_cost": cost, "consensus_err_rms_v": lv, "cycle_time_per_inverter_us_median": cycle}

    table = {"load_step": {"koopman-dmpc": row(4.0, 0.04, 25.0), "koopman-dmpc-exchange": row(3.0, 0.025, 120.0)},
             "faults/packet_drop": {"koopman-dmpc": row(2.0, 0.05, 24.0), "koopman-dmpc-exchange": row(2.5, 0.04, 130.0)},
             "faults/noise": {"koopman-dmpc": row(9.0, 0.1, 25.0), "koopman-dmpc-exchange": row(8.0, 0.1, 125.0)}}
    lines = fr.exchange_table(table)
    assert lines[-2:] == ["| load_step | 4 | 3 | -25 | 0.04 / 0.025 | 25 / 120 |",
                          "| packet_drop | 2 | 2.5 | +25 | 0.05 / 0.04 | 24 / 130 |"]  # noise: not a channel fault
    assert fr.exchange_table({"load_step": {"droop": row(1.0, 0.0, 1.0)}}) == []

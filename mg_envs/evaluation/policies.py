"""A POLICY argument of ``mg-eval`` to a policy: a registered name, a checkpoint or ``module:object``.

* a name registered under the entry-point group ``mg_envs.policies`` (``mg-eval list`` shows
  them): the factory is called with a :class:`~mg_envs.evaluation.registry.PolicyRequest` per run;
* an existing file (or folder): the loaders of group ``mg_envs.checkpoint_loaders`` are tried in
  turn (folders only by loaders with ``loads_folders = True``);
* ``module:object``: a policy, or a class or function called with no arguments that returns one.

Everything is found through entry points or imports by name, so mg_envs imports no policy
package (the ``agents`` loaders are the ones that import torch).
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mg_envs.errors import did_you_mean
from mg_envs.evaluation.output import EvaluationError, UsageError, one_line
from mg_envs.evaluation.registry import PolicyRequest, installed_checkpoint_loaders, installed_policies
from mg_envs.scenarios.scenario import Scenario
from mg_envs.scenarios.shipped import scenario_path

RL_EXTRA_HINT = "pip install 'mg-envs[rl]'"
RLLIB_EXTRA_HINT = "pip install 'mg-envs[rllib]'"
CHECKPOINT_SUFFIXES = (".zip", ".pt", ".pth", ".pkl", ".ckpt")


def safe_name(text: str) -> str:
    """``text`` as a file-name part: runs of other characters than ``A-Za-z0-9._+-`` become ``_``."""
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", str(text)).strip("_") or "policy"


def scenario_labels(scenarios: Sequence[Scenario], sources: Sequence[str]) -> list[str]:
    """A unique label per scenario: its name, or ``name-<hash>`` where several share a name.

    ``sources[i]`` is where scenario i came from (its resolved file path). Scenarios of the same
    name from different files are all kept: each but a shipped one (a file inside mg_envs) is
    labelled ``name-`` plus the first 8 hex digits of the SHA-1 of its path, so no two runs share
    a table row or a file. The same file given twice is a UsageError.
    """
    seen: dict[str, str] = {}
    for sc, src in zip(scenarios, sources):
        if src in seen:
            raise UsageError(f"--scenario names {seen[src]!r} twice ({src}); give each scenario once")
        seen[src] = sc.name
    counts: dict[str, int] = {}
    for sc in scenarios:
        counts[sc.name] = counts.get(sc.name, 0) + 1
    package = Path(scenario_path("load_step")).resolve().parent.parent
    labels = []
    for sc, src in zip(scenarios, sources):
        shipped = Path(src).is_relative_to(package) if os.path.isabs(src) else False
        if counts[sc.name] == 1 or shipped:
            labels.append(sc.name)
        else:
            labels.append(f"{sc.name}-{hashlib.sha1(src.encode()).hexdigest()[:8]}")
    return labels


@dataclass(frozen=True)
class RunSpec:
    """One episode to run: scenario x preset x seed, with the shared options.

    ``scenario_label`` keys the run in tables and file names (see :func:`scenario_labels`);
    None means the scenario's name.
    """

    scenario: Scenario
    preset: str
    seed: int
    physics: str = "phasor"
    max_cycles: int | None = None
    horizon: int | None = None
    grid: str | None = None
    scenario_label: str | None = None
    #: the control task (None: the scenario's, else the voltage task; ``mg-eval --task``)
    task: str | None = None

    @property
    def label(self) -> str:
        return self.scenario_label or self.scenario.name

    @property
    def key(self) -> str:
        where = "" if self.grid is None else f"{self.grid}/"
        return f"{where}{self.label}/{self.preset}/seed{self.seed}"

    @property
    def stem(self) -> str:
        where = "" if self.grid is None else f"{safe_name(self.grid)}_"
        return f"{where}{safe_name(self.label)}_{self.preset}_seed{self.seed}"

    def request(self, name: str, shared: dict, log: Callable[[str], None]) -> PolicyRequest:
        """The :class:`PolicyRequest` of this run for the policy registered as ``name``."""
        return PolicyRequest(name=name, preset=self.preset, physics=self.physics,
                             control_period_s=float(self.scenario.control_period_s), grid=self.grid,
                             controller=self.scenario.controller or {}, horizon=self.horizon,
                             shared=shared, log=log)


@dataclass
class PolicySource:
    """A resolved POLICY argument: ``make(run)`` returns the policy object for one run."""

    spec: str
    label: str
    make: Callable[[RunSpec], Any]
    uses_horizon: bool = False


def is_policy(obj) -> bool:
    """Whether ``obj`` has callable ``reset`` and ``act`` (the :class:`mg_envs.policy.Policy` protocol)."""
    return callable(getattr(obj, "reset", None)) and callable(getattr(obj, "act", None))


def _label(policy, fallback: str) -> str:
    name = getattr(policy, "name", None)
    return name if isinstance(name, str) and name else fallback


def _registered_source(spec: str, ep, shared: dict, log: Callable[[str], None]) -> PolicySource:
    try:
        factory = ep.load()
    except ImportError as exc:
        raise EvaluationError(f"policy {spec}: {ep.value} cannot be imported: {one_line(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - a third-party plugin may fail in any way
        raise EvaluationError(f"policy {spec}: loading {ep.value} failed: {type(exc).__name__}: "
                              f"{one_line(exc)}") from None
    if not callable(factory):
        raise EvaluationError(f"policy {spec}: the entry point {ep.value} is a {type(factory).__name__}, "
                              "not a factory called with a PolicyRequest")

    def make(run: RunSpec):
        policy = factory(run.request(spec, shared, log))
        if not is_policy(policy):
            raise EvaluationError(f"policy {spec}: {ep.value} returned {type(policy).__name__}, which has no "
                                  "reset(context) / act(observations)")
        return policy

    return PolicySource(spec, spec, make, uses_horizon=bool(getattr(factory, "uses_horizon", False)))


def _loader(ep):
    try:
        return ep.load()
    except Exception as exc:  # noqa: BLE001 - a broken optional plugin must not break the others
        reason = one_line(exc)

        def load(path):
            raise ImportError(f"the checkpoint loader {ep.value} cannot be imported ({reason})")

        return load


def _checkpoint_source(spec: str, path: Path) -> PolicySource:
    loaders = {name: _loader(ep) for name, ep in installed_checkpoint_loaders().items()}
    if not loaders:
        raise EvaluationError(f"policy {spec}: no checkpoint loader is installed; the agents package provides "
                              f"one (with torch and stable-baselines3): {RL_EXTRA_HINT}")
    if path.is_dir():
        loaders = {n: f for n, f in loaders.items() if getattr(f, "loads_folders", False)}
        if not loaders:
            raise UsageError(f"policy {spec!r} is a folder and no installed checkpoint loader reads folders "
                             f"(RLlib checkpoints need {RLLIB_EXTRA_HINT}); pass a checkpoint file")
    errors = []
    policy = None
    for name, load_policy in loaders.items():
        try:
            policy = load_policy(path)
            break
        except ImportError as exc:
            hint = "" if "pip install" in str(exc) else f"; install the rl extra: {RL_EXTRA_HINT}"
            errors.append(f"{name}: {one_line(exc)}{hint}")
        except Exception as exc:  # noqa: BLE001 - any failure of a third-party loader is a bad file
            errors.append(f"{name}: {one_line(exc) or type(exc).__name__}")
    if policy is None:
        raise EvaluationError(f"cannot load checkpoint {spec}: " + "; ".join(errors))
    if not is_policy(policy):
        raise EvaluationError(f"checkpoint {spec}: the {name} loader returned {type(policy).__name__}, which has "
                              "no reset(context) / act(observations)")
    return PolicySource(spec, _label(policy, path.stem), lambda run: policy)


def _module_object_source(spec: str) -> PolicySource:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise UsageError(f"policy {spec!r}: expected module:object, e.g. mypackage.policies:MyPolicy")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise UsageError(f"policy {spec!r}: no module named {module_name!r}; is its folder on "
                             "PYTHONPATH (or is it installed)?") from None
        raise EvaluationError(f"policy {spec!r}: importing {module_name} failed: {one_line(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - the user's module may fail in any way
        raise EvaluationError(f"policy {spec!r}: importing {module_name} failed: {type(exc).__name__}: "
                              f"{one_line(exc)}") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            names = [n for n in dir(obj) if not n.startswith("_")]
            raise UsageError(f"policy {spec!r}: {module_name} has no attribute {part!r}{did_you_mean(part, names)}")
        obj = getattr(obj, part)
    if not inspect.isclass(obj) and is_policy(obj):
        policy = obj
    elif callable(obj):
        try:
            policy = obj()
        except Exception as exc:  # noqa: BLE001
            raise EvaluationError(f"policy {spec!r}: calling {attr}() with no arguments failed: "
                                  f"{type(exc).__name__}: {one_line(exc)}") from None
    else:
        raise UsageError(f"policy {spec!r}: {attr} is a {type(obj).__name__}, not a policy, class or function")
    if not is_policy(policy):
        raise UsageError(f"policy {spec!r}: {type(policy).__name__} is not a policy; it needs methods "
                         "reset(context) and act(observations) (see mg_envs.policy.Policy)")
    return PolicySource(spec, _label(policy, attr.split(".")[-1]), lambda run: policy)


def resolve_policy(spec: str, shared: dict | None = None,
                   log: Callable[[str], None] = lambda msg: None) -> PolicySource:
    """Turn a POLICY argument into a :class:`PolicySource`; raises UsageError / EvaluationError.

    ``shared`` is the dict the command's requests share (:attr:`PolicyRequest.shared`).
    """
    shared = {} if shared is None else shared
    registered = installed_policies()
    if spec in registered:
        return _registered_source(spec, registered[spec], shared, log)
    path = Path(spec)
    if path.is_file() or path.is_dir():
        return _checkpoint_source(spec, path)
    if ":" in spec:
        return _module_object_source(spec)
    if os.sep in spec or "/" in spec or path.suffix in CHECKPOINT_SUFFIXES:
        raise UsageError(f"checkpoint file {spec} does not exist")
    names = list(registered)
    known = ", ".join(names) if names else "none installed"
    raise UsageError(f"unknown policy {spec!r}{did_you_mean(spec, names)}; expected an installed policy "
                     f"({known}; mg-eval list describes them), a checkpoint file or module:object")


def unique_labels(sources: list[PolicySource]) -> None:
    """Make the labels of ``sources`` unique in place: a repeated label gets ``-2``, ``-3``..."""
    seen: dict[str, int] = {}
    for src in sources:
        n = seen.get(src.label, 0)
        seen[src.label] = n + 1
        if n:
            src.label = f"{src.label}-{n + 1}"

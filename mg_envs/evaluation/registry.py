"""Named policies and reports from any installed package, found through entry points.

As Gymnasium finds an environment by id, ``mg-eval`` finds a policy by name: a package declares

.. code-block:: toml

    [project.entry-points."mg_envs.policies"]
    my-policy = "my_package.policies:make_my_policy"

and ``mg-eval run my-policy`` calls ``make_my_policy(request)`` with a :class:`PolicyRequest`
for every run; it returns an object with ``reset(context)`` and ``act(observations)``
(:class:`mg_envs.policy.Policy`). The factory's ``description`` attribute (or the first line of
its docstring) is what ``mg-eval list`` shows; ``uses_horizon = True`` says it takes ``--horizon``
(:func:`policy_factory` sets both). Entry points are loaded by name when used, so importing
mg_envs imports no policy package.

Groups:

* ``mg_envs.policies``: named policy factories (above);
* ``mg_envs.checkpoint_loaders``: ``load(path) -> Policy`` for checkpoint files (or folders, when
  the loader has ``loads_folders = True``);
* ``mg_envs.reports``: ``report(request: ReportRequest) -> Path`` for ``mg-eval reproduce NAME``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from types import MappingProxyType
from typing import Any

POLICY_GROUP = "mg_envs.policies"
CHECKPOINT_GROUP = "mg_envs.checkpoint_loaders"
REPORT_GROUP = "mg_envs.reports"


def _silent(message: str) -> None:
    return None


def _frozen(value):
    """A read-only deep copy of a JSON-like value: mappings -> MappingProxyType, lists -> tuples."""
    if isinstance(value, Mapping):
        return MappingProxyType({str(k): _frozen(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    return value


@dataclass(frozen=True)
class PolicyRequest:
    """What a policy factory is given to build the policy of one run.

    Static facts only, like :class:`mg_envs.policy.PolicyContext`: neither the scenario's name
    nor the episode's seed (with them a factory could build a twin env and read the episode's
    events), nor anything that leads to the env. Two runs of the same grid, preset, physics,
    control period and controller block get equal requests.

    Attributes:
        name: the name the policy was asked for (the entry point's name).
        grid: the ``--grid`` argument (a shipped or synthetic grid name, or a grid file), None for
            the paper's grid.
        preset: the parameter preset's name (``paper``, ``stressed`` or the grid's own).
        physics: the plant model, ``"phasor"`` or ``"paper"``.
        control_period_s: the scenario's control period T_s (s).
        controller: the scenario's ``controller`` block (horizon, weights, voltage box), a
            read-only copy (the controller also finds it in its ``PolicyContext``).
        horizon: ``--horizon`` (control steps), None when not given.
        shared: one dict per ``mg-eval`` command, shared by every run's request: a factory may keep
            expensive things there (fitted models, a loaded checkpoint) under keys of its own.
        log: prints a note for the user (silent under ``--quiet``).
    """

    name: str
    preset: str = "paper"
    physics: str = "phasor"
    control_period_s: float = 0.1
    grid: str | None = None
    controller: Mapping[str, Any] = field(default_factory=dict, hash=False)
    horizon: int | None = None
    shared: dict = field(default_factory=dict, compare=False, repr=False)
    log: Callable[[str], None] = field(default=_silent, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "controller", _frozen(self.controller))


@dataclass(frozen=True)
class ReportRequest:
    """What a report plugin (group ``mg_envs.reports``) is given by ``mg-eval reproduce``.

    ``out`` is the output folder (created and writable), ``report`` where the Markdown report goes
    (None: the plugin's default inside ``out``); ``plots=False`` asks for no figures (and no
    matplotlib); ``quick`` the same code path on less data (for tests).
    """

    out: Path
    preset: str = "paper"
    physics: str = "phasor"
    seed: int = 0
    quick: bool = False
    plots: bool = True
    report: Path | None = None
    progress: bool = True
    log: Callable[[str], None] = field(default=_silent, compare=False, repr=False)


def policy_factory(description: str, *, uses_horizon: bool = False):
    """Decorator marking ``factory(request) -> Policy`` with its one-line description for
    ``mg-eval list`` and whether it takes ``--horizon``."""
    if not isinstance(description, str) or not description.strip() or "\n" in description:
        raise ValueError(f"description={description!r}; expected one line of text")

    def mark(factory):
        factory.description = description
        factory.uses_horizon = bool(uses_horizon)
        return factory

    return mark


def _entry_points(group: str) -> dict[str, metadata.EntryPoint]:
    found: dict[str, metadata.EntryPoint] = {}
    for ep in metadata.entry_points(group=group):
        found.setdefault(ep.name, ep)  # the first distribution on sys.path wins, as for imports
    return dict(sorted(found.items()))


def installed_policies() -> dict[str, metadata.EntryPoint]:
    """Entry points of group ``mg_envs.policies`` by name (not loaded)."""
    return _entry_points(POLICY_GROUP)


def installed_reports() -> dict[str, metadata.EntryPoint]:
    """Entry points of group ``mg_envs.reports`` by name (not loaded)."""
    return _entry_points(REPORT_GROUP)


def installed_checkpoint_loaders() -> dict[str, metadata.EntryPoint]:
    """Entry points of group ``mg_envs.checkpoint_loaders`` by name (not loaded)."""
    return _entry_points(CHECKPOINT_GROUP)


def describe(obj) -> str:
    """The one-line description of a factory: its ``description``, else its docstring's first line."""
    text = getattr(obj, "description", None)
    if not isinstance(text, str) or not text.strip():
        doc = getattr(obj, "__doc__", None) or ""
        text = doc.strip().splitlines()[0] if doc.strip() else ""
    return " ".join(text.split())


def policy_descriptions() -> dict[str, str]:
    """Every installed policy name with its one-line description (a broken plugin says why)."""
    out = {}
    for name, ep in installed_policies().items():
        try:
            out[name] = describe(ep.load()) or f"({ep.value})"
        except Exception as exc:  # noqa: BLE001 - a broken third-party plugin must not break the listing
            out[name] = f"cannot be loaded from {ep.value}: {type(exc).__name__}: {' '.join(str(exc).split())}"
    return out

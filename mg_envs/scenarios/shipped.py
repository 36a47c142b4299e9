"""The shipped scenario files: found by name, never by path, and read with :func:`load_scenario`.

The shipped files live in ``mg_envs/data/scenarios/``; copy one, edit it and pass its path as
``scenario=``. A scenario may name the grid it is written for (``"grid": "ieee33"``); it is then
an error to run it on another grid. Scenarios of a shipped grid live in
``mg_envs/data/scenarios/<grid>/`` and are found by their short name when the grid is given
(``load_scenario("load_step", grid)``, ``parallel_env(grid="ieee33", scenario="load_step")``) or
by ``"<grid>/<name>"``; the files directly in ``mg_envs/data/scenarios/`` are the paper grid's
and the grid-generic ones (the random splits, identification). Fault scenarios sit in a
``faults/`` subfolder of either and are named ``faults/<name>`` (``faults/trip``); every shipped
grid has ``load_step``, ``line_switch``, ``comm_change``, the random splits and the fault
scenarios (the other grids' fault files are written by :mod:`mg_envs.scenarios.fault_files`).

Names are never paths: a name is looked up among the files the package ships (a grid's name
only picks a shipped grid's folder, any other grid gets the generic scenarios), and a string
is read as a file only when it ends with ``.json`` or names an existing file and is no
shipped name. Your own scenario is a file: copy a shipped one, edit it and pass its path.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from mg_envs import validate as check
from mg_envs.errors import ScenarioError, did_you_mean
from mg_envs.grids.grid_io import shipped_grids
from mg_envs.scenarios.reader import scenario_from_dict
from mg_envs.scenarios.scenario import Scenario


#: Aliases: ``random`` is the training split.
ALIASES = {"random": "random_train"}
#: The subfolder of fault scenarios (at the top and in each grid's folder): names ``faults/<stem>``.
FAULTS = "faults"


def _scenario_dir():
    return resources.files("mg_envs") / "data" / "scenarios"


def _json_files(folder, prefix: str = "") -> dict[str, Any]:
    """``{prefix + stem: file}`` of the ``*.json`` files in ``folder`` and, as ``faults/<stem>``,
    in its ``faults`` subfolder."""
    out = {}
    for sub, pre in ((folder, prefix), (folder / FAULTS, f"{prefix}{FAULTS}/")):
        if sub.is_dir():
            out.update({pre + f.name[:-5]: f for f in sub.iterdir() if f.is_file() and f.name.endswith(".json")})
    return out


@lru_cache(maxsize=1)
def _catalog() -> dict[str | None, dict[str, Any]]:
    """Every shipped scenario file by key: ``None`` for the files at the top (the paper grid's and
    the grid-generic ones), a shipped grid's name for its own folder. Built once from the package's
    own folder; a lookup is a dict lookup on these keys, so no name ever becomes a path."""
    root = _scenario_dir()
    catalog: dict[str | None, dict[str, Any]] = {None: _json_files(root)}
    for grid in shipped_grids():
        catalog[grid] = _json_files(root / grid) if (root / grid).is_dir() else {}
    return catalog


@lru_cache(maxsize=256)
def _written_for(name: str) -> str | None:
    """The ``grid`` field of a top-level shipped scenario file (None: grid-generic)."""
    return json.loads(_catalog()[None][name].read_text()).get("grid")


def _grid_key(grid) -> str | None:
    """The catalog key of ``grid`` (a Grid or a name): its name when that is a shipped grid's, else None.

    A name is only ever compared with the shipped grids' names, never used as a folder.
    """
    if grid is None:
        return None
    name = getattr(grid, "name", grid)
    return name if isinstance(name, str) and name in _catalog() else None


def _grid_label(grid) -> str | None:
    if grid is None:
        return None
    name = getattr(grid, "name", grid)
    return name if isinstance(name, str) else repr(name)


def _runs_on(name: str, grid) -> bool:
    """Whether the top-level file ``name`` runs on ``grid``: generic, or written for it (the paper
    grid when ``grid`` is None)."""
    written = _written_for(name)
    if written is None:
        return True
    label = _grid_label(grid)
    return written == (label if label is not None else "ieee14_paper")


def shipped_scenarios(grid=None) -> list[str]:
    """Names of the shipped scenarios, fault scenarios (``faults/...``) included: without ``grid``
    the files at the top of the scenario folder (the paper grid's and the grid-generic ones); with
    a grid (or its name) those that run on it: a shipped grid's own and the generic ones, for
    any other grid the generic ones."""
    top = _catalog()[None]
    if grid is None:
        return sorted(top)
    key = _grid_key(grid)
    own = set(_catalog()[key]) if key is not None else set()
    return sorted(own | {s for s in top if _runs_on(s, grid)})


def _available(grid) -> list[str]:
    return shipped_scenarios(grid) + list(ALIASES)


def scenario_path(name: str, grid=None) -> Path:
    """Path of a shipped scenario file (to copy and edit): ``name``, ``"<grid>/<name>"`` (a shipped
    grid's own file), or the grid's own file of that name when ``grid`` (a Grid or its name) is given.

    Names are keys of the package's own scenario folder, never paths: an unknown one is a
    :class:`ScenarioError` listing what the grid has.
    """
    if not isinstance(name, str):
        raise ScenarioError(f"scenario name {name!r}; expected a string such as 'load_step'")
    name = ALIASES.get(name, name)
    catalog = _catalog()
    head, _, rest = name.partition("/")
    if rest and head in catalog:  # "<grid>/<name>": the shipped grid's scenario of that name
        return scenario_path(rest, head)
    key = _grid_key(grid)
    if key is not None and name in catalog[key]:
        return Path(str(catalog[key][name]))
    label = _grid_label(grid)
    where = "" if grid is None else f" (on grid {label!r})"
    if name in catalog[None]:
        if _runs_on(name, grid):
            return Path(str(catalog[None][name]))
        raise ScenarioError(
            f"scenario {name!r} is written for grid {_written_for(name)!r}; grid {label!r} has no "
            f"scenario of that name; its scenarios are {_available(grid)}"
        )
    shown = name if len(name) <= 80 else name[:77] + "..."
    raise ScenarioError(
        f"unknown scenario {shown!r}{did_you_mean(name, _available(grid))}; shipped scenarios are "
        f"{_available(grid)}{where}, or pass a path to a JSON file"
    )


def _is_file(text: str) -> bool:
    """Whether ``text`` names an existing file (False for names the OS refuses, e.g. too long)."""
    try:
        return Path(text).is_file()
    except (OSError, ValueError):
        return False


def is_file_argument(scenario: "str | Path", grid=None) -> bool:
    """Whether :func:`load_scenario` reads ``scenario`` as a file: a :class:`~pathlib.Path`, or a
    string that is no shipped name (on ``grid``) and ends with ``.json`` or names an existing file."""
    if isinstance(scenario, Path):
        return True
    text = str(scenario)
    if ALIASES.get(text, text) in _available(grid):
        return False
    return text.endswith(".json") or _is_file(text)


def load_scenario(scenario: "str | Path | Scenario | dict", grid=None) -> Scenario:
    """A :class:`Scenario` from a shipped name, a JSON file path, a dict, or as given.

    A string is a shipped name unless it ends with ``.json`` or names an existing file (a
    :class:`~pathlib.Path` is always a file). With ``grid`` (a Grid or its name) a short name
    finds the grid's own scenario first (see the module docstring).
    """
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return scenario_from_dict(scenario)
    if not isinstance(scenario, (str, Path)):
        raise ScenarioError(f"scenario={scenario!r}; expected a shipped scenario name, a path to a JSON file, "
                            "a dict or a Scenario")
    text = str(scenario)
    if is_file_argument(scenario, grid):
        path = Path(text)
        try:
            data = check.read_json(path, "scenario file", ScenarioError)
        except OSError as exc:  # e.g. a name longer than the file system allows
            raise ScenarioError(f"scenario file {text[:80]!r}{'...' if len(text) > 80 else ''}: "
                                f"{exc.strerror or exc}; expected a readable JSON file") from None
        return scenario_from_dict(data, source=f"scenario file {path}")
    path = scenario_path(text, grid)
    return scenario_from_dict(json.loads(path.read_text()), source=f"scenario file {path.name}")

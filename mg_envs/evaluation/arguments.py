"""The arguments of ``mg-eval``, checked before anything runs: a bad one is a :class:`UsageError`.

Grids, scenarios (by name or file, each checked against the grid and the presets), presets,
and the argparse types of the numeric options (seeds, counts, the horizon). Every error names
the argument, the value and what was expected (unknown names with "did you mean").
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from mg_envs.errors import GridError, PresetError, ScenarioError, did_you_mean
from mg_envs.evaluation.output import UsageError, one_line
from mg_envs.evaluation.policies import scenario_labels
from mg_envs.grids.grid_io import load_grid
from mg_envs.grids.presets import get_preset
from mg_envs.scenarios.reader import MAX_HORIZON
from mg_envs.scenarios.scenario import Scenario
from mg_envs.scenarios.schedule import compile_scenario
from mg_envs.scenarios.shipped import is_file_argument, load_scenario, scenario_path

#: The package's presets that ``--preset`` takes on the paper grid (another grid takes its own).
PRESET_NAMES = ("paper", "stressed")


def grid_argument(name: str | None):
    """The Grid of ``--grid`` (None: the paper grid, left as None), or UsageError."""
    if name is None:
        return None
    try:
        return load_grid(name)
    except GridError as exc:
        raise UsageError(one_line(exc)) from None


def scenario_source(name: str, grid) -> str:
    """Where scenario argument ``name`` is read from: its resolved file path (or the name itself)."""
    if is_file_argument(name, grid):
        return str(Path(name).resolve())
    try:
        return str(Path(scenario_path(name, grid)).resolve())
    except (ScenarioError, OSError, ValueError):
        return name


def validate_scenarios(names: Sequence[str], grid=None,
                        presets: Sequence[str] = ()) -> tuple[list[Scenario], list[str]]:
    """Scenarios by name or file (on ``grid`` its own first, each checked against it) and their labels."""
    out = []
    for name in names:
        try:
            sc = load_scenario(name, grid)
            if grid is not None:
                for preset in presets:
                    compile_scenario(sc, grid, get_preset(preset, grid))
        except ScenarioError as exc:
            raise UsageError(one_line(exc) if grid is None else f"--grid {grid.name}: {one_line(exc)}") from None
        out.append(sc)
    return out, scenario_labels(out, [scenario_source(n, grid) for n in names])


def validate_presets(names: Sequence[str] | None, grid=None) -> list[str]:
    """Preset names (None: ``paper``, or the default preset of ``grid``), or UsageError."""
    if grid is not None:
        out = []
        for name in names or [None]:
            try:
                out.append(get_preset(name, grid).name)
            except PresetError as exc:
                raise UsageError(one_line(exc)) from None
        return out
    names = ["paper"] if names is None else names
    for name in names:
        if name not in PRESET_NAMES:
            raise UsageError(f"unknown preset {name!r}{did_you_mean(name, PRESET_NAMES)}; expected one of "
                             f"{', '.join(PRESET_NAMES)}")
        try:
            get_preset(name)
        except PresetError as exc:
            raise UsageError(one_line(exc)) from None
    return list(names)


def int_at_least(text: str, low: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} >= {low} but got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected {what} >= {low} but got {value}")
    return value


def positive_int(text: str) -> int:
    return int_at_least(text, 1, "an integer")


def seed_argument(text: str) -> int:
    return int_at_least(text, 0, "an integer seed")


def horizon_argument(text: str) -> int:
    value = int_at_least(text, 1, "an integer")
    if value > MAX_HORIZON:
        raise argparse.ArgumentTypeError(f"expected a horizon of at most {MAX_HORIZON} control steps but got {value}")
    return value

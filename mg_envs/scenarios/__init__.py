"""mg_envs.scenarios: scenarios, faults and their randomisation as data, compiled into schedules.

One job: what happens to a grid during an episode, as data. The scenario dataclasses
(:mod:`~mg_envs.scenarios.scenario`), the reader of scenario files (:mod:`~mg_envs.scenarios.reader`),
the shipped files by name (:mod:`~mg_envs.scenarios.shipped`), fault specs and fault events
(:mod:`~mg_envs.scenarios.faults`), the scenario compiled against a grid and a preset into an
initial network configuration and a table of events (:mod:`~mg_envs.scenarios.schedule`), the
random draws of a randomized scenario (:mod:`~mg_envs.scenarios.sampling`) and the writer of the
shipped grids' fault files (:mod:`~mg_envs.scenarios.fault_files`, ``python -m
mg_envs.scenarios.fault_files``).

May import: :mod:`mg_envs.grids`, :mod:`mg_envs.errors`, :mod:`mg_envs.validate` and its own
modules; never the simulator, an env face, a policy or the evaluation (checked by
``tests/test_layers.py``). This package face hands on the names users import
(``from mg_envs.scenarios import load_scenario, Scenario``).
"""

from mg_envs.scenarios.faults import FAULT_EVENT_KINDS, FaultSpec, NoiseSpec, RandomFaults
from mg_envs.scenarios.reader import CONTROLLER_KEYS, MAX_HORIZON, scenario_from_dict
from mg_envs.scenarios.scenario import (
    EVENT_KINDS, LEVEL_WORDS, SCENARIO_FORMAT_VERSION, VOLTAGE_KINDS, Event, Excitation, LoadLevel, RandomSpec,
    Scenario,
)
from mg_envs.scenarios.shipped import ALIASES, FAULTS, is_file_argument, load_scenario, scenario_path, shipped_scenarios

__all__ = [
    "ALIASES", "CONTROLLER_KEYS", "EVENT_KINDS", "FAULTS", "FAULT_EVENT_KINDS", "LEVEL_WORDS", "MAX_HORIZON",
    "SCENARIO_FORMAT_VERSION", "VOLTAGE_KINDS", "Event", "Excitation", "FaultSpec", "LoadLevel", "NoiseSpec",
    "RandomFaults", "RandomSpec", "Scenario", "is_file_argument", "load_scenario", "scenario_from_dict",
    "scenario_path", "shipped_scenarios",
]

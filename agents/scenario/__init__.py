"""Scenario files (TOML) loaded into frozen, validated dataclasses.

``model``: the dataclasses; ``limits``: the resource limits; ``table``: the TOML table reader and number checks;
``parse``: the rules (``parse_scenario``); ``load``: files and built-in names (``load_scenario``).
"""

from agents.scenario.load import BUILTIN_SCENARIO_DIR, builtin_scenarios, load_scenario, resolve_scenario
from agents.scenario.model import (
    LEADER_ID,
    VEHICLE_KINDS,
    VEHICLE_PROFILES,
    AgentSpec,
    Edge,
    InsiderOptions,
    MpcOptions,
    NetworkFault,
    Scenario,
    Timing,
    WeightFault,
)
from agents.scenario.parse import parse_scenario

__all__ = [
    "BUILTIN_SCENARIO_DIR", "LEADER_ID", "VEHICLE_KINDS", "VEHICLE_PROFILES", "AgentSpec", "Edge", "InsiderOptions",
    "MpcOptions", "NetworkFault", "Scenario", "Timing", "WeightFault", "builtin_scenarios", "load_scenario",
    "parse_scenario", "resolve_scenario",
]

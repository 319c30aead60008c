"""Scenario schema, presets and loading."""

from diffdrive.scenario.loader import (
    ScenarioError,
    load_scenario,
    preset_names,
    preset_text,
    validate,
)
from diffdrive.scenario.schema import Scenario, theory_warnings

__all__ = [
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "preset_names",
    "preset_text",
    "theory_warnings",
    "validate",
]

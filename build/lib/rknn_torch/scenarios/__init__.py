"""Scenarios: references, cases and the paper's eight experiments as plain objects."""

from .cases import Case, ParameterLaw, SinusoidalLaw
from .presets import PAPER, Scenario, paper, plant_scenarios
from .references import Constant, Sinusoid, Staircase, make_reference

__all__ = [
    "PAPER",
    "Case",
    "Constant",
    "ParameterLaw",
    "Scenario",
    "Sinusoid",
    "SinusoidalLaw",
    "Staircase",
    "make_reference",
    "paper",
    "plant_scenarios",
]

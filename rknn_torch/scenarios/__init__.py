"""Scenarios: references and cases."""

from .cases import Case, SinusoidalLaw
from .references import Constant, Sinusoid, Staircase, make_reference

__all__ = ["Case", "Constant", "Sinusoid", "SinusoidalLaw", "Staircase", "make_reference"]

"""The simulation harness: a simulated true plant, noise, faults, guard, recording and timing
around any :class:`~rknn_torch.control.Controller`."""

from __future__ import annotations

from .faults import Fault, FaultSchedule
from .harness import Simulation
from .metrics import compute_metrics, flatten_metrics
from .simulator import PlantSimulator
from .trajectory import Trajectory, slice_trajectory

__all__ = [
    "Fault",
    "FaultSchedule",
    "PlantSimulator",
    "Simulation",
    "Trajectory",
    "compute_metrics",
    "flatten_metrics",
    "slice_trajectory",
]

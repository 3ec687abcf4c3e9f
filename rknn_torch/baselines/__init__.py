"""Baseline controllers, each a :class:`~rknn_torch.control.Controller` like the RK-NN controller.

- :class:`NMPCController` (``nmpc_rk``): the RK model, RK-EKF and estimator of the RK-NN
  controller, with the control found by the second-order step on u alone (Iplikci's NMPC, the
  paper's ref. [39]).
- :class:`PIDController` (``pid``): decentralised incremental PID per output, anti-windup.
- ``DoMPCController`` (``dompc``, :mod:`rknn_torch.baselines.dompc`): a perfect-model NMPC with
  do-mpc (CasADi/IPOPT) as an upper reference; needs the optional extra ``compare``.

The simulation harness (:class:`~rknn_torch.sim.Simulation`) drives each of them exactly as it
drives the RK-NN controller; ``scripts/compare.py`` runs them side by side.
"""

from __future__ import annotations

import importlib.util

from .nmpc_rk import NMPCConfig, NMPCController
from .pid import PIDConfig, PIDController

CONTROLLERS = ("rknn", "nmpc_rk", "pid", "dompc")
"""Every controller the comparison knows; ``dompc`` needs the ``compare`` extra."""


def dompc_available() -> bool:
    """True when do-mpc and CasADi are importable (the optional ``compare`` extra)."""
    return all(importlib.util.find_spec(m) is not None for m in ("do_mpc", "casadi"))


def available_controllers() -> tuple[str, ...]:
    """:data:`CONTROLLERS` less ``dompc`` when the extra is not installed."""
    return tuple(c for c in CONTROLLERS if c != "dompc" or dompc_available())


def baseline_metrics(metrics: dict) -> dict:
    """Drop the δu duty share from a baseline's metrics: it has no network to share the control with."""
    for entry in metrics.get("inputs", {}).values():
        entry.pop("du_share_late", None)
        entry.pop("du_share_early_unsaturated", None)
    return metrics


__all__ = [
    "CONTROLLERS",
    "NMPCConfig",
    "NMPCController",
    "PIDConfig",
    "PIDController",
    "available_controllers",
    "baseline_metrics",
    "dompc_available",
]

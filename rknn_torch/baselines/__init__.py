"""Baseline controllers in the RK-NN harness (issue 9).

- :class:`NMPCLoop` (``nmpc_rk``): the RK model, RK-EKF and estimator of the RK-NN loop, with the
  control found by the second-order step on u alone (Iplikci's NMPC, the paper's ref. [39]).
- :class:`PIDLoop` (``pid``): decentralised incremental PID per output, anti-windup, tuned gains.
- ``DoMPCLoop`` (``dompc``, :mod:`rknn_torch.baselines.dompc`): a perfect-model NMPC with do-mpc
  (CasADi/IPOPT) as an upper reference; needs the optional extra (``do-mpc``, ``casadi``).

:func:`build_controller_loop` builds any of them (and the RK-NN loop, ``rknn``) from a plain run
config; ``scripts/compare.py`` runs them side by side.
"""

from .base import BaselineLoop, ControlOutput, StepData, baseline_metrics
from .factory import CONTROLLERS, available_controllers, build_controller_loop
from .nmpc_rk import NMPCConfig, NMPCLoop
from .pid import PAIRING, TUNED_GAINS, PIDConfig, PIDLoop

__all__ = [
    "CONTROLLERS",
    "PAIRING",
    "TUNED_GAINS",
    "BaselineLoop",
    "ControlOutput",
    "NMPCConfig",
    "NMPCLoop",
    "PIDConfig",
    "PIDLoop",
    "StepData",
    "available_controllers",
    "baseline_metrics",
    "build_controller_loop",
]

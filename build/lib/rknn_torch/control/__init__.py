"""Controllers: the :class:`Controller` protocol, the RK-NN controller and its parts (the RK-NN
network, its RBF subnet and features, the K-step objective, the LM adaptation)."""

from __future__ import annotations

from .network import RKNNNetwork
from .protocol import OPERATIONS, Controller, Reference, StepInfo
from .rknn_controller import GRID_KEYS, RKNNController

__all__ = ["GRID_KEYS", "OPERATIONS", "Controller", "RKNNController", "RKNNNetwork", "Reference", "StepInfo"]

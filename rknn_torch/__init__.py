"""rknn-torch: the model-predictive Runge–Kutta RBF neural-network controller (RK-NN) of nonlinear
MIMO plants, in PyTorch.

The public API, batch first, physical units at the boundary::

    import rknn_torch as rk

    ctrl = rk.RKNNController("three_tank")          # or any registered Plant
    u = ctrl.step(y, r=[0.25, 0.2])                  # y[n] (B, n_y) → u[n] (B, n_u)

    sc = rk.paper("tts_noise_staircase")             # one of the paper's eight experiments
    traj = sc.simulate(sc.controller(batch=4)).run(sc.steps)
    print(sc.metrics(traj)["outputs"]["y1"]["ise"])

What is here: the controller (:class:`RKNNController`) and the :class:`Controller` protocol every
controller implements (the baselines :class:`NMPCController`, :class:`PIDController`); the
simulation harness (:class:`Simulation`) and its :class:`Trajectory`; plants (:func:`make_plant`,
:class:`Plant`, :func:`register_plant`) and their steady states (:func:`operating_point`);
scenarios (:func:`paper`, :class:`Case`, references); the configuration dataclasses. The Hydra
layer (runs, sweeps, TensorBoard, pretraining) is :mod:`rknn_torch.app`, not imported here.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .baselines import NMPCConfig, NMPCController, PIDConfig, PIDController
from .checkpoint import load_controller, save_controller, scale_checkpoint
from .config import (
    ConfigError,
    ControllerConfig,
    EKFConfig,
    EstimatorConfig,
    LMConfig,
    ModelConfig,
    RetargetConfig,
    RKNNConfig,
    SimConfig,
)
from .control import OPERATIONS, Controller, RKNNController, StepInfo
from .plants import PLANTS, Plant, Signal, make_plant, register_plant
from .plants.steady import operating_point, solve_steady_state, steady_state_gain
from .scenarios import Case, Constant, ParameterLaw, Scenario, Sinusoid, Staircase, paper
from .sim import Fault, PlantSimulator, Simulation, Trajectory, compute_metrics

try:
    __version__ = version("rknn-torch")
except PackageNotFoundError:  # a checkout on sys.path without an install
    __version__ = "0+unknown"

__all__ = [
    "OPERATIONS",
    "PLANTS",
    "Case",
    "ConfigError",
    "Constant",
    "Controller",
    "ControllerConfig",
    "EKFConfig",
    "EstimatorConfig",
    "Fault",
    "LMConfig",
    "ModelConfig",
    "NMPCConfig",
    "NMPCController",
    "PIDConfig",
    "PIDController",
    "ParameterLaw",
    "Plant",
    "PlantSimulator",
    "RKNNConfig",
    "RetargetConfig",
    "RKNNController",
    "Scenario",
    "SimConfig",
    "Signal",
    "Simulation",
    "Sinusoid",
    "Staircase",
    "StepInfo",
    "Trajectory",
    "__version__",
    "compute_metrics",
    "load_controller",
    "make_plant",
    "operating_point",
    "paper",
    "register_plant",
    "save_controller",
    "scale_checkpoint",
    "solve_steady_state",
    "steady_state_gain",
]

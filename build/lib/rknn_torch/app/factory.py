"""Any controller of the comparison, built from a plain (resolved) run config.

``rknn`` is the RK-NN controller with the run's settings (its warm start ``controller.init``,
the vectorised sweep's per-environment grid); the baselines take the same plant, case, EKF,
estimator, model and numerics (the NMPC also the controller's K, λ, κ) and their own ``settings``
(None → the defaults of their config class).
"""

from __future__ import annotations

from typing import Any

import torch

from ..baselines import CONTROLLERS, dompc_available
from ..checkpoint import load_controller
from ..control import Controller, RKNNController
from ..plants import Plant
from .runner import batch_and_envs, build_case, rknn_config


def build_controller(
    name: str,
    cfg: dict,
    plant: Plant,
    settings: Any = None,
    x0: torch.Tensor | None = None,
    u0: torch.Tensor | None = None,
) -> Controller:
    """Controller ``name`` (:data:`~rknn_torch.baselines.CONTROLLERS`) for the validated config ``cfg``.

    ``x0``/``u0``: the operating point (physical), None → the plant's documented steady state.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {list(CONTROLLERS)}")
    case = build_case(cfg["case"])
    rk = rknn_config(cfg)
    batch, env_ids, per_env = batch_and_envs(cfg)
    common = {"batch": batch, "x0": x0, "u0": u0, "dtype": cfg["dtype"], "device": cfg["device"]}
    observed = {"noise_std": tuple(case.noise_std), "estimate": tuple(case.estimate)}
    if name == "rknn":
        theta0 = None
        if rk.controller.init:
            feats = tuple(rk.controller.features or plant.controller_features())
            ck = load_controller(rk.controller.init, plant.name, feats, rk.controller.neurons, batch)
            theta0 = ck["theta"]
        return RKNNController(
            plant,
            rk,
            theta0=theta0,
            seed=int(cfg["seed"]),
            env_ids=env_ids,
            per_env=per_env,
            **common,
            **observed,
        )
    if name == "nmpc_rk":
        from ..baselines.nmpc_rk import NMPCController

        return NMPCController(plant, rk, settings, **common, **observed)
    if name == "pid":
        from ..baselines.pid import PIDController

        return PIDController(plant, settings, rk, **common, **observed)
    if not dompc_available():
        raise ImportError(
            "controller 'dompc' needs the optional extra: pip install 'rknn-torch[compare]' "
            "(do-mpc and CasADi; see rknn_torch/baselines/dompc.py)"
        )
    from ..baselines.dompc import DoMPCController

    true = case.true_params(plant, batch, torch.float64, "cpu")
    return DoMPCController(plant, rk, settings, true_params=true, **common)

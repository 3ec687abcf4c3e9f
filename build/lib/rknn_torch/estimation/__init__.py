"""State and parameter estimation on the RK model: the RK-EKF (eqs. 26–36), the RK estimator
(37–44) and the observer that runs both for a controller."""

from __future__ import annotations

from .ekf import RKEKF, validate_covariance
from .observer import Observer
from .param_estimator import RKParameterEstimator

__all__ = ["RKEKF", "Observer", "RKParameterEstimator", "validate_covariance"]

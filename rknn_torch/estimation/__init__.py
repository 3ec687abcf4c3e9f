"""State and parameter estimation on the RK model: the RK-EKF (eqs. 26–36) and the RK estimator (37–44)."""

from __future__ import annotations

from .ekf import RKEKF, validate_covariance
from .param_estimator import RKParameterEstimator

__all__ = ["RKEKF", "RKParameterEstimator", "validate_covariance"]

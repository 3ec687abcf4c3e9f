"""Jacobians of the RK model (paper eqs. 30–36, 38–44, 50–55), analytic or by ``torch.func``.

Every function takes ``method``:

- ``"analytic"`` (default): the paper's own recursions — the chain rule carried through the RK
  stages alongside the states (:func:`~rknn_torch.integrators.rk_advance_sensitivity`), with the
  plant's partials from :meth:`~rknn_torch.plants.base.Plant.f_jac` (hand-derived for the
  built-in plants, ``torch.func`` for a plant that brings none). No autograd graph, a handful of
  small batched matrix products per stage.
- ``"autograd"``: ``jacrev`` of the batch-summed model output (:func:`batched_jacobian`) — the
  generic reference the tests compare the analytic path against.

``tests/test_jacobians.py`` also writes the paper's recursions out independently, in numpy with
hand derivatives, and compares both methods with them and with finite differences.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .autodiff import METHODS, batched_jacobian, check_method
from .model import RKModel

__all__ = [
    "METHODS",
    "batched_jacobian",
    "check_method",
    "output_jacobian",
    "param_jacobian",
    "prediction_sensitivity",
    "state_jacobian",
]


def state_jacobian(
    model: RKModel, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, method: str = "analytic"
) -> tuple[torch.Tensor, torch.Tensor]:
    """EKF transition Jacobian ``A = ∂f̂/∂x`` at ``(x, u, θ)`` — eqs. (30)–(36).

    Returns ``(A (B, n_x, n_x), x_next (B, n_x))``.
    """
    check_method(method)
    if method == "analytic":
        x_next, a = model.step_sensitivity(x, u, p, "x")
        return a, x_next
    return batched_jacobian(lambda xx: model.step(xx, u, p), x)


def output_jacobian(
    model: RKModel, x: torch.Tensor, u: torch.Tensor, method: str = "analytic"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Measurement Jacobian ``H = ∂g/∂x`` — eq. (30). Returns ``(H (B, n_y, n_x), y (B, n_y))``."""
    check_method(method)
    if method == "analytic":
        y, H, _ = model.plant.g_jac(x, u)
        return H, y
    return batched_jacobian(lambda xx: model.plant.g(xx, u), x)


def param_jacobian(
    model: RKModel,
    x: torch.Tensor,
    u: torch.Tensor,
    p: torch.Tensor,
    index: Sequence[int],
    method: str = "analytic",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sensitivity of the next state to selected parameters, ``∂x̂[n+1]/∂θ_idx`` — eqs. (38), (40)–(44).

    Args:
        index: positions in ``p`` of the parameters θ to differentiate by (length n_θ).
    Returns:
        ``(dx_dtheta (B, n_x, n_θ), x_next (B, n_x))``.
    """
    check_method(method)
    if method == "analytic":
        x_next, sens = model.step_sensitivity(x, u, p, "p", index=list(index))
        return sens, x_next
    idx = torch.as_tensor(list(index), dtype=torch.long, device=p.device)

    def step_of_theta(theta: torch.Tensor) -> torch.Tensor:
        return model.step(x, u, p.index_copy(1, idx, theta))

    return batched_jacobian(step_of_theta, p.index_select(1, idx))


def prediction_sensitivity(
    model: RKModel,
    x: torch.Tensor,
    u: torch.Tensor,
    p: torch.Tensor,
    horizon: int,
    method: str = "analytic",
) -> tuple[torch.Tensor, torch.Tensor]:
    """K-step output sensitivities ``∂ŷ[n+k]/∂u[n]`` with ``u`` held — eqs. (50)–(55).

    Returns ``(dy_du (B, K, n_y, n_u), y_pred (B, K, n_y))``.
    """
    check_method(method)
    if method == "analytic":
        _, y, dy = model.rollout_sensitivity(x, u, p, horizon)
        return dy, y
    return batched_jacobian(lambda uu: model.rollout(x, uu, p, horizon)[1], u)

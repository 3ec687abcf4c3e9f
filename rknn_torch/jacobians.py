"""Jacobians of the RK model by ``torch.func`` (paper eqs. 30–36, 38–44, 50–55).

Every function here differentiates a *batch-wise independent* map: environment b's output
depends only on environment b's inputs. Then the Jacobian of the batch-summed output with
respect to the whole batched input is exactly the stack of per-environment Jacobians,

    ∂(Σ_b F(a)_b)_i / ∂a_{b',j} = ∂F(a)_{b',i} / ∂a_{b',j},

so one reverse-mode ``jacrev`` over ``dim(output)`` cotangents serves all B environments at
once — no ``vmap`` of single-environment code, whose per-call overhead dominates at small sizes
(ECOSYSTEM.md: ~10 % faster than ``vmap(jacrev)``). The functions return the primal output
alongside (``has_aux``) so callers never evaluate the model twice.

The paper's own recursions — eqs. (32)–(36) for A, (40)–(44) for ∂x̂/∂θ and (50)–(55) for
∂ŷ/∂u — are the chain rule through the RK stages; ``tests/test_jacobians.py`` writes them out
independently and compares.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch.func import jacrev

from .model import RKModel


def batched_jacobian(
    fn: Callable[[torch.Tensor], torch.Tensor], arg: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-environment Jacobian of a batch-wise independent ``fn``.

    Args:
        fn: maps ``arg (B, *in)`` to ``out (B, *out)``, environment by environment.
        arg: the point ``(B, *in)``.
    Returns:
        ``(jac (B, *out, *in), out (B, *out))``.
    """

    def summed(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = fn(a)
        return out.sum(0), out

    jac, out = jacrev(summed, has_aux=True)(arg)  # jac: (*out, B, *in)
    n_out = out.dim() - 1
    return jac.movedim(n_out, 0), out


def state_jacobian(
    model: RKModel, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """EKF transition Jacobian ``A = ∂f̂/∂x`` at ``(x, u, θ)`` — eqs. (30)–(36).

    Returns ``(A (B, n_x, n_x), x_next (B, n_x))``.
    """
    return batched_jacobian(lambda xx: model.step(xx, u, p), x)


def output_jacobian(model: RKModel, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Measurement Jacobian ``H = ∂g/∂x`` — eq. (30). Returns ``(H (B, n_y, n_x), y (B, n_y))``."""
    return batched_jacobian(lambda xx: model.plant.g(xx, u), x)


def param_jacobian(
    model: RKModel,
    x: torch.Tensor,
    u: torch.Tensor,
    p: torch.Tensor,
    index: Sequence[int],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sensitivity of the next state to selected parameters, ``∂x̂[n+1]/∂θ_idx`` — eqs. (38), (40)–(44).

    Args:
        index: positions in ``p`` of the parameters θ to differentiate by (length n_θ).
    Returns:
        ``(dx_dtheta (B, n_x, n_θ), x_next (B, n_x))``.
    """
    idx = torch.as_tensor(list(index), dtype=torch.long, device=p.device)

    def step_of_theta(theta: torch.Tensor) -> torch.Tensor:
        return model.step(x, u, p.index_copy(1, idx, theta))

    return batched_jacobian(step_of_theta, p.index_select(1, idx))


def prediction_sensitivity(
    model: RKModel, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """K-step output sensitivities ``∂ŷ[n+k]/∂u[n]`` with ``u`` held — eqs. (50)–(55).

    Returns ``(dy_du (B, K, n_y, n_u), y_pred (B, K, n_y))``.
    """
    return batched_jacobian(lambda uu: model.rollout(x, uu, p, horizon)[1], u)

"""Per-environment Jacobians of batch-wise independent maps by ``torch.func``.

If environment b's output depends only on environment b's inputs, the Jacobian of the
batch-summed output with respect to the whole batched input is exactly the stack of
per-environment Jacobians,

    ∂(Σ_b F(a)_b)_i / ∂a_{b',j} = ∂F(a)_{b',i} / ∂a_{b',j},

so one reverse-mode ``jacrev`` over ``dim(output)`` cotangents serves all B environments at
once — no ``vmap`` of single-environment code, whose per-call overhead dominates at small sizes
(ECOSYSTEM.md: ~10 % faster than ``vmap(jacrev)``).

This is the generic path: the default derivative of a plant that brings no analytic
``f_jac`` (:class:`~rknn_torch.plants.base.Plant`), the ``derivatives="autograd"`` reference of
the RK sensitivities, and the ``jacobian="full"`` reference of the LM step.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.func import jacrev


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


METHODS = ("analytic", "autograd")
"""How derivatives are computed: the hand-derived recursions, or ``torch.func`` (the reference)."""


def check_method(method: str) -> None:
    """Raise ``ValueError`` naming the choices unless ``method`` is one of :data:`METHODS`."""
    if method not in METHODS:
        raise ValueError(f"derivatives must be one of {METHODS}, got {method!r}")

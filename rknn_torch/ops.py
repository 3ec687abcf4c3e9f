"""Small batched reductions written as products with a ones vector.

On the CPU, torch's reduction kernels are slow over a short last dimension at large B, and a
matrix–vector product is not. Measured on the 2-core development machine (float64, one thread,
B = 16 384): a sum over a last dimension of 2 takes 437 µs against 40 µs as ``x @ ones``, over
(3, 3) 1.2 ms against 63 µs, and ``isfinite(x).all(-1)`` over 12 columns 1.1 ms against 0.1 ms
for ``isfinite(x @ ones)``. At B = 1 the product costs 1–2 µs more per call. The loop calls these
a few dozen times per step, on tensors of a handful of columns per environment.
"""

from __future__ import annotations

import math

import torch

_ONES: dict[tuple[int, torch.dtype, torch.device], torch.Tensor] = {}


def _ones(n: int, like: torch.Tensor) -> torch.Tensor:
    """A cached ``ones(n)`` of ``like``'s dtype and device — a normal tensor even when first made
    inside ``torch.inference_mode`` (an inference tensor could not be saved for a later backward)."""
    key = (n, like.dtype, like.device)
    t = _ONES.get(key)
    if t is None:
        with torch.inference_mode(False):
            t = _ONES[key] = torch.ones(n, dtype=like.dtype, device=like.device)
    return t


def sum_last(x: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """``x.sum(-1)`` for a floating ``x (…, n)``, as ``x @ ones(n)``: ``(…)``, or ``(…, 1)`` with
    ``keepdim``. The summation order is the BLAS kernel's, so the result may differ from
    ``x.sum(-1)`` in the last bits."""
    out = x @ _ones(x.shape[-1], x)
    return out.unsqueeze(-1) if keepdim else out


def finite_rows(x: torch.Tensor) -> torch.Tensor:
    """``torch.isfinite(x).all over every dim but the first`` for a floating ``x (B, …)``: ``(B,)`` bool.

    A NaN or ±Inf anywhere in a row makes the row's sum non-finite (NaN + anything is NaN,
    +Inf + −Inf is NaN). A row of finite values whose sum overflows (entries near 1e308) is
    reported as non-finite too — conservative, and such a value is a fault in this framework.
    """
    flat = x.reshape(x.shape[0], math.prod(x.shape[1:]))  # B = 0 allowed (no −1 to infer)
    return torch.isfinite(flat @ _ones(flat.shape[1], flat))


def solve(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.linalg.solve(a, b)`` without its error check (the same LU kernel and result).

    An exactly singular ``a`` gives non-finite entries instead of an exception; the caller
    decides what they mean (the LM and δu solves are regularised, so only a non-finite input
    makes one singular, and the step's guards catch the non-finite result or, where the box
    faces of δu are compared, drop the face). The check would also be the one effectful op of a
    compiled step: it keeps a graph out of torch's on-disk compile cache.
    """
    return torch.linalg.solve_ex(a, b)[0]

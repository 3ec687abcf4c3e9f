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


SHORT_SUM = 32
"""Inside a compiled graph, :func:`sum_last` over a last dimension up to this is a chain of adds."""


def sum_last(x: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """``x.sum(-1)`` for a floating ``x (…, n)``, as ``x @ ones(n)``: ``(…)``, or ``(…, 1)`` with
    ``keepdim``. The summation order is the BLAS kernel's, so the result may differ from
    ``x.sum(-1)`` in the last bits.

    While ``torch.compile`` traces, a last dimension of up to :data:`SHORT_SUM` is summed left to
    right as a chain of adds (one fused kernel): inductor lowers the product to a reduction whose
    order may depend on the batch size (measured: the objective F of environment 2 differed in
    its last bit between a compiled batch of 3 and a compiled run of it alone), and a chain of
    elementwise adds has the same order at every B."""
    n = x.shape[-1]
    if torch.compiler.is_compiling() and 0 < n <= SHORT_SUM:
        out = x[..., 0]
        for i in range(1, n):
            out = out + x[..., i]
        return out.unsqueeze(-1) if keepdim else out
    out = x @ _ones(n, x)
    return out.unsqueeze(-1) if keepdim else out


def finite_rows(x: torch.Tensor) -> torch.Tensor:
    """``torch.isfinite(x).all over every dim but the first`` for a floating ``x (B, …)``: ``(B,)`` bool.

    A NaN or ±Inf anywhere in a row makes the row's sum non-finite (NaN + anything is NaN,
    +Inf + −Inf is NaN). A row of finite values whose sum overflows (entries near 1e308) is
    reported as non-finite too — conservative, and such a value is a fault in this framework.
    """
    flat = x.reshape(x.shape[0], math.prod(x.shape[1:]))  # B = 0 allowed (no −1 to infer)
    return torch.isfinite(flat @ _ones(flat.shape[1], flat))


ONE_BY_ONE_BATCH = 2048
"""From this batch size on, an eager step evaluates a set of candidates — δu's box faces
(:func:`rknn_torch.control.objective.bounded_correction`), the damping fractions of the
steady-state Newton step (:func:`rknn_torch.plants.steady.newton_step`) — one candidate after the
other, keeping a running best, instead of all of them in one batched call. The numbers are the
same bit for bit (each candidate is computed by the same ops on the same rows; the running best
keeps the first of equal values, as ``argmin`` and ``argmax`` do); the working set is one
candidate's instead of all of theirs. Measured at B = 16 384 (float64, one thread): the batched
box faces held 1.3 KiB per environment at the peak of a three-tank step and the ten line-search
candidates 5.3 KiB at the peak of a Van de Vusse step, and the loop was as fast or faster; below
this size the loop's extra dispatches cost more time than the memory is worth."""


def one_by_one(batch: int) -> bool:
    """Whether a candidate set over ``batch`` environments is evaluated one candidate at a time
    (:data:`ONE_BY_ONE_BATCH`; never while ``torch.compile`` traces, where the batched form is one
    fused graph)."""
    return batch >= ONE_BY_ONE_BATCH and not torch.compiler.is_compiling()


SMALL_SOLVE = 2
"""Inside a compiled graph, :func:`solve` of ``n × n`` systems with n up to this is a closed form."""


def solve(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.linalg.solve(a, b)`` without its error check (the same LU kernel and result).

    ``a (B, n, n)``; ``b (B, n)`` (a vector per environment) or ``(B, n, k)``.

    An exactly singular ``a`` gives non-finite entries instead of an exception; the caller
    decides what they mean (the LM and δu solves are regularised, so only a non-finite input
    makes one singular, and the step's guards catch the non-finite result or, where the box
    faces of δu are compared, drop the face). The check would also be the one effectful op of a
    compiled step: it keeps a graph out of torch's on-disk compile cache.

    While ``torch.compile`` traces (the compiled step), systems of n ≤ :data:`SMALL_SOLVE` are
    solved by their closed form instead (:func:`solve_small`): a LAPACK call cannot be fused,
    and the batched LU of 2 × 2 systems was the largest single cost left in the compiled
    three-tank step at B = 16 384 (docs/performance.md). Eager steps keep the LU kernel, so
    they stay bit-identical to earlier versions.
    """
    if torch.compiler.is_compiling() and a.dim() == 3 and a.shape[-1] <= SMALL_SOLVE:
        return solve_small(a, b)
    return torch.linalg.solve_ex(a, b)[0]


def solve_small(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a⁻¹ b`` for ``a (B, n, n)`` with n ≤ 2 by Cramer's rule, elementwise over the batch.

    ``b`` as in :func:`solve`. For 2 × 2 systems Cramer's rule is as accurate as LU with partial
    pivoting (relative error of order cond(a)·ε); an exactly singular ``a`` gives ±Inf or NaN,
    as the LU does. Elementwise ops only, so inductor fuses them with their neighbours.
    """
    n = a.shape[-1]
    vec = b.dim() == a.dim() - 1
    bm = b.unsqueeze(-1) if vec else b  # (B, n, k)
    if n == 1:
        x = bm / a
    elif n == 2:
        a00, a01, a10, a11 = a[:, 0:1, 0:1], a[:, 0:1, 1:2], a[:, 1:2, 0:1], a[:, 1:2, 1:2]
        b0, b1 = bm[:, 0:1], bm[:, 1:2]
        det = a00 * a11 - a01 * a10
        x = torch.cat([a11 * b0 - a01 * b1, a00 * b1 - a10 * b0], dim=1) / det
    else:
        raise ValueError(f"solve_small: n ≤ 2 expected, got a of shape {tuple(a.shape)}")
    return x.squeeze(-1) if vec else x


def baddbmm(c: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``c + a @ b`` for batched matrices: ``torch.baddbmm`` in an eager step (bit-identical to
    earlier versions), the sum of a product while ``torch.compile`` traces — inductor leaves
    ``baddbmm`` a BLAS call per batch, which it cannot fuse, and rewrites a small ``@`` as a fused
    loop (:mod:`rknn_torch.compile_options`)."""
    if torch.compiler.is_compiling():
        return c + a @ b
    return torch.baddbmm(c, a, b)

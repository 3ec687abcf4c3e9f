"""The ``torch.compile`` settings of the compiled step (:meth:`rknn_torch.control.ControllerBase.compile`).

The step is full of tiny matrix products per environment — 2 × 2 to 3 × 3 in the RK stages, the
EKF and the LM, (B, n) @ (n, m) with n, m ≤ 26 in the network — and inductor leaves each as a BLAS
call on the CPU, except at batch 1: its pass that rewrites small products as fused elementwise
kernels (``decompose_mm_pass``) is off by default, and on the CPU limited to a batch dimension of
1. Enabled for every batch, with inner dimensions up to 16, it was measured (three tanks, float64,
one thread; docs/performance.md) to take the compiled controller step from 0.76 to 0.62 ms at
B = 1, from 1.71 to 1.36 ms at B = 64 and from 154 to 119 ms at B = 16 384.

The pass reads its CPU limits into module globals when inductor first imports it, so
:func:`small_matmul_options` sets those globals too. That reaches into a private module: where a
torch build lacks it, the step compiles without the rewrite (slower, the same results).
"""

from __future__ import annotations

from typing import Any

MAX_BATCH = 1 << 30
"""Decompose a batched product whatever its batch dimension."""
MAX_INNER = 16
"""…when its other dimensions are at most this (larger products stay BLAS calls)."""


def small_matmul_options() -> dict[str, Any]:
    """Inductor options (``torch.compile(options=…)``) that rewrite small products as fused kernels."""
    limits = {
        "cpu_max_first_dimension_decomposition": MAX_BATCH,
        "cpu_max_other_dimension_decomposition": MAX_INNER,
    }
    try:
        from torch._inductor.fx_passes import decompose_mem_bound_mm as pass_module

        pass_module.cpu_max_first_dimension_decomposition = MAX_BATCH
        pass_module.cpu_max_other_dimension_decomposition = MAX_INNER
    except (ImportError, AttributeError):  # pragma: no cover - another torch layout: no rewrite
        return {}
    return {"post_grad_fusion_options": {"decompose_mm_pass": limits}}

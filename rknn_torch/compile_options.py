"""How the compiled step (:meth:`rknn_torch.control.ControllerBase.compile`) and the compiled plant
simulation (:meth:`rknn_torch.sim.PlantSimulator.compile`) are compiled.

The step is full of tiny matrix products per environment — 2 × 2 to 3 × 3 in the RK stages, the
EKF and the LM, (B, n) @ (n, m) with n, m ≤ 26 in the network — and inductor leaves each as a BLAS
call on the CPU, except at batch 1: its pass that rewrites small products as fused elementwise
kernels (``decompose_mm_pass``) is off by default, and on the CPU limited to a batch dimension of
1. Enabled for every batch, with inner dimensions up to 16, it made the compiled three-tank step
faster at every batch size tried (B = 1, 64, 16 384; float64, one thread): the products become
loops that inductor fuses with their neighbours instead of one BLAS call each.

The pass reads its CPU limits into module globals when inductor first imports it, so
:func:`small_matmul_options` sets those globals too, for the whole process (another model
compiled with ``decompose_mm_pass`` on would see them). That reaches into a private module: where
a torch build lacks it, the step compiles without the rewrite (slower, the same results).

What inductor cannot fuse at all are library calls: the batched LU, Cholesky and ``baddbmm`` of
2 × 2 and 3 × 3 matrices. While a graph is traced, the step's small solves, its definiteness
check and ``baddbmm`` take elementwise forms instead (:func:`rknn_torch.ops.solve`,
:func:`rknn_torch.ops.baddbmm`, :func:`rknn_torch.estimation.ekf.spd_factor`), which halved the
compiled three-tank step at B = 16 384 (docs/performance.md); eager steps keep the library calls.
On the CPU the graph's kernels are called from C++ (:func:`cpu_wrapper_options`).
"""

from __future__ import annotations

import itertools
import types
import warnings
from collections.abc import Callable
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


def compile_graph(fn: Callable, device: Any = None, **options) -> Callable:
    """``torch.compile(fn)`` as one graph (``fullgraph=True``: a graph break is an error, not a
    silent slow path), static shapes, and with inductor the small-matmul rewrite above and, for a
    graph on the CPU (``device``), inductor's C++ wrapper (:func:`cpu_wrapper_options`);
    ``options`` override (``backend=``, ``options=``, …)."""
    import torch

    options = {"fullgraph": True, "dynamic": False, **options}
    if options.get("backend", "inductor") == "inductor" and "mode" not in options:
        cpu = device is not None and torch.device(device).type == "cpu"
        inductor = {**small_matmul_options(), **(cpu_wrapper_options() if cpu else {})}
        options["options"] = {**inductor, **options.get("options", {})}
    return torch.compile(fn, **options)


def cpu_wrapper_options() -> dict[str, Any]:
    """Inductor options for a graph on the CPU: the C++ wrapper (``cpp_wrapper``).

    By default inductor calls its kernels from generated Python, one buffer allocation and one
    call per kernel; at B = 1, where a compiled step is a few hundred tiny kernels, that Python
    is most of the step. The C++ wrapper makes the same calls from C++: measured on the
    three-tank step at B = 1 (float64, one thread, interleaved processes), 0.53–0.63 ms against
    0.69–0.76 ms per controller step, the same at B = 16 384, and no longer to compile. Not set
    for CUDA graphs, where it has not been measured here."""
    return {"cpp_wrapper": True}


def warn_compile_failed(what: str, err: BaseException, instead: str) -> None:
    """The one warning of a compiled path that failed and goes eager from now on."""
    first_line = (str(err).strip().splitlines() or [""])[0][:300]
    warnings.warn(
        f"{what}: compiling failed ({type(err).__name__}: {first_line}); {instead} from here on",
        RuntimeWarning,
        stacklevel=3,
    )


_FRESH = itertools.count()


def fresh_method(obj: object, name: str) -> Callable:
    """``obj.<name>`` bound to a code object of its own. Dynamo counts its recompile limit (8)
    per code object: with one shared ``_core``, the ninth controller of other settings (batch,
    dtype, plant, constants) in a process would fall back to eager. The price: every instance
    traces anew (seconds, its compiled kernels still come from the on-disk cache)."""
    fn = getattr(type(obj), name)
    code = fn.__code__.replace(co_name=f"{fn.__name__}_{next(_FRESH)}")
    fresh = types.FunctionType(code, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
    fresh.__kwdefaults__ = fn.__kwdefaults__
    return types.MethodType(fresh, obj)

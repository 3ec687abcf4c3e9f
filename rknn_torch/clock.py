"""The step timers' clock: wall time outside ``torch.compile``, a constant inside a trace.

A compiled step is one graph, so its parts cannot be timed from within: under tracing
:func:`clock` returns 0.0 (the per-operation times come out 0) and the caller times the whole
graph (:meth:`rknn_torch.control.ControllerBase.step`).
"""

from __future__ import annotations

import time

import torch


def clock() -> float:
    """``time.perf_counter()`` in seconds; 0.0 while ``torch.compile`` traces."""
    if torch.compiler.is_compiling():
        return 0.0
    return time.perf_counter()

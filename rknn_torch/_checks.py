"""Shape and value checks at public boundaries.

Every public function that takes batched tensors calls :func:`check_shape`, so a wrong
shape fails at the boundary with a message that says which argument, what was expected
and what arrived — not three calls deeper with a broadcasting error.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def as_names(value: str | Sequence[str]) -> tuple[str, ...]:
    """Parameter names as a tuple: one name (``"az13"``, as ``case.estimate=az13`` gives it) or a
    sequence of them; a lone string is one name, not its letters."""
    return (value,) if isinstance(value, str) else tuple(value)


def check_shape(name: str, t: torch.Tensor, expected: Sequence[int | str | None]) -> None:
    """Raise ``ValueError`` unless ``t.shape`` matches ``expected``.

    ``expected`` holds an int for a fixed size, or a str/None for a free size (a str is the
    dimension's name and appears in the message, e.g. ``("B", 3)``).
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    shape = tuple(t.shape)
    ok = len(shape) == len(expected) and all(
        not isinstance(e, int) or s == e for s, e in zip(shape, expected, strict=False)
    )
    if not ok:
        want = "(" + ", ".join("?" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {shape}")


def check_float(name: str, t: torch.Tensor) -> None:
    """Raise ``TypeError`` unless ``t`` is a floating-point tensor (float32 or float64)."""
    if t.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name}: expected dtype float32 or float64, got {t.dtype}")


def check_same_batch(**tensors: torch.Tensor) -> int:
    """Return the common leading (batch) size; raise if the tensors disagree."""
    sizes = {k: v.shape[0] for k, v in tensors.items()}
    if len(set(sizes.values())) > 1:
        detail = ", ".join(f"{k}: B={b}" for k, b in sizes.items())
        raise ValueError(f"batch sizes differ ({detail}); every tensor must share its leading B")
    return next(iter(sizes.values()))

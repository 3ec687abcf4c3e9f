"""Reference signals r(t) (physical units), evaluated on the sampling grid.

Each reference maps times ``t (T,)`` (plant time unit) to ``r (T, Q)``. The closed loop needs
r[n+1..n+K] at every n, so it evaluates the reference on ``n = 0 … steps + K``.

Shapes chosen to resemble the paper's figures (the paper gives no formulas): see
``conf/reference/*.yaml`` and the README.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Constant:
    """``r_q(t) = value_q``."""

    value: Sequence[float]

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        v = torch.tensor(list(self.value), dtype=t.dtype, device=t.device)
        return v.expand(t.shape[0], -1).clone()

    def stretches(self, t: torch.Tensor) -> list[tuple[int, int]]:
        return [(0, t.shape[0])]


@dataclass(frozen=True)
class Staircase:
    """Piecewise-constant reference: ``levels[q][i]`` holds on ``[times[i], times[i+1])``.

    ``times`` are the switching times (first must be 0); a scalar list in ``levels[q]`` of length
    1 means that output is constant.
    """

    times: Sequence[float]
    levels: Sequence[Sequence[float]]

    def __post_init__(self) -> None:
        if not self.times or self.times[0] != 0:
            raise ValueError("staircase: times must start at 0")
        if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
            raise ValueError("staircase: times must increase")
        for q, lv in enumerate(self.levels):
            if len(lv) not in (1, len(self.times)):
                raise ValueError(
                    f"staircase: levels[{q}] must have 1 or {len(self.times)} entries, got {len(lv)}"
                )

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        times = torch.tensor(list(self.times), dtype=t.dtype, device=t.device)
        # index of the stretch each t falls in; tiny tolerance for grid times equal to a switch
        idx = torch.searchsorted(times, t + 1e-9 * (1 + t.abs()), right=True) - 1
        cols = []
        for lv in self.levels:
            v = torch.tensor(list(lv), dtype=t.dtype, device=t.device)
            cols.append(v[idx] if v.numel() > 1 else v.expand(t.shape[0]))
        return torch.stack(cols, dim=1)

    def stretches(self, t: torch.Tensor) -> list[tuple[int, int]]:
        """Index ranges ``[i0, i1)`` of ``t`` over which the reference is constant."""
        r = self(t)
        change = (r[1:] != r[:-1]).any(-1).nonzero().flatten().tolist()
        bounds = [0] + [i + 1 for i in change] + [t.shape[0]]
        return [(a, b) for a, b in zip(bounds, bounds[1:], strict=False) if b > a]


@dataclass(frozen=True)
class Sinusoid:
    """``r_q(t) = offset_q + amplitude_q sin(2π t / period_q + phase_q)``; amplitude 0 = constant."""

    offset: Sequence[float]
    amplitude: Sequence[float]
    period: Sequence[float]
    phase: Sequence[float] | None = None

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        cols = []
        ph = self.phase or [0.0] * len(self.offset)
        for o, a, p, f in zip(self.offset, self.amplitude, self.period, ph, strict=True):
            cols.append(o + a * torch.sin(2 * math.pi * t / p + f))
        return torch.stack(cols, dim=1)

    def stretches(self, t: torch.Tensor) -> list[tuple[int, int]]:
        return []  # no constant stretch: steady-state error is not defined


def make_reference(kind: str, **kwargs) -> Constant | Staircase | Sinusoid:
    """Build a reference by kind name (``constant``, ``staircase``, ``sinusoid``)."""
    kinds = {"constant": Constant, "staircase": Staircase, "sinusoid": Sinusoid}
    if kind not in kinds:
        raise ValueError(f"unknown reference kind {kind!r}; known: {sorted(kinds)}")
    return kinds[kind](**kwargs)

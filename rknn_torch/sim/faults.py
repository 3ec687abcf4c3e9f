"""Fault injection: sensor and actuator faults on a schedule, for tests and robustness studies.

A :class:`Fault` acts on steps ``[start, start + length)`` of the environments ``envs`` (all when
None) and on one channel (all when None):

    measurement faults (channel = output index)
        ``nan``     the reading is NaN              ``inf``     the reading is +Inf
        ``frozen``  the reading repeats the last one before the fault
        ``spike``   ``value`` (physical units) is added to the reading
    actuator faults (channel = input index)
        ``stuck``      the applied input is held at ``value`` (physical units)
        ``saturated``  the applied input is forced to its bound: ``value`` ≥ 0 → upper, < 0 → lower

The loop reacts, and counts, without knowing the schedule: a non-finite reading means
predict-only in the EKF and no LM update; an outlier is caught by the EKF's innovation gate; the
controller sees an actuator fault only through the applied input (u*[n−1]) and the outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

MEASUREMENT_FAULTS = ("nan", "inf", "frozen", "spike")
ACTUATOR_FAULTS = ("stuck", "saturated")


@dataclass(frozen=True)
class Fault:
    kind: str
    start: int
    length: int = 1
    channel: int | None = None
    value: float = 0.0
    envs: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in MEASUREMENT_FAULTS + ACTUATOR_FAULTS:
            raise ValueError(
                f"fault kind {self.kind!r} unknown; known: {list(MEASUREMENT_FAULTS + ACTUATOR_FAULTS)}"
            )
        if self.start < 0 or self.length < 1:
            raise ValueError(
                f"fault {self.kind}: need start ≥ 0 and length ≥ 1, got {self.start}, {self.length}"
            )

    def active(self, n: int) -> bool:
        return self.start <= n < self.start + self.length

    def fits(self, width: int) -> bool:
        """Whether the channel (None: every one) is one of ``width`` (the plant's inputs for an
        actuator fault, its outputs for a measurement fault)."""
        return self.channel is None or 0 <= self.channel < width

    def mask(self, env_ids: torch.Tensor, width: int) -> torch.Tensor:
        """``(B, width)`` bool: which entries the fault hits."""
        if not self.fits(width):
            raise ValueError(f"fault {self.kind}: channel {self.channel} out of range 0..{width - 1}")
        rows = torch.ones_like(env_ids, dtype=torch.bool)
        if self.envs is not None:
            rows = torch.isin(env_ids, torch.tensor(self.envs, device=env_ids.device))
        cols = torch.ones(width, dtype=torch.bool, device=env_ids.device)
        if self.channel is not None:
            cols = torch.zeros_like(cols)
            cols[self.channel] = True
        return rows.unsqueeze(1) & cols.unsqueeze(0)


class FaultSchedule:
    """Applies a list of faults to measurements and applied inputs, step by step."""

    def __init__(self, faults: Sequence[Fault] = ()) -> None:
        self.faults = tuple(faults)
        self._held: torch.Tensor | None = None  # last reading before a frozen stretch

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _active(self, kinds, n: int, env_ids: torch.Tensor, width: int):
        """The faults of ``kinds`` active at step ``n``, each with its ``(B, width)`` mask."""
        for f in self.faults:
            if f.kind in kinds and f.active(n):
                yield f, f.mask(env_ids, width)

    def measurement(
        self, y: torch.Tensor, n: int, env_ids: torch.Tensor, last: torch.Tensor | None
    ) -> torch.Tensor:
        """The reading the controller gets at step ``n``, ``(B, Q)``; ``last`` = the previous reading."""
        out = y
        for f, m in self._active(MEASUREMENT_FAULTS, n, env_ids, y.shape[1]):
            if f.kind == "nan":
                out = torch.where(m, torch.full_like(out, float("nan")), out)
            elif f.kind == "inf":
                out = torch.where(m, torch.full_like(out, float("inf")), out)
            elif f.kind == "spike":
                out = torch.where(m, out + f.value, out)
            elif f.kind == "frozen" and last is not None:
                out = torch.where(m, last, out)
        return out

    def actuator(
        self, u: torch.Tensor, n: int, env_ids: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
    ) -> torch.Tensor:
        """The physically applied input at step ``n`` (physical units), ``(B, R)``."""
        out = u
        for f, m in self._active(ACTUATOR_FAULTS, n, env_ids, u.shape[1]):
            if f.kind == "stuck":
                out = torch.where(m, torch.full_like(out, f.value), out)
            else:
                bound = hi if f.value >= 0 else lo
                out = torch.where(m, bound.expand_as(out), out)
        return out

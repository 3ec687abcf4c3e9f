"""Cases: what is true about the plant and its sensors (nominal, noise, uncertain).

A case fixes the measurement-noise standard deviations (physical units, per output) and the
laws of the true, possibly time-varying, parameters. The paper's section 5:

- three tanks, noise: σ = 0.05 m on y1, y2; uncertain: az13(t) = 0.52 + 0.28 sin(2πt/150), t in s.
- Van de Vusse, noise: σ = 0.01 mol/l on C_B, 0.001 K on T; uncertain:
  C_A0(t) = 5 + 0.5 sin(2πt/10), t in h.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from .._checks import as_names
from ..plants.base import Plant

LAW_KINDS = ("sinusoid", "step", "ramp")


@dataclass(frozen=True)
class ParameterLaw:
    """A true parameter as a function of time t (plant time unit):

    ``sinusoid``  θ(t) = offset + amplitude·sin(2π t / period)          (the paper's uncertain cases)
    ``step``      θ(t) = offset + amplitude·[t ≥ start]
    ``ramp``      θ(t) = offset + amplitude·clip((t − start) / duration, 0, 1)   (a drift)
    """

    offset: float
    amplitude: float = 0.0
    period: float = 1.0
    kind: str = "sinusoid"
    start: float = 0.0
    duration: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in LAW_KINDS:
            raise ValueError(f"parameter law: kind must be one of {list(LAW_KINDS)}, got {self.kind!r}")
        if self.kind == "sinusoid" and not self.period > 0:
            raise ValueError(f"parameter law: a sinusoid needs period > 0, got {self.period}")
        if self.kind == "ramp" and not self.duration > 0:
            raise ValueError(f"parameter law: a ramp needs duration > 0, got {self.duration}")
        for k in ("offset", "amplitude", "period", "start", "duration"):
            if not math.isfinite(getattr(self, k)):
                raise ValueError(f"parameter law: {k} must be finite, got {getattr(self, k)}")

    def __call__(self, t: float) -> float:
        if self.kind == "step":
            return self.offset + (self.amplitude if t >= self.start else 0.0)
        if self.kind == "ramp":
            return self.offset + self.amplitude * min(1.0, max(0.0, (t - self.start) / self.duration))
        return self.offset + self.amplitude * math.sin(2 * math.pi * t / self.period)


SinusoidalLaw = ParameterLaw
"""``SinusoidalLaw(offset, amplitude, period)``: the paper's laws (a :class:`ParameterLaw`)."""


@dataclass(frozen=True)
class Case:
    """Measurement noise and true-parameter laws of one case.

    Attributes:
        name: ``nominal``, ``noise`` or ``uncertain`` (free text for custom cases).
        noise_std: per-output σ of additive Gaussian measurement noise (physical units); empty = none.
        param_laws: true time-varying parameters ``{name: ParameterLaw}``.
        estimate: names of parameters the RK estimator adapts (empty = estimator off); one name
            may be given as a string.
    """

    name: str = "nominal"
    noise_std: Sequence[float] = ()
    param_laws: Mapping[str, ParameterLaw] = field(default_factory=dict)
    estimate: Sequence[str] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "estimate", as_names(self.estimate))

    def validate(self, plant: Plant) -> None:
        if self.noise_std and len(self.noise_std) != plant.n_y:
            raise ValueError(
                f"case.noise_std: expected {plant.n_y} values (one per output), got {len(self.noise_std)}"
            )
        if any(s < 0 for s in self.noise_std):
            raise ValueError(f"case.noise_std: must be ≥ 0, got {list(self.noise_std)}")
        for n in self.param_laws:
            if n not in plant.param_names:
                raise ValueError(
                    f"case.param_laws.{n}: plant {plant.name!r} has no parameter {n!r}; "
                    f"parameters: {list(plant.param_names)}"
                )
        plant.check_estimable(list(self.estimate))

    def true_params(
        self, plant: Plant, batch: int, dtype: torch.dtype, device
    ) -> torch.Tensor | Callable[[float], torch.Tensor]:
        """The truth for :class:`~rknn_torch.sim.simulator.PlantSimulator`: a tensor or a law of t."""
        base = plant.nominal_params(batch, dtype, device)
        if not self.param_laws:
            return base
        idx = {n: plant.param_index(n)[0] for n in self.param_laws}

        def law(t: float) -> torch.Tensor:
            p = base.clone()
            for n, lw in self.param_laws.items():
                p[:, idx[n]] = lw(t)
            return p

        return law

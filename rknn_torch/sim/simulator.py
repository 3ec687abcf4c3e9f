"""The simulated "real" plant used in closed loop.

Same plant class as the model, but with the *true* parameters — fixed or a function of time
(the paper's uncertain cases, section 5.1.3 and 5.2.3) — and finer integration: ``substeps``
RK steps per sampling period, the input held over the period (zero-order hold, the paper's
τ = T_s continuation period). After every substep the state is kept inside the plant's
physical bounds (levels ≥ 0, concentrations ≥ 0): a physical clamp, not a numerical trick.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .._checks import check_shape
from ..compile_options import compile_graph, warn_compile_failed
from ..integrators import RK4, ButcherTableau, get_tableau, rk_advance
from ..plants.base import Plant

ParamLaw = Callable[[float], torch.Tensor]
"""``t -> p (B, n_p)``: the true parameters at time ``t`` (plant time unit)."""


class PlantSimulator:
    """Advance the true plant over one sampling period.

    Args:
        plant: the plant (for the three tanks, typically with ``flow_eps=0``: the exact flows).
        params: true parameters, a ``(B, n_p)`` tensor or a :data:`ParamLaw` ``t -> (B, n_p)``.
        substeps: RK steps per sampling period (≥ 1); 10 by default.
        tableau: RK scheme; RK4 by default.
        T_s: sampling period; ``plant.T_s`` by default.
    """

    def __init__(
        self,
        plant: Plant,
        params: torch.Tensor | ParamLaw,
        substeps: int = 10,
        tableau: ButcherTableau | str = RK4,
        T_s: float | None = None,
    ) -> None:
        if substeps < 1:
            raise ValueError(f"substeps must be ≥ 1, got {substeps}")
        self.plant = plant
        self.params = params
        self.substeps = int(substeps)
        self.tableau = get_tableau(tableau) if isinstance(tableau, str) else tableau
        self.T_s = float(plant.T_s if T_s is None else T_s)
        self._compiled_advance: Callable | None = None  # compile()

    def params_at(self, t: float) -> torch.Tensor:
        """True parameters at time ``t``: ``(B, n_p)``."""
        p = self.params(t) if callable(self.params) else self.params
        check_shape("true params", p, ("B", self.plant.n_p))
        return p

    @torch.no_grad()
    def step(self, x: torch.Tensor, u: torch.Tensor, t: float) -> torch.Tensor:
        """State at ``t + T_s`` from the state ``x (B, n_x)`` at ``t`` and the held ``u (B, n_u)``."""
        self.plant.check_inputs(x, u)
        if callable(self.params):  # time-varying: held over each substep
            h = self.T_s / self.substeps
            for i in range(self.substeps):
                dyn = self.plant.hold(u, self.params_at(t + i * h))
                x = self.plant.clip_x(rk_advance(dyn.f, x, h, self.tableau))
            return x
        p = self.params_at(t)
        if self._compiled_advance is not None:
            try:
                return self._compiled_advance(x, u, p)
            except Exception as err:  # noqa: BLE001 - any compile failure: integrate eagerly, say so once
                self._compiled_advance = None
                warn_compile_failed("plant simulation", err, "integrating eagerly")
        return self._advance(x, u, p)

    def _advance(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``substeps`` RK steps with the parameters ``p (B, n_p)`` and ``u`` held."""
        dyn = self.plant.hold(u, p)
        h = self.T_s / self.substeps
        for _ in range(self.substeps):
            x = self.plant.clip_x(rk_advance(dyn.f, x, h, self.tableau))
        return x

    def compile(self, **options) -> PlantSimulator:
        """Compile the sampling period's integration (fixed true parameters; a time-varying law
        stays eager) with ``torch.compile`` as :meth:`rknn_torch.control.ControllerBase.compile`
        does the controller's step: one graph, the same inductor options, one warning and eager
        integration if compiling fails. Not bit-identical to the eager integration (inductor
        reorders floating-point operations); returns self."""
        device = None if callable(self.params) else self.params.device
        self._compiled_advance = compile_graph(self._advance, device, **options)
        return self

    def measure(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Noise-free outputs ``y (B, n_y)``."""
        return self.plant.g(x, u)

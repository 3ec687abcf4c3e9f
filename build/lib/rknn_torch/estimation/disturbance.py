"""Offset-free estimation: the plant model augmented with a constant output disturbance.

The standard construction of offset-free model predictive control (Muske & Badgwell, J. Process
Control 12, 2002; Pannocchia & Rawlings, AIChE J. 49, 2003): the model used by the EKF and the
K-step prediction gets n_y more states d, constant in the model, that add to the outputs,

    x[n+1] = f̂(x[n], u[n], θ),   d[n+1] = d[n],   y[n] = g(x[n], u[n−1]) + d[n],

and the EKF estimates them with the rest. A mismatch the model does not have (an unmodelled or
drifting parameter, a sensor bias) then ends up in d̂ instead of in a biased x̂, and since the
prediction ŷ[n+k] = g(x̂[n+k]) + d̂ is driven to r, the steady state satisfies y = r exactly: no
offset. The augmented system is detectable when (A, C) is and the plant has no integrator
(det(I − A) ≠ 0), true of the built-in plants at their operating points.

:class:`OutputDisturbance` is that model as a :class:`~rknn_torch.plants.Plant`, so the RK model,
the RK-EKF, the parameter estimator and the prediction run on it unchanged; its partials are the
plant's padded with the disturbance's zeros and identities.
"""

from __future__ import annotations

import torch

from ..plants.base import HeldDynamics, Plant, Signal


class OutputDisturbance(Plant):
    """``plant`` with n_y constant output-disturbance states appended (module docstring).

    States: the plant's, then ``d_<output>`` in the outputs' units; inputs, outputs, parameters,
    bounds and scales are the plant's. Not registered: it is built by the controller
    (``ekf.disturbance="output"``), never by name.
    """

    def __init__(self, plant: Plant) -> None:
        super().__init__()
        self.base = plant
        self._nx = plant.n_x

    def __getattr__(self, name: str):
        # every class attribute the wrapper does not define (bounds, scales, T_s, …) is the plant's
        try:
            return super().__getattr__(name)
        except AttributeError:
            base = self.__dict__.get("_modules", {}).get("base")
            if base is None:
                raise
            return getattr(base, name)

    # the metadata that changes -------------------------------------------------------------------
    @property
    def name(self) -> str:  # type: ignore[override]
        return self.base.name

    @property
    def states(self) -> tuple[Signal, ...]:  # type: ignore[override]
        return self.base.states + tuple(
            Signal(f"d_{s.name}", s.unit, f"output disturbance on {s.name}") for s in self.base.outputs
        )

    @property
    def x0(self) -> tuple[float, ...]:  # type: ignore[override]
        return tuple(self.base.x0) + (0.0,) * self.base.n_y

    @property
    def x_min(self) -> tuple[float | None, ...]:  # type: ignore[override]
        return tuple(self.base.x_min) + (None,) * self.base.n_y

    @property
    def x_max(self) -> tuple[float | None, ...]:  # type: ignore[override]
        return tuple(self.base.x_max) + (None,) * self.base.n_y

    @property
    def output_states(self):  # type: ignore[override]
        return None  # y = g(x) + d is no selection of states

    # the model ------------------------------------------------------------------------------------
    def f(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """``(f(x, u, p), 0)``: the plant's dynamics and a constant disturbance."""
        nx = self._nx
        return torch.cat([self.base.f(x[:, :nx], u, p), torch.zeros_like(x[:, nx:])], dim=1)

    def f_jac(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        return _pad(self.base.f_jac(x[:, : self._nx], u, p, wrt), x, self.base.n_y)

    def hold(self, u: torch.Tensor, p: torch.Tensor) -> HeldDynamics:
        return _HeldDisturbance(self, self.base.hold(u, p))

    def g(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``g(x, u) + d``."""
        nx = self._nx
        return self.base.g(x[:, :nx], u) + x[:, nx:]

    def g_jac(
        self, x: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        nx = self._nx
        y, H, gu = self.base.g_jac(x[:, :nx], u)
        eye = torch.eye(self.base.n_y, dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)
        return y + x[:, nx:], torch.cat([H, eye], dim=2), gu

    def steady_state(self, batch: int = 1, dtype=torch.float64, device="cpu"):
        x0, u0 = self.base.steady_state(batch, dtype, device)
        return torch.cat([x0, torch.zeros(batch, self.base.n_y, dtype=dtype, device=device)], dim=1), u0


def _pad(parts, x: torch.Tensor, n_d: int):
    """The plant's ``(f, ∂f/∂x, ∂f/∂wrt)`` for the augmented state: d's rows 0, ∂f/∂d = 0."""
    f, fx, fw = parts
    B = x.shape[0]
    zero_rows = torch.zeros(B, n_d, dtype=x.dtype, device=x.device)
    f = torch.cat([f, zero_rows], dim=1)
    nx = fx.shape[1]
    fx = torch.cat([torch.cat([fx, x.new_zeros(B, nx, n_d)], dim=2), x.new_zeros(B, n_d, nx + n_d)], dim=1)
    if fw is not None:
        fw = torch.cat([fw, x.new_zeros(B, n_d, fw.shape[2])], dim=1)
    return f, fx, fw


class _HeldDisturbance(HeldDynamics):
    """The plant's held dynamics with the constant disturbance appended."""

    def __init__(self, plant: OutputDisturbance, inner: HeldDynamics) -> None:
        super().__init__(plant, inner.u, inner.p)
        self.inner, self._nx, self._nd = inner, plant.base.n_x, plant.base.n_y

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.inner.f(x[:, : self._nx]), torch.zeros_like(x[:, self._nx :])], dim=1)

    def f_jac(self, x: torch.Tensor, wrt: str = "x"):
        return _pad(self.inner.f_jac(x[:, : self._nx], wrt), x, self._nd)

"""The Runge–Kutta model of a plant (paper section 3.1 and 3.4).

``RKModel`` discretises a :class:`~rknn_torch.plants.Plant` with an explicit RK scheme over one
sampling period T_s:

    x̂[n+1] = f̂(x̂[n], u[n], θ)                      (eqs. 19, 21–25)
    ŷ[n+1] = g(x̂[n+1], u[n])                        (eq. 20)

and rolls it out K steps with the input held (eqs. 45–49):

    x̂[n+k] = f̂(x̂[n+k−1], u[n], θ),  ŷ[n+k] = g(x̂[n+k], u[n]),  k = 1..K.

Decision (docs/decisions.md): eq. (45) writes ``g(x̂[n+k−1], u[n])`` but eqs. (48)–(50) and (20) use
x̂[n+k]; we use x̂[n+k], so ŷ[n+1] already reacts to u[n] through the dynamics.

``substeps`` splits T_s into equal RK steps (the model default is 1, as in the paper).
"""

from __future__ import annotations

import torch
from torch import nn

from ._checks import check_shape
from .integrators import RK4, ButcherTableau, get_tableau, rk_advance, rk_advance_sensitivity
from .ops import baddbmm
from .plants.base import HeldDynamics, Plant


class RKModel(nn.Module):
    """Discrete-time RK model ``x̂[n+1] = f̂(x̂[n], u[n], θ)`` of ``plant`` over ``T_s``.

    Args:
        plant: the continuous-time plant.
        T_s: sampling period (plant time unit); defaults to ``plant.T_s``.
        tableau: RK scheme (instance or name); RK4 by default.
        substeps: RK steps per sampling period.
    """

    def __init__(
        self,
        plant: Plant,
        T_s: float | None = None,
        tableau: ButcherTableau | str = RK4,
        substeps: int = 1,
    ) -> None:
        super().__init__()
        if substeps < 1:
            raise ValueError(f"substeps must be ≥ 1, got {substeps}")
        self.plant = plant
        self.T_s = float(plant.T_s if T_s is None else T_s)
        if self.T_s <= 0:
            raise ValueError(f"T_s must be > 0, got {self.T_s}")
        self.tableau = get_tableau(tableau) if isinstance(tableau, str) else tableau
        self.substeps = int(substeps)

    def step(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """One sampling period: ``x̂[n+1] (B, n_x)`` from ``x̂[n] (B, n_x)``, ``u[n] (B, n_u)``,
        ``θ (B, n_p)`` — eq. (25)."""
        return self._advance(self.plant.hold(u, p), x)

    def _advance(self, dyn: HeldDynamics, x: torch.Tensor) -> torch.Tensor:
        """One sampling period of the held dynamics ``dyn`` (its substeps)."""
        h = self.T_s / self.substeps
        for _ in range(self.substeps):
            x = rk_advance(dyn.f, x, h, self.tableau)
        return x

    def forward(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Checked :meth:`step`."""
        self.plant.check_inputs(x, u, p)
        return self.step(x, u, p)

    def rollout(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, horizon: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """K-step prediction with ``u`` held (eqs. 45–49).

        Args:
            x: x̂[n] ``(B, n_x)``; u: u[n] ``(B, n_u)``, held; p: θ ``(B, n_p)``; horizon: K ≥ 1.
        Returns:
            ``x_pred (B, K, n_x)`` = x̂[n+1..n+K] and ``y_pred (B, K, n_y)`` = ŷ[n+1..n+K].
        """
        if horizon < 1:
            raise ValueError(f"horizon K must be ≥ 1, got {horizon}")
        xs, ys = [], []
        dyn = self.plant.hold(u, p)  # u and θ held over the horizon: their terms computed once
        for _ in range(horizon):
            x = self._advance(dyn, x)
            xs.append(x)
            ys.append(self.plant.g(x, u))
        return torch.stack(xs, dim=1), torch.stack(ys, dim=1)

    def step_sensitivity(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        p: torch.Tensor,
        wrt: str,
        s: torch.Tensor | None = None,
        index: list[int] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One sampling period with its forward sensitivity (substeps chained).

        ``wrt="x"``: A = ∂x̂[n+1]/∂x̂[n] (eqs. 30–36); ``"p"``: ∂x̂[n+1]/∂θ for the columns
        ``index`` (eqs. 38–44); ``"u"``: ∂x̂[n+1]/∂u[n] given ``s = ∂x̂[n]/∂u`` (eqs. 50–55).
        See :func:`~rknn_torch.integrators.rk_advance_sensitivity`. Returns ``(x̂[n+1], S⁺)``.
        """
        return self._advance_sensitivity(self.plant.hold(u, p), x, wrt, s, index)

    def _advance_sensitivity(
        self,
        dyn: HeldDynamics,
        x: torch.Tensor,
        wrt: str,
        s: torch.Tensor | None = None,
        index: list[int] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`step_sensitivity` of the held dynamics ``dyn``."""
        h = self.T_s / self.substeps
        for _ in range(self.substeps):
            x, s = rk_advance_sensitivity(dyn.f_jac, x, h, wrt, s, index, self.tableau)
        return x, s

    def rollout_sensitivity(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, horizon: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`rollout` with the output sensitivities to the held input — eqs. (45)–(55).

        Returns ``x_pred (B, K, n_x)``, ``y_pred (B, K, n_y)`` and
        ``dy_du (B, K, n_y, n_u)`` = ∂ŷ[n+k]/∂u[n] = H ∂x̂[n+k]/∂u[n] (+ ∂g/∂u).
        """
        if horizon < 1:
            raise ValueError(f"horizon K must be ≥ 1, got {horizon}")
        plant = self.plant
        sel = plant.output_states
        xs, ys, dys = [], [], []
        s = None
        dyn = plant.hold(u, p)
        for _ in range(horizon):
            x, s = self._advance_sensitivity(dyn, x, "u", s)
            xs.append(x)
            if sel is not None:  # y = x[:, sel]: H S is a row selection
                ys.append(plant.g(x, u))
                dys.append(s[:, list(sel)])
            else:
                y, H, gu = plant.g_jac(x, u)
                ys.append(y)
                dys.append(H @ s if gu is None else baddbmm(gu, H, s))
        return torch.stack(xs, dim=1), torch.stack(ys, dim=1), torch.stack(dys, dim=1)

    def checked_rollout(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, horizon: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`rollout` with shape and dtype checks at the boundary."""
        self.plant.check_inputs(x, u, p)
        return self.rollout(x, u, p, horizon)


def expand_params(p: torch.Tensor, batch: int, n_p: int) -> torch.Tensor:
    """Accept ``(n_p,)`` or ``(B, n_p)`` parameters and return ``(B, n_p)``."""
    if p.dim() == 1:
        check_shape("p", p, (n_p,))
        return p.expand(batch, -1)
    check_shape("p", p, (batch, n_p))
    return p

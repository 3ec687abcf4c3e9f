"""RK-model NMPC: Iplikci's mechanism (the paper's reference [39]) without the network.

Same RK model, RK-EKF, RK estimator, horizon K, λ and bound penalty κ as the RK-NN loop (all
from ``config.controller``), and the same objective (eq. 2, :class:`PredictionProblem`: K-step
prediction with u held, √λ(u − u[n−1]) rows, √κ bound rows). The control is found by the
second-order (Gauss–Newton) step on u alone, eqs. (7)–(13), iterated ``iterations`` times per
sampling step from u*[n−1]:

    u⁽⁰⁾ = u*[n−1],   u⁽ⁱ⁺¹⁾ = clip(u⁽ⁱ⁾ + δu(u⁽ⁱ⁾)),   δu = −(J_mᵀJ_m + ηI)⁻¹ J_mᵀ ê   (10–13)
    u*[n] = u⁽ᴵ⁾

u[n−1] in the Δu rows is the **applied** u*[n−1] (the NMPC has no network output of its own).

Safeguard (a decision): a candidate whose objective is non-finite is rejected (that environment
keeps u⁽ⁱ⁾ for the rest of the step) — the Van de Vusse RK4 model with one step per T_s diverges
for F/V ≳ 220 1/h (see ``plants/van_de_vusse.py``), and the clip allows 500. With
``monotone=True`` a candidate that does not lower F is rejected too and the next try halves the
step (backtracking); off by default (Iplikci's plain iteration).

Recorded: ``u_nn`` = the final u⁽ᴵ⁾ (before the loop's own clamp, already in [0, 1]),
``du`` = u⁽ᴵ⁾ − u*[n−1], the total correction of the step, ``F`` = the objective at u⁽ᴵ⁾.
Timing: the whole iteration (prediction, J_m, solve) under ``prediction``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..clock import clock
from ..config import RKNNConfig
from ..control.base import ControllerBase, LawOutput, StepContext
from ..control.objective import PredictionProblem, correction, objective
from ..plants import Plant


@dataclass
class NMPCConfig:
    """Settings of the RK-model NMPC (the objective's K, λ, κ come from ``config.controller``)."""

    iterations: int = 3  # Gauss–Newton steps on u per sampling step
    monotone: bool = False  # reject candidates that do not lower F (backtracking by halving)
    reg: float | None = None  # relative regularisation η of J_mᵀJ_m; None → controller.correction_reg

    def validate(self) -> None:
        if self.iterations < 1:
            raise ValueError(f"nmpc_rk.iterations: must be ≥ 1, got {self.iterations}")
        if self.reg is not None and self.reg < 0:
            raise ValueError(f"nmpc_rk.reg: must be ≥ 0, got {self.reg}")


class NMPCController(ControllerBase):
    """The RK-model NMPC (see the module docstring): the RK-NN controller's observer, model and
    objective, the control found by Gauss–Newton on u alone.

    Args: ``plant``, ``config`` (controller K, λ, κ, preview, correction_reg; EKF, estimator, model)
    and the keywords of :class:`~rknn_torch.control.base.ControllerBase`; ``settings`` the NMPC's
    own (:class:`NMPCConfig`).
    """

    name = "nmpc_rk"

    def __init__(
        self,
        plant: str | Plant,
        config: RKNNConfig | None = None,
        settings: NMPCConfig | None = None,
        *,
        batch: int = 1,
        x0: torch.Tensor | Sequence[float] | None = None,
        u0: torch.Tensor | Sequence[float] | None = None,
        noise_std: Sequence[float] | None = None,
        estimate: Sequence[str] = (),
        dtype: str | torch.dtype = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(
            plant,
            config,
            batch=batch,
            x0=x0,
            u0=u0,
            noise_std=noise_std,
            estimate=estimate,
            dtype=dtype,
            device=device,
        )
        self.settings = settings or NMPCConfig()
        self.settings.validate()
        cc = self.config.controller
        reg = self.settings.reg
        self.reg = float(cc.correction_reg if reg is None else reg)
        self.sqrt_lam = torch.tensor(
            cc.lam_values(self.plant.n_u), dtype=self.dtype, device=self.device
        ).sqrt()
        self.sqrt_bound = cc.bound_penalty**0.5
        self.reset()

    def _law(self, ctx: StepContext) -> LawOutput:
        t0 = clock()
        s = self.settings
        u0 = self.u_prev
        problem = PredictionProblem(
            self.model,
            ctx.x_hat,
            self.observer.p_hat,
            ctx.r_s[:, 1:],
            u0,
            self.sqrt_lam,
            self.sqrt_bound,
            self.config.model.derivatives,
        )
        u = u0.clone()
        alpha = torch.ones(u.shape[0], 1, dtype=u.dtype, device=u.device)
        F = torch.empty(0)
        for _ in range(s.iterations):
            e, jm = problem.residual_and_jacobian(u)
            F_u = objective(e)
            du = correction(e, jm, self.reg)
            cand = torch.clamp(u + alpha * du, 0.0, 1.0)
            F_c = objective(problem.residual(cand))
            accept = torch.isfinite(F_c) & torch.isfinite(cand).all(-1)
            if s.monotone:
                accept &= F_c <= F_u
            u = torch.where(accept.unsqueeze(-1), cand, u)
            F = torch.where(accept, F_c, F_u)
            alpha = torch.where(accept.unsqueeze(-1), torch.ones_like(alpha), 0.5 * alpha)
        ms = (clock() - t0) * 1e3
        return LawOutput(u=torch.clamp(u, 0.0, 1.0), u_nn=u, du=u - u0, F=F, times={"prediction": ms})

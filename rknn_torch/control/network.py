"""The RK-NN controller: a Runge–Kutta integration of an RBF "control dynamics" (eqs. 61–63).

    u[n] = u[n−1] + T_c/6 (K1 + 2K2 + 2K3 + K4)                                  (62)
    K_m  = N_u([u[n−1] + a_m T_c K_{m−1}; Ω[n]], Θ)                              (63)

i.e. one explicit RK step of ``du/dt = N_u([u; Ω], Θ)`` of size T_c from u[n−1], with Ω[n]
held — which is exactly :func:`rknn_torch.integrators.rk_step` with the state u, the held
input Ω and the parameters Θ. The four subnets share their weights (section 4.1).

All signals are in the controller's scaled coordinates (u ∈ [0, 1] by the bounds).
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_shape
from ..autodiff import batched_jacobian, check_method
from ..integrators import RK4, ButcherTableau, get_tableau, rk_advance, rk_combine
from .rbf import FixedFeatures, RBFLayout, RBFWeights, rbf_eval, rbf_partials, theta_gradient


class RKNNNetwork(nn.Module):
    """The RK-NN network: the batched control law ``u[n] = f_NN(Θ, C[n])``.

    Args:
        n_u: R, the number of control inputs.
        n_features: N, the length of ``C[n]`` (u[n−1] first, then Ω[n]).
        neurons: S, RBF neurons.
        T_c: the controller's RK step size (dimensionless: u is scaled); a float, or a
            per-environment ``(B, 1)`` tensor (the vectorised sweep).
        tableau: RK scheme of the controller (RK4 in the paper).
        rest_map: ``P (N − R, N − R)`` or None (the paper's network). With P, the network is
            *offset-free*: every slope is N_u([u; Ω]) − N_u([u; Ω°]) with Ω° = Ω Pᵀ the features
            of the loop at rest at its reference (:meth:`FeatureSpec.rest_map
            <rknn_torch.control.features.FeatureSpec.rest_map>`), so at rest (Ω = Ω°) the network
            holds u[n−1] whatever Θ is — as the cold start and the embedded PI law do — and its
            rest gain (:func:`~rknn_torch.control.diagnostics.rest_gain`) is 0. Not in the paper:
            a network fitted to the nominal model's K-step optimum learns to pull u toward that
            model's steady input at rest, which a plant off its model does not share
            (a frozen prior law, :mod:`~rknn_torch.control.prior`; docs/pretraining.md, "A prior that
            holds at rest").
    """

    def __init__(
        self,
        n_u: int,
        n_features: int,
        neurons: int = 2,
        T_c: float | torch.Tensor = 1.0,
        tableau: ButcherTableau | str = RK4,
        rest_map: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if n_features <= n_u:
            raise ValueError(f"n_features ({n_features}) must exceed n_u ({n_u}): C[n] = [u[n−1]; Ω[n]]")
        if bool((torch.as_tensor(T_c) <= 0).any()):
            raise ValueError(f"T_c must be > 0, got {T_c}")
        self.layout = RBFLayout(S=neurons, R=n_u, N=n_features)
        self.T_c = T_c if isinstance(T_c, torch.Tensor) else float(T_c)
        self.tableau = get_tableau(tableau) if isinstance(tableau, str) else tableau
        if rest_map is not None:
            check_shape("rest_map", rest_map, (n_features - n_u, n_features - n_u))
        self.rest_map = rest_map

    @property
    def offset_free(self) -> bool:
        """Whether every slope is taken relative to the rest features (``rest_map``)."""
        return self.rest_map is not None

    def _fixed(self, wts: RBFWeights, omega: torch.Tensor) -> tuple[FixedFeatures, FixedFeatures | None]:
        """Ω[n]'s part of the distances, and the rest features' (None for the paper's network)."""
        fixed = FixedFeatures.of(wts, omega)
        if self.rest_map is None:
            return fixed, None
        return fixed, FixedFeatures.of(wts, omega @ self.rest_map.to(omega).T)

    @property
    def Z(self) -> int:
        return self.layout.Z

    def control(self, theta: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Eq. (62)–(63) without checks (the hot path): ``u[n] (B, R)``."""
        R = self.layout.R
        wts = RBFWeights.from_theta(self.layout, theta)  # split Θ once for all stages
        fixed, rest = self._fixed(wts, c[:, R:])  # Ω[n]: the same at every stage
        if rest is None:
            return rk_advance(lambda u: rbf_eval(wts, u, fixed), c[:, :R], self.T_c, self.tableau)
        return rk_advance(
            lambda u: rbf_eval(wts, u, fixed) - rbf_eval(wts, u, rest), c[:, :R], self.T_c, self.tableau
        )

    def control_jacobian(
        self, theta: torch.Tensor, c: torch.Tensor, method: str = "analytic"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``u[n] (B, R)`` and ``G = ∂u[n]/∂Θ (B, R, Z)`` — eqs. (62)–(63) differentiated (72–76).

        ``method="autograd"`` gives the same by ``torch.func`` (the reference, see
        :mod:`rknn_torch.jacobians`); the default is the recursion below.

        The chain rule through the controller's RK stages (u[n−1] and Ω[n] do not depend on Θ):

            u_i = u[n−1] + T_c Σ_j a_ij K_j,        U_i = T_c Σ_j a_ij dK_j
            dK_i = ∂N/∂u(u_i) U_i + ∂N/∂Θ(u_i),     G = T_c Σ_i b_i dK_i

        Every dK_i is a combination Σ_l L_il ∂N/∂Θ(u_l) with R × R coefficients
        (L_ii = I, L_il = ∂N/∂u(u_i) T_c Σ_j a_ij L_jl), so G = Σ_l C_l ∂N/∂Θ(u_l) with
        C_l = T_c Σ_i b_i L_il: the recursion runs on R × R matrices, and G is assembled once
        from the RBF factors (:func:`~rknn_torch.control.rbf.theta_gradient`) — no (R × Z)
        tensor per stage. ``tests/test_rbf_controller.py`` compares G with ``torch.func`` and
        with finite differences.

        Offset-free (``rest_map``): N = N(·; Ω) − N(·; Ω°) with Ω° independent of Θ, so ∂N/∂u and
        ∂N/∂Θ are the two evaluations' differences, and G is the same sum assembled twice — at Ω
        and at Ω° with the same C_l — and subtracted.
        """
        check_method(method)
        if method == "autograd":
            g, u = batched_jacobian(lambda th: self.control(th, c), theta)
            return u, g
        R = self.layout.R
        tab = self.tableau
        wts = RBFWeights.from_theta(self.layout, theta)
        u0 = c[:, :R]
        fixed, rest = self._fixed(wts, c[:, R:])
        tc = self.T_c.unsqueeze(-1) if isinstance(self.T_c, torch.Tensor) else self.T_c  # (B, 1, 1)
        eye = torch.eye(R, dtype=c.dtype, device=c.device).expand(c.shape[0], R, R)
        parts, rest_parts, slopes = [], [], []  # slopes[i]: K_i (B, R), as control() forms it
        L: list[list[torch.Tensor | None]] = []  # L[i][l] (B, R, R); None = 0
        for i in range(tab.stages):
            ui = rk_combine(u0, slopes, tab.a[i], self.T_c)  # control()'s stage input
            q = rbf_partials(wts, ui, fixed)
            d_in = q.d_in
            if rest is None:
                slopes.append(q.k)
            else:
                q0 = rbf_partials(wts, ui, rest)
                slopes.append(q.k - q0.k)
                d_in = d_in - q0.d_in
                rest_parts.append(q0)
            row: list[torch.Tensor | None] = []
            for l in range(i):  # L_il = ∂N/∂u(u_i) · T_c Σ_j a_ij L_jl
                p_il = None
                for j, aij in enumerate(tab.a[i]):
                    if aij != 0.0 and l <= j and L[j][l] is not None:
                        term = (tc * aij) * L[j][l]
                        p_il = term if p_il is None else p_il + term
                row.append(None if p_il is None else d_in @ p_il)
            row.append(eye)
            L.append(row)
            parts.append(q)
        coef = []
        for l in range(tab.stages):
            c_l = None
            for i in range(l, tab.stages):
                if tab.b[i] != 0.0 and L[i][l] is not None:
                    term = tab.b[i] * L[i][l]
                    c_l = term if c_l is None else c_l + term
            coef.append(tc * c_l if c_l is not None else torch.zeros_like(eye))
        u = rk_combine(u0, slopes, tab.b, self.T_c)  # bit-identical to control()
        g = theta_gradient(self.layout, coef, parts, wts, fixed)
        if rest is not None:
            g = g - theta_gradient(self.layout, coef, rest_parts, wts, rest)
        return u, g

    def forward(self, theta: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``u[n] (B, R)`` from weights ``Θ (B, Z)`` and features ``C[n] (B, N)``."""
        check_shape("theta", theta, ("B", self.Z))
        check_shape("features", c, (theta.shape[0], self.layout.N))
        return self.control(theta, c)

    def init_weights(
        self,
        normals: torch.Tensor,
        sigma0: float | torch.Tensor = 4.0,
        center_scale: float | torch.Tensor = 0.5,
        weight_scale: float | torch.Tensor = 0.0,
        center_offset: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Initial ``Θ (B, Z)`` from standard normals ``normals (B, R·S + S·N)``.

        Decision (the paper gives no initial weights): output weights W = ``weight_scale``·N(0,1)
        (0 by default, so the network starts by holding u[n−1] and δu does the first moves, as in
        the paper's figures); centres ρ = ``center_offset`` (``(N,)`` or ``(B, N)``) + ``center_scale``·N(0,1); widths σ0.
        The caller supplies the normals (the loop draws them per environment from
        :func:`rknn_torch.noise.counter_normal`, so environment i's Θ0 does not depend on B).
        ``sigma0``, ``center_scale`` and ``weight_scale`` may be scalars or per-environment ``(B,)``.
        """
        S, R, N = self.layout.S, self.layout.R, self.layout.N
        check_shape("normals", normals, ("B", R * S + S * N))
        batch = normals.shape[0]

        def per_env(v: float | torch.Tensor) -> torch.Tensor:
            return torch.as_tensor(v, dtype=normals.dtype, device=normals.device).reshape(-1, 1, 1)

        if bool((per_env(sigma0) <= 1e-3).any()):
            raise ValueError(f"sigma0 must exceed σ_min = 1e-3, got {sigma0}")
        w = per_env(weight_scale) * normals[:, : R * S].reshape(batch, R, S)
        rho = per_env(center_scale) * normals[:, R * S :].reshape(batch, S, N)
        if center_offset is not None:  # (N,) for every environment or (B, N) one each
            rho = rho + center_offset.to(normals).reshape(-1, 1, N)
        sigma = per_env(sigma0).reshape(-1, 1).expand(batch, S)
        return self.layout.join(w, rho, sigma)

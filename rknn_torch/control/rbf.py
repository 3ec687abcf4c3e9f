"""The constituent RBF subnet N_u of the RK-NN controller (paper eqs. 64–68, Fig. 6).

    K_{m,u_r} = N_{u_r}(C_m, Θ) = Σ_i w_{r,i} exp(−‖C_m − ρ_i‖² / σ_i²)      (64)–(65)

Θ is flat per environment, ``(B, Z)`` with ``Z = S(R + N + 1)``, in the paper's order (68):

    Θ = [w_11 … w_1S, …, w_R1 … w_RS | ρ_11 … ρ_1N, …, ρ_S1 … ρ_SN | s_1 … s_S]

Decision: the last S entries are not σ itself but an unconstrained ``s`` with

    σ = σ_min + softplus(s),   σ_min = 1e-3 (scaled units),

so a neuron's width can never reach 0 (the Gaussian would become a delta and its
derivatives blow up) however the LM step moves Θ. ``∂σ/∂s = sigmoid(s)``; the paper's
∂/∂σ of eq. (76) composes with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

SIGMA_MIN = 1e-3


def sigma_from_raw(s: torch.Tensor) -> torch.Tensor:
    """Positive width ``σ = σ_min + softplus(s)``."""
    return SIGMA_MIN + F.softplus(s)


def raw_from_sigma(sigma: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`sigma_from_raw` (σ > σ_min)."""
    z = sigma - SIGMA_MIN
    if bool((z <= 0).any()):
        raise ValueError(f"every σ must exceed σ_min = {SIGMA_MIN}")
    return z + torch.log(-torch.expm1(-z))


@dataclass(frozen=True)
class RBFLayout:
    """Sizes of the RBF subnet: S neurons, R outputs (inputs of the plant), N features."""

    S: int
    R: int
    N: int

    def __post_init__(self) -> None:
        for k in ("S", "R", "N"):
            if getattr(self, k) < 1:
                raise ValueError(f"RBF layout: {k} must be ≥ 1, got {getattr(self, k)}")

    @property
    def Z(self) -> int:
        """Number of weights, ``S (R + N + 1)``."""
        return self.S * (self.R + self.N + 1)

    def split(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Flat ``Θ (B, Z)`` → ``W (B, R, S)``, ``ρ (B, S, N)``, ``σ (B, S)``."""
        S, R, N = self.S, self.R, self.N
        w = theta[:, : R * S].reshape(-1, R, S)
        rho = theta[:, R * S : R * S + S * N].reshape(-1, S, N)
        sigma = sigma_from_raw(theta[:, R * S + S * N :])
        return w, rho, sigma

    def join(self, w: torch.Tensor, rho: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """``W (B, R, S)``, ``ρ (B, S, N)``, ``σ (B, S)`` → flat ``Θ (B, Z)``."""
        b = w.shape[0]
        return torch.cat([w.reshape(b, -1), rho.reshape(b, -1), raw_from_sigma(sigma)], dim=1)


def rbf_forward(layout: RBFLayout, c: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Eq. (64)–(65): ``K (B, R) = W Ψ(C)`` for features ``c (B, N)`` and weights ``Θ (B, Z)``."""
    w, rho, sigma = layout.split(theta)
    d2 = ((c.unsqueeze(1) - rho) ** 2).sum(-1)  # (B, S)
    psi = torch.exp(-d2 / (sigma * sigma))
    return torch.einsum("brs,bs->br", w, psi)

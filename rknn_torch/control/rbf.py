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


def rbf_forward_jac(
    layout: RBFLayout, c: torch.Tensor, theta: torch.Tensor, n_in: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. (64)–(65) with its partial derivatives (the ingredients of eqs. 72–76).

    With ψ_s = exp(−d_s/σ_s²), d_s = ‖C − ρ_s‖², a_rs = w_rs ψ_s and σ = σ_min + softplus(s):

        ∂K_r/∂w_r's = δ_rr' ψ_s
        ∂K_r/∂ρ_sj  = 2 a_rs (C_j − ρ_sj)/σ_s²
        ∂K_r/∂s_s   = 2 a_rs d_s/σ_s³ · sigmoid(s_s)
        ∂K_r/∂C_j   = −Σ_s ∂K_r/∂ρ_sj

    Unlike eqs. (72)–(75), this keeps the cross terms ∂K_r/∂(·) of the other outputs' weights
    (zero for w, non-zero for ρ and σ, which all outputs share).

    Args:
        c: features ``(B, N)``; theta: ``(B, Z)``; n_in: how many leading features to
            differentiate by (the controller needs only the u part, n_in = R).
    Returns:
        ``K (B, R)``, ``∂K/∂Θ (B, R, Z)`` in Θ's layout (68), ``∂K/∂C[:, :n_in] (B, R, n_in)``.
    """
    S, R, N = layout.S, layout.R, layout.N
    w, rho, sigma = layout.split(theta)
    diff = c.unsqueeze(1) - rho  # (B, S, N)
    d2 = (diff * diff).sum(-1)  # (B, S)
    inv = 1.0 / (sigma * sigma)
    psi = torch.exp(-d2 * inv)  # (B, S)
    a = w * psi.unsqueeze(1)  # (B, R, S)
    k = a.sum(-1)
    B = c.shape[0]
    d_w = torch.zeros(B, R, R, S, dtype=c.dtype, device=c.device)
    d_w.diagonal(dim1=1, dim2=2).copy_(psi.unsqueeze(-1).expand(B, S, R))
    g = (2.0 * inv).unsqueeze(-1) * diff  # (B, S, N): ∂(−d_s/σ_s²)/∂ρ_sj
    d_rho = a.unsqueeze(-1) * g.unsqueeze(1)  # (B, R, S, N)
    d_s = a * (2.0 * d2 * inv / sigma * torch.sigmoid(theta[:, R * S + S * N :])).unsqueeze(1)  # (B, R, S)
    d_theta = torch.cat([d_w.reshape(B, R, R * S), d_rho.reshape(B, R, S * N), d_s], dim=2)
    d_c = -(a @ g[:, :, :n_in])  # (B, R, n_in)
    return k, d_theta, d_c

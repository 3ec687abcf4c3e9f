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

from ..ops import sum_last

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

    def blocks(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The three blocks of a flat ``Θ (…, Z)`` in the order (68), as views along the last
        dimension: ``W`` flat ``(…, R·S)``, ``ρ`` flat ``(…, S·N)``, raw widths ``s (…, S)`` — the
        one place that knows the offsets (also used on G = ∂u/∂Θ, which has Θ's layout)."""
        S, R, N = self.S, self.R, self.N
        return theta[..., : R * S], theta[..., R * S : R * S + S * N], theta[..., R * S + S * N :]

    def split(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Flat ``Θ (B, Z)`` → ``W (B, R, S)``, ``ρ (B, S, N)``, ``σ (B, S)``."""
        w, rho, raw = self.blocks(theta)
        return w.reshape(-1, self.R, self.S), rho.reshape(-1, self.S, self.N), sigma_from_raw(raw)

    def join(self, w: torch.Tensor, rho: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """``W (B, R, S)``, ``ρ (B, S, N)``, ``σ (B, S)`` → flat ``Θ (B, Z)``."""
        b = w.shape[0]
        return torch.cat([w.reshape(b, -1), rho.reshape(b, -1), raw_from_sigma(sigma)], dim=1)


@dataclass(frozen=True)
class RBFWeights:
    """Θ split into its parts once, for several evaluations at the same weights (the RK stages).

    ``w (B, R, S)``, ``rho (B, S, N)``, ``sigma (B, S)``, ``inv_sigma2 = 1/σ² (B, S)`` and
    ``dsigma = ∂σ/∂s = sigmoid(s) (B, S)``.
    """

    w: torch.Tensor
    rho: torch.Tensor
    sigma: torch.Tensor
    inv_sigma2: torch.Tensor
    dsigma: torch.Tensor

    @classmethod
    def from_theta(cls, layout: RBFLayout, theta: torch.Tensor) -> RBFWeights:
        w, rho, sigma = layout.split(theta)
        raw = layout.blocks(theta)[2]
        return cls(w, rho, sigma, 1.0 / (sigma * sigma), torch.sigmoid(raw))


@dataclass(frozen=True)
class FixedFeatures:
    """The part of the features that all RK stages of one control step share.

    The controller's slope is evaluated at C_i = [u_i; Ω[n]] (eq. 63): u_i changes from stage to
    stage, Ω[n] does not. With C = [v; Ω] (v the first ``n_in`` features), the squared distance
    to a centre splits as ‖C − ρ_s‖² = ‖v − ρ_s^v‖² + ‖Ω − ρ_s^Ω‖², and the second term — most
    of the features (N − R of N) — is computed once here instead of at every stage:
    ``diff = Ω − ρ^Ω (B, S, N − n_in)`` and ``d2 = ‖Ω − ρ^Ω‖² (B, S)``.
    """

    n_in: int
    diff: torch.Tensor
    d2: torch.Tensor

    @classmethod
    def of(cls, wts: RBFWeights, omega: torch.Tensor) -> FixedFeatures:
        """From the prepared weights and the fixed features ``omega (B, N − n_in)``."""
        n_in = wts.rho.shape[-1] - omega.shape[-1]
        diff = omega.unsqueeze(1) - wts.rho[:, :, n_in:]
        return cls(n_in, diff, sum_last(diff * diff))


@dataclass(frozen=True)
class RBFPartials:
    """One evaluation of the subnet with the factors of its partial derivatives (see
    :func:`rbf_partials`): ``k (B, R)``, ``psi (B, S)``, ``a = w ψ (B, R, S)``,
    ``g = 2 (v − ρ^v)/σ² (B, S, n_in)`` (the stage-dependent features only; the fixed ones'
    factor is the same at every stage), ``h = 2 d/σ³ · sigmoid(s) (B, S)`` and
    ``d_in = ∂K/∂v (B, R, n_in)``."""

    k: torch.Tensor
    psi: torch.Tensor
    a: torch.Tensor
    g: torch.Tensor
    h: torch.Tensor
    d_in: torch.Tensor


def _distance2(wts: RBFWeights, v: torch.Tensor, fixed: FixedFeatures) -> tuple[torch.Tensor, torch.Tensor]:
    """``(v − ρ^v (B, S, n_in), ‖C − ρ‖² (B, S))`` for C = [v; Ω]."""
    dv = v.unsqueeze(1) - wts.rho[:, :, : fixed.n_in]
    return dv, fixed.d2 + sum_last(dv * dv)


def rbf_eval(wts: RBFWeights, v: torch.Tensor, fixed: FixedFeatures) -> torch.Tensor:
    """Eq. (64)–(65) at prepared weights: ``K (B, R)`` for the features C = [v; Ω], ``v (B, n_in)``
    and Ω held in ``fixed``."""
    psi = torch.exp(-_distance2(wts, v, fixed)[1] * wts.inv_sigma2)  # (B, S)
    return _output(wts, psi)


def _output(wts: RBFWeights, psi: torch.Tensor) -> torch.Tensor:
    """``K_r = Σ_s w_rs ψ_s (B, R)``: one op sequence for :func:`rbf_eval` and
    :func:`rbf_partials` (bit-identical K, so u from the controller's G pass equals u from
    :meth:`~rknn_torch.control.network.RKNNNetwork.control`)."""
    return (wts.w @ psi.unsqueeze(-1)).squeeze(-1)


def rbf_partials(wts: RBFWeights, v: torch.Tensor, fixed: FixedFeatures) -> RBFPartials:
    """Eq. (64)–(65) and the factors of its partial derivatives (the ingredients of eqs. 72–76).

    With ψ_s = exp(−d_s/σ_s²), d_s = ‖C − ρ_s‖², a_rs = w_rs ψ_s and σ = σ_min + softplus(s):

        ∂K_r/∂w_r's = δ_rr' ψ_s
        ∂K_r/∂ρ_sj  = a_rs g_sj,       g_sj = 2 (C_j − ρ_sj)/σ_s²
        ∂K_r/∂s_s   = a_rs h_s,        h_s = 2 d_s/σ_s³ · sigmoid(s_s)
        ∂K_r/∂C_j   = −Σ_s a_rs g_sj

    Unlike eqs. (72)–(75), this keeps the cross terms ∂K_r/∂(·) of the other outputs' weights
    (zero for w, non-zero for ρ and σ, which all outputs share). C = [v; Ω] with Ω in ``fixed``;
    g and ∂K/∂C are returned for the v part (the controller needs ∂K/∂u only, v = u); g over Ω
    is ``2 fixed.diff/σ²`` at every stage (:func:`theta_gradient` uses it once).
    """
    dv, d2 = _distance2(wts, v, fixed)
    psi = torch.exp(-d2 * wts.inv_sigma2)
    a = wts.w * psi.unsqueeze(1)  # (B, R, S)
    g = (2.0 * wts.inv_sigma2).unsqueeze(-1) * dv  # (B, S, n_in)
    h = 2.0 * d2 * wts.inv_sigma2 / wts.sigma * wts.dsigma
    return RBFPartials(k=_output(wts, psi), psi=psi, a=a, g=g, h=h, d_in=-(a @ g))


def rbf_forward(layout: RBFLayout, c: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Eq. (64)–(65): ``K (B, R) = W Ψ(C)`` for features ``c (B, N)`` and weights ``Θ (B, Z)``."""
    wts = RBFWeights.from_theta(layout, theta)
    return rbf_eval(wts, c[:, : layout.R], FixedFeatures.of(wts, c[:, layout.R :]))


def theta_gradient(
    layout: RBFLayout,
    coef: list[torch.Tensor],
    parts: list[RBFPartials],
    wts: RBFWeights,
    fixed: FixedFeatures,
) -> torch.Tensor:
    """``Σ_l C_l ∂K(l)/∂Θ (B, R', Z)`` for coefficient matrices ``C_l (B, R', R)`` and evaluations
    ``parts[l]`` at C_l = [v_l; Ω] — without forming any ``∂K(l)/∂Θ``: by the structure of
    :func:`rbf_partials`,

        [Σ_l C_l ∂K(l)/∂w]_{r,r's} = Σ_l C_l[r,r'] ψ_l[s]
        [Σ_l C_l ∂K(l)/∂ρ]_{r,sj}  = Σ_l (C_l a_l)[r,s] g_l[s,j]     (j in v)
                                   = (Σ_l C_l a_l)[r,s] g^Ω[s,j]    (j in Ω: g^Ω the same at every l)
        [Σ_l C_l ∂K(l)/∂s]_{r,s}   = Σ_l (C_l a_l)[r,s] h_l[s]

    in Θ's layout (68). The controller's G = ∂u/∂Θ is of this form (see
    :meth:`~rknn_torch.control.network.RKNNNetwork.control_jacobian`). The result is written
    in place (``out=``/``addcmul_``), so it is not itself differentiable by autograd; nothing
    differentiates G (the LM needs it only as a matrix). Under ``torch.compile`` (which cannot
    trace ``out=`` into strided views) the same sums are joined by ``cat`` instead.
    """
    n = fixed.n_in
    B, Rp = coef[0].shape[0], coef[0].shape[1]
    g_fixed = (2.0 * wts.inv_sigma2).unsqueeze(-1) * fixed.diff  # (B, S, N − n)
    if torch.compiler.is_compiling():  # ``out=`` into strided views does not trace: the same sums, joined
        g_w = g_rho_v = g_s = ca_sum = None
        for c_l, q in zip(coef, parts, strict=True):
            ca = c_l @ q.a
            terms = (
                c_l.unsqueeze(-1) * q.psi[:, None, None, :],
                ca.unsqueeze(-1) * q.g.unsqueeze(1),
                ca * q.h.unsqueeze(1),
            )
            if ca_sum is None:
                g_w, g_rho_v, g_s, ca_sum = (*terms, ca)
            else:
                g_w, g_rho_v, g_s, ca_sum = g_w + terms[0], g_rho_v + terms[1], g_s + terms[2], ca_sum + ca
        g_rho = torch.cat([g_rho_v, ca_sum.unsqueeze(-1) * g_fixed.unsqueeze(1)], dim=-1)
        return torch.cat([g_w.reshape(B, Rp, -1), g_rho.reshape(B, Rp, -1), g_s], dim=-1)
    out = torch.empty(B, Rp, layout.Z, dtype=coef[0].dtype, device=coef[0].device)
    g_w, g_rho, g_s = layout.blocks(out)
    g_w = g_w.view(B, Rp, layout.R, layout.S)
    g_rho = g_rho.view(B, Rp, layout.S, layout.N)
    g_rho_v, g_rho_fixed = g_rho[..., :n], g_rho[..., n:]
    ca_sum = None
    for i, (c_l, q) in enumerate(zip(coef, parts, strict=True)):
        ca = c_l @ q.a  # (B, R', S)
        if i == 0:  # the accumulators live in ``out``: one pass, no per-stage (R' × Z) temporaries
            torch.mul(c_l.unsqueeze(-1), q.psi[:, None, None, :], out=g_w)
            torch.mul(ca.unsqueeze(-1), q.g.unsqueeze(1), out=g_rho_v)  # a strided view of ``out``
            torch.mul(ca, q.h.unsqueeze(1), out=g_s)
            ca_sum = ca
        else:
            g_w.addcmul_(c_l.unsqueeze(-1), q.psi[:, None, None, :])
            g_rho_v.addcmul_(ca.unsqueeze(-1), q.g.unsqueeze(1))
            g_s.addcmul_(ca, q.h.unsqueeze(1))
            ca_sum = ca_sum + ca
    torch.mul(ca_sum.unsqueeze(-1), g_fixed.unsqueeze(1), out=g_rho_fixed)
    return out


def rbf_forward_jac(
    layout: RBFLayout, c: torch.Tensor, theta: torch.Tensor, n_in: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. (64)–(65) with its full partial derivatives (see :func:`rbf_partials`).

    Returns ``K (B, R)``, ``∂K/∂Θ (B, R, Z)`` in Θ's layout (68) and ``∂K/∂C[:, :n_in] (B, R, n_in)``.
    """
    wts = RBFWeights.from_theta(layout, theta)
    fixed = FixedFeatures.of(wts, c[:, n_in:])
    q = rbf_partials(wts, c[:, :n_in], fixed)
    eye = torch.eye(layout.R, dtype=c.dtype, device=c.device).expand(c.shape[0], -1, -1)
    return q.k, theta_gradient(layout, [eye], [q], wts, fixed), q.d_in

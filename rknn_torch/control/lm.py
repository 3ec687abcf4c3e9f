"""Levenberg–Marquardt adaptation of the RK-NN weights (paper eqs. 3–6, 69–70).

    Θ⁺ = Θ⁻ + ΔΘ,   ΔΘ = −(JᵀJ + μI)⁻¹ Jᵀ ê,   J = ∂ê/∂Θ  ((QK+R) × Z)          (69)–(70)

Structure (the paper's own eq. 6): ê depends on Θ only through u[n] (R numbers),
so J = J_m G with J_m = ∂ê/∂u (needed for δu anyway) and G = ∂u/∂Θ (R × Z). With
M = J_mᵀJ_m and the push-through identity (μI_Z + GᵀMG)⁻¹Gᵀ = Gᵀ(μI_R + MGGᵀ)⁻¹,

    ΔΘ = −Gᵀ (μ I_R + M G Gᵀ)⁻¹ J_mᵀ ê                                          (structured)

an R × R solve instead of Z × Z. ``jacobian="full"`` builds J by torch.func over Θ and solves
the Z × Z normal equations — the reference the tests compare against.

Damping (the paper gives no rule): per-environment trust-region LM after Nielsen (1999).
The gain ratio ρ = (F(Θ⁻) − F(Θ⁻+ΔΘ)) / (F(Θ⁻) − ‖ê + JΔΘ‖²) decides: ρ > ``accept_ratio``
accepts the step and lowers μ by max(1/3, 1 − (2ρ − 1)³); otherwise the step is rejected, Θ
kept, and μ multiplied by ν (ν doubles on each consecutive rejection). μ stays in
[``mu_min``, ``mu_max``]. A non-finite step or objective is a rejection, counted.
Where F ≤ ε the environment is skipped (step 5.2 of the pseudocode).

Scale (a decision): with ``damping="relative"`` (default) the damping added to JᵀJ is
μ·trace(JᵀJ)/Z, i.e. μ is measured against the mean curvature — the plants' Jacobians differ by
orders of magnitude (‖J_m‖ ≈ 1 for the three tanks, 50–340 for Van de Vusse), and an absolute μ
that is cautious for one is pure Gauss–Newton for the other (whose early full steps drove both
RBF widths to σ_min and the network dead). trace(JᵀJ) = trace(M G Gᵀ) is an R × R quantity, so
the structured solve keeps its size.

Step cap (a decision, found by the 100 000-step soak): μ spends most steps at ``mu_min``
(accepted steps shrink it), i.e. the LM is Gauss–Newton, and once in ~10⁴–10⁵ steps an
ill-conditioned G (a neuron whose ψ ≈ 0) gives a step of ‖ΔΘ‖ ≈ 10³ for a 0.2 % predicted gain;
the gain ratio accepts it and the network is wrecked. ``max_step`` = 1 (scaled units; typical
healthy steps are 0.1–3) caps ‖ΔΘ‖ — a trust-region radius in weight space. The eight paper
scenarios meet every aim with and without it (README "Results"); 0 gives the uncapped eq. (69).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..config import LMConfig
from ..jacobians import batched_jacobian
from ..ops import finite_rows, solve
from .network import RKNNNetwork
from .objective import PredictionProblem, objective


@dataclass
class LMState:
    """Per-environment damping μ and its growth factor ν, plus event counters."""

    mu: torch.Tensor  # (B,)
    nu: torch.Tensor  # (B,)
    rejected: torch.Tensor = field(default=None)  # (B,) long, cumulative
    nonfinite: torch.Tensor = field(default=None)  # (B,) long, cumulative
    stall_run: torch.Tensor = field(default=None)  # (B,) long, consecutive steps with μ at mu_max
    resets: torch.Tensor = field(default=None)  # (B,) long, cumulative stall re-initialisations
    stall_du: torch.Tensor = field(default=None)  # (B,) max |δu| over the current stall run (scaled)
    rest_stalls: torch.Tensor = field(default=None)  # (B,) long, cumulative stalls at rest (Θ kept)

    @classmethod
    def new(cls, batch: int, cfg: LMConfig, dtype: torch.dtype, device) -> LMState:
        z = torch.zeros(batch, dtype=torch.long, device=device)
        return cls(
            mu=torch.full((batch,), cfg.mu0, dtype=dtype, device=device),
            nu=torch.full((batch,), 2.0, dtype=dtype, device=device),
            rejected=z.clone(),
            nonfinite=z.clone(),
            stall_run=z.clone(),
            resets=z.clone(),
            stall_du=torch.zeros(batch, dtype=dtype, device=device),
            rest_stalls=z.clone(),
        )


def lm_direction(
    network: RKNNNetwork,
    problem: PredictionProblem,
    theta: torch.Tensor,
    c: torch.Tensor,
    e: torch.Tensor,
    jm: torch.Tensor,
    mu: torch.Tensor,
    jacobian: str = "structured",
    damping: str = "absolute",
    max_step: float = 0.0,
    damping_floor: float = 0.0,
    g: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The LM step ``ΔΘ (B, Z)`` and the linearised residual ``ê + JΔΘ (B, QK+R)`` at Θ.

    ``e``/``jm`` are ê and J_m at u = f_NN(Θ, C) (used by the structured path); ``g`` = G =
    ∂u/∂Θ at Θ ``(B, R, Z)`` when the caller has it (structured path; computed here otherwise).
    ``damping`` and ``max_step`` as in :class:`LMConfig` (this low-level function defaults to the
    plain eq. 69).
    """
    Z = theta.shape[-1]
    if jacobian == "structured":
        if g is None:
            _, g = network.control_jacobian(theta, c, problem.derivatives)  # (B, R, Z)
        m = jm.transpose(1, 2) @ jm  # (B, R, R)
        R = m.shape[-1]
        eye = torch.eye(R, dtype=m.dtype, device=m.device)
        mgg = m @ (g @ g.transpose(1, 2))  # M G Gᵀ; its trace is trace(JᵀJ)
        lam = mu * _scale(torch.diagonal(mgg, dim1=1, dim2=2).sum(-1), Z, damping, damping_floor)
        rhs = (jm.transpose(1, 2) @ e.unsqueeze(-1)).squeeze(-1)  # J_mᵀ ê
        v = solve(lam[:, None, None] * eye + mgg, rhs)
        dtheta = -(g.transpose(1, 2) @ v.unsqueeze(-1)).squeeze(-1)
        dtheta = _cap(dtheta, max_step)
        e_lin = e + (jm @ (g @ dtheta.unsqueeze(-1))).squeeze(-1)
        return dtheta, e_lin
    j, _ = batched_jacobian(lambda th: problem.residual(network.control(th, c)), theta)
    eye = torch.eye(Z, dtype=j.dtype, device=j.device)
    jtj = j.transpose(1, 2) @ j
    lam = mu * _scale(torch.diagonal(jtj, dim1=1, dim2=2).sum(-1), Z, damping, damping_floor)
    rhs = (j.transpose(1, 2) @ e.unsqueeze(-1)).squeeze(-1)
    dtheta = _cap(-solve(jtj + lam[:, None, None] * eye, rhs), max_step)
    e_lin = e + (j @ dtheta.unsqueeze(-1)).squeeze(-1)
    return dtheta, e_lin


def _scale(trace: torch.Tensor, Z: int, damping: str, floor: float) -> torch.Tensor:
    """Damping scale: 1 (absolute) or trace(JᵀJ)/Z + floor (relative).

    The floor matters where the network has saturated (features far from every centre, so
    ∂u/∂Θ ≈ 0 and trace(JᵀJ) ≈ 0): a purely relative damping would then allow an arbitrarily
    long, meaningless step.
    """
    if damping == "absolute":
        return torch.ones_like(trace)
    return torch.clamp(trace / Z + floor, min=torch.finfo(trace.dtype).tiny)


def _cap(dtheta: torch.Tensor, max_step: float) -> torch.Tensor:
    """Scale ΔΘ down to norm ``max_step`` where it is longer (no-op for max_step = 0)."""
    if max_step <= 0:
        return dtheta
    norm = dtheta.norm(dim=-1, keepdim=True)
    return dtheta * torch.clamp(max_step / norm.clamp_min(torch.finfo(norm.dtype).tiny), max=1.0)


@dataclass
class LMResult:
    theta: torch.Tensor  # Θ⁺ (B, Z)
    u: torch.Tensor  # u⁺ = f_NN(Θ⁺, C) (B, R), scaled
    F: torch.Tensor  # F at Θ⁺ (B,)
    accepted: torch.Tensor  # (B,) bool, last iteration
    active: torch.Tensor  # (B,) bool, F > ε


def lm_update(
    network: RKNNNetwork,
    problem: PredictionProblem,
    theta: torch.Tensor,
    c: torch.Tensor,
    state: LMState,
    cfg: LMConfig,
    u: torch.Tensor | None = None,
    e: torch.Tensor | None = None,
    jm: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    g: torch.Tensor | None = None,
) -> LMResult:
    """``cfg.iterations`` trust-region LM iterations on Θ (pseudocode steps 5.2, 6, 7, 8).

    ``mask (B,)`` bool, optional: environments to adapt at all (the loop passes False where the
    reading was unusable — no LM step on a residual built from a predict-only estimate); the
    others keep Θ and μ exactly, like the environments with F ≤ ε.

    ``u, e, jm`` — u⁻ = f_NN(Θ⁻, C) with its ê and J_m — may be passed in when the caller has
    them already (the loop computes them for δu); otherwise they are computed here. So may
    ``g`` = ∂u/∂Θ at Θ⁻ (used by the first iteration of the structured path; the loop gets u⁻
    and G from one :meth:`~rknn_torch.control.network.RKNNNetwork.control_jacobian` pass).
    ``state`` (μ, ν, counters) is updated in place. Returns Θ⁺ and u⁺ = f_NN(Θ⁺, C).
    """
    if u is None:
        u = network.control(theta, c)
    if e is None or jm is None:
        e, jm = problem.residual_and_jacobian(u)
    f_old = objective(e)
    active = f_old > cfg.epsilon
    if mask is not None:
        active = active & mask
    accepted = torch.zeros_like(active)
    for it in range(cfg.iterations):
        if it > 0:
            e, jm = problem.residual_and_jacobian(u)
            f_old = objective(e)
        dtheta, e_lin = lm_direction(
            network,
            problem,
            theta,
            c,
            e,
            jm,
            state.mu,
            cfg.jacobian,
            cfg.damping,
            cfg.max_step,
            cfg.damping_floor,
            g if it == 0 else None,
        )
        theta_new = theta + dtheta
        u_new = network.control(theta_new, c)
        f_new = objective(problem.residual(u_new))
        predicted = f_old - objective(e_lin)
        ratio = (f_old - f_new) / torch.clamp(predicted, min=torch.finfo(f_old.dtype).tiny)
        finite = torch.isfinite(f_new) & finite_rows(dtheta) & finite_rows(u_new)
        accepted = active & finite & (predicted > 0) & (ratio > cfg.accept_ratio)
        # μ: Nielsen's rule on acceptance, ν-growth on rejection (active environments only).
        shrink = torch.clamp(1.0 - (2.0 * ratio - 1.0) ** 3, min=1.0 / 3.0)
        shrink = torch.where(torch.isfinite(shrink), shrink, torch.ones_like(shrink))
        rejected = active & ~accepted
        mu = torch.where(accepted, state.mu * shrink, state.mu)
        mu = torch.where(rejected, state.mu * state.nu, mu)
        state.mu = torch.clamp(mu, cfg.mu_min, cfg.mu_max)
        state.nu = torch.where(accepted, torch.full_like(state.nu, 2.0), state.nu)
        state.nu = torch.where(rejected, torch.clamp(state.nu * 2.0, max=1e6), state.nu)
        state.rejected += rejected.long()
        state.nonfinite += (active & ~finite).long()
        keep = accepted.unsqueeze(-1)
        theta = torch.where(keep, theta_new, theta)
        u = torch.where(keep, u_new, u)
        f_old = torch.where(accepted, f_new, f_old)
    return LMResult(theta=theta, u=u, F=f_old, accepted=accepted, active=active)

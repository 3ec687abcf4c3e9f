"""The pooled fit (phase 2 of :mod:`rknn_torch.app.pretrain`): Levenberg–Marquardt on the pooled
K-step loss, with the optional imitation and rest-hold terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...control import RKNNNetwork
from ...control.features import relative_params
from ...control.objective import PredictionProblem, objective, stationary_point
from ...plants import Plant
from .settings import PretrainSettings


@dataclass
class Imitation:
    """The imitation term of the pooled fit, β·mean_s ‖u⁻_s − u_box,s‖² (scaled inputs).

    ``u_box (M, R)``: each sample's optimum of its K-step objective over the input box
    (:func:`~rknn_torch.control.objective.stationary_point` with ``bounded=True``). Why: the K-step
    loss weighs u⁻'s error in the norm of A = J_mᵀJ_m, so a fit may leave u⁻ far from u_box along
    directions where F is flat, and δu ≈ u_box − u⁻ is measured in plain |·| (the δu share); the
    term weighs every direction alike (docs/pretraining.md, "The fit's metric").
    """

    u_box: torch.Tensor
    beta: float

    def penalty(self, u: torch.Tensor) -> torch.Tensor:
        """β·mean_s ‖u_s − u_box,s‖² of the samples' inputs ``u (M, R)``: a scalar."""
        return self.beta * objective(u - self.u_box).mean()


def imitation_beta(st: PretrainSettings, plant_cfg: dict) -> float:
    """β of the fit's imitation term: ``pretrain.fit_imitation``, or the plant's
    ``pretrain_imitation`` when that is null."""
    beta = st.fit_imitation
    return float(plant_cfg.get("pretrain_imitation", 0.0) if beta is None else beta)


def imitation_targets(problem: PredictionProblem, iterations: int = 30) -> torch.Tensor:
    """``u_box (M, R)``: every sample's K-step optimum over the scaled input box, by box-constrained
    Gauss–Newton from the sample's u[n−1] (the residual's own ``u_prev``)."""
    return stationary_point(problem, problem.u_prev, iterations, bounded=True)


@dataclass
class RestHold:
    """The rest-hold term of the pooled fit, γ·mean_s ‖f_NN(Θ, C°_s) − u_s[n−1]‖² (scaled inputs).

    ``c (M, N)``: each sample's features *at rest* — its own u[n−1], the outputs at its reference
    over the whole horizon, every error, difference and preview error zero
    (:func:`rest_features`) — and ``u_prev (M, R)`` that u[n−1]. The term asks the network to hold
    whatever input it has where the loop is at rest, as the cold start (W = 0) and the embedded PI
    law do exactly: its rest gain (:func:`rknn_torch.control.diagnostics.rest_gain`) toward 0.

    Why: on the nominal model a loop at rest at r has u = u_ss(r), so the K-step samples never
    show the network a rest with another input, and a fit extrapolates there — it learns to step
    u toward the nominal model's u_ss (rest gain about −1.6 on the CSTR). A plant whose
    parameters are not the model's rests at another input, and δu then pushes against the
    network on every step (docs/pretraining.md, "The nominal model in the weights"). The rows do
    not contradict a nominal rest (there u[n−1] = u_ss, and holding it is the K-step optimum
    too), but they do contradict the optimum next to it, which steps any other input back to
    u_ss (:func:`~rknn_torch.control.diagnostics.optimum_rest_gain`, −1): measured on the CSTR,
    the term trades the fit's transients for the uncertain case, and it is off by default. The
    paper is silent; it has no pretraining.
    """

    c: torch.Tensor
    u_prev: torch.Tensor
    gamma: float

    def penalty(self, u: torch.Tensor) -> torch.Tensor:
        """γ·mean_s ‖u_s − u_s[n−1]‖² of the network's inputs at the rest features ``u (M, R)``."""
        return self.gamma * objective(u - self.u_prev).mean()


def rest_features(features, plant: Plant, c: torch.Tensor, r: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``C° (M, N)``: the features of each sample ``c (M, N)`` at rest at its reference — u[n−1]
    its own (the first R features), y = r = the horizon's first reference ``r[:, 0] (M, Q)``
    (scaled), e[n] = e[n−1] = e[n−2] = 0, r[n+1..n+K] = r, θ̂ its own ``p (M, n_p)``."""
    return features.at_rest(c[:, : plant.n_u], r[:, 0], relative_params(plant, p))


def pooled_loss(
    controller: RKNNNetwork,
    problem: PredictionProblem,
    c: torch.Tensor,
    theta: torch.Tensor,
    imitation: Imitation | None = None,
    rest: RestHold | None = None,
) -> torch.Tensor:
    """Mean K-step objective (plus the ``imitation`` and ``rest`` terms, if any) of each
    candidate ``theta (C, Z)`` over the samples: ``(C,)``."""
    M = c.shape[0]
    out = []
    for th in theta:
        u = controller.control(th.unsqueeze(0).expand(M, -1), c)
        loss = objective(problem.residual(u)).mean()
        if imitation is not None:
            loss = loss + imitation.penalty(u)
        if rest is not None:
            loss = loss + rest.penalty(
                controller.control(th.unsqueeze(0).expand(rest.c.shape[0], -1), rest.c)
            )
        out.append(loss)
    return torch.stack(out)


def pooled_normal_equations(
    controller: RKNNNetwork,
    problem: PredictionProblem,
    c: torch.Tensor,
    theta: torch.Tensor,
    free: torch.Tensor,
    imitation: Imitation | None = None,
    rest: RestHold | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(L, H (Z, Z), g (Z,))`` of the pooled loss at ``theta (1, Z)``: L as :func:`pooled_loss`,
    H = mean_s G_sᵀ(J_m,sᵀJ_m,s [+ βI])G_s [+ γ mean_s G°_sᵀG°_s] and
    g = mean_s G_sᵀ(J_m,sᵀê_s [+ β(u⁻_s − u_box,s)]) [+ γ mean_s G°_sᵀ(u°_s − u_s[n−1])] — the
    Gauss–Newton half-Hessian and half-gradient in the ``free`` entries of Θ (J_s = J_m,s G_s,
    eq. 6; u°, G° the network's input and its Jacobian at the rest features)."""
    M = c.shape[0]
    u, g = controller.control_jacobian(theta.expand(M, -1), c, problem.derivatives)  # G (eqs. 72–76)
    g = g[..., free]  # (M, R, Z_free)
    e, jm = problem.residual_and_jacobian(u)
    m = jm.transpose(1, 2) @ jm  # (M, R, R)
    gu = (jm.transpose(1, 2) @ e.unsqueeze(-1)).squeeze(-1)  # (M, R)
    loss = objective(e).mean()
    if imitation is not None:
        m = m + imitation.beta * torch.eye(m.shape[-1], dtype=m.dtype, device=m.device)
        gu = gu + imitation.beta * (u - imitation.u_box)
        loss = loss + imitation.penalty(u)
    H = torch.einsum("mrz,mrq,mqy->zy", g, m, g) / M
    grad = torch.einsum("mrz,mr->z", g, gu) / M
    if rest is not None:
        M0 = rest.c.shape[0]
        u0, g0 = controller.control_jacobian(theta.expand(M0, -1), rest.c, problem.derivatives)
        g0 = g0[..., free]
        H = H + rest.gamma * torch.einsum("mrz,mry->zy", g0, g0) / M0
        grad = grad + rest.gamma * torch.einsum("mrz,mr->z", g0, u0 - rest.u_prev) / M0
        loss = loss + rest.penalty(u0)
    return loss, H, grad


@dataclass
class FitResult:
    theta: torch.Tensor  # (1, Z)
    history: list[dict[str, float]]


def pooled_lm(
    controller: RKNNNetwork,
    problem: PredictionProblem,
    c: torch.Tensor,
    theta: torch.Tensor,
    iterations: int,
    mu0: float = 1e-3,
    damping_floor: float = 1e-6,
    tol: float = 1e-6,
    callback=None,
    free: torch.Tensor | None = None,
    patience: int = 5,
    imitation: Imitation | None = None,
    rest: RestHold | None = None,
) -> FitResult:
    """LM on ``L(Θ) = mean_s ‖ê_s(f_NN(Θ, C_s))‖²`` for one ``theta (1, Z)`` (:mod:`rknn_torch.app.pretrain`),
    plus β·mean_s ‖f_NN(Θ, C_s) − u_box,s‖² with an ``imitation`` term and
    γ·mean_s ‖f_NN(Θ, C°_s) − u_s[n−1]‖² with a ``rest`` term (:class:`RestHold`).

    ``free``: indices of the entries of Θ that are fitted (default all); the others stay fixed.
    Stops after ``iterations`` or once ``patience`` accepted steps in a row lowered L by less
    than the fraction ``tol`` (from the cold start, W = 0, the first steps move W alone and
    can be tiny).
    """
    free = torch.arange(theta.shape[-1]) if free is None else free
    Z = free.numel()
    mu, nu = mu0, 2.0
    th = theta.clone()
    history: list[dict[str, float]] = []
    small = 0  # consecutive accepted steps with a relative decrease below tol

    def local(t: torch.Tensor):
        return pooled_normal_equations(controller, problem, c, t, free, imitation, rest)

    f_old, H, grad = local(th)
    eye = torch.eye(Z, dtype=th.dtype, device=th.device)
    for it in range(iterations):
        lam = mu * (torch.trace(H) / Z + damping_floor)
        step = -torch.linalg.solve(H + lam * eye, grad)
        cand = th.clone()
        cand[0, free] += step
        f_new = pooled_loss(controller, problem, c, cand, imitation, rest)[0]
        predicted = -(2.0 * grad @ step + step @ H @ step)
        ratio = float((f_old - f_new) / predicted.clamp_min(1e-300))
        accepted = bool(torch.isfinite(f_new)) and float(predicted) > 0 and ratio > 1e-4
        rel = float((f_old - f_new) / f_old.clamp_min(1e-300)) if accepted else 0.0
        if accepted:
            th = cand
            mu = max(mu * max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3), 1e-10)
            nu = 2.0
            f_old, H, grad = local(th)
        else:
            mu, nu = min(mu * nu, 1e10), min(nu * 2.0, 1e6)
        history.append({"loss": float(f_old), "mu": mu, "accepted": float(accepted), "ratio": ratio})
        if callback is not None:
            callback(it, history[-1])
        small = small + 1 if accepted and rel < tol else (0 if accepted else small)
        if small >= patience:
            break
    return FitResult(theta=th, history=history)

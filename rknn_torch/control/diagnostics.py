"""Diagnostics of an RK-NN network's weights, independent of any run.

:func:`rest_gain` measures how much a network relies on the nominal model's steady state. A
pretrained network (docs/pretraining.md) learns, besides the transient law, where the nominal
model's inputs rest: at zero tracking error it steps u[n−1] toward u_ss, the model's steady
input for the reference. Where the plant's parameters differ from the model's (an uncertain
case), the input the plant needs is not u_ss, and the correction term δu has to push against the
network on every step. A network that is offset-free at rest (the cold start, W = 0, and the
embedded PI law of :mod:`~rknn_torch.control.pid_embedding`: their step is zero wherever the
errors are) has gain 0 and does not fight a shifted steady input.

:func:`optimum_rest_gain` is the same number for the K-step optimum itself, the input δu steps
toward: near −1 on every built-in plant (λ is small beside the tracking rows), so a network that
learns the nominal model's optimum learns the pull with it.
"""

from __future__ import annotations

import torch

from .objective import stationary_point
from .rknn_controller import RKNNController


def rest_gain(ctrl: RKNNController, env: int = 0) -> torch.Tensor:
    """The network's pull toward the nominal steady input: ``(R, R)``, scaled inputs.

    At the plant's documented steady state (x_ss, u_ss) — the outputs at the reference,
    y = r = g(x_ss, u_ss) over the whole horizon, every error and its differences zero — the
    network's step u⁻ − u[n−1] (eqs. 62–63, weights Θ of environment ``env``; with a prior law,
    :mod:`.prior`, its step Δ_p at the same point added) as a function of u[n−1] alone; returned
    is its Jacobian at u[n−1] = u_ss. 0: offset-free at rest; −I: the network resets u to u_ss in
    one step. In scaled units, so the inputs compare.
    """
    plant = ctrl.plant
    _, u_s, y_s = _rest_point(ctrl)
    B = ctrl.theta.shape[0]
    y_b = y_s.expand(B, -1)
    p_rel = torch.zeros(
        B, len(plant.param_names), dtype=ctrl.theta.dtype, device=ctrl.theta.device
    )  # θ̂ nominal

    def step(u_prev: torch.Tensor) -> torch.Tensor:
        # every environment at the same point: the network's per-environment T_c (a sweep) stays
        # paired with its own weights; row ``env`` is the answer
        u_b = u_prev[None].expand(B, -1)
        c = ctrl.features.at_rest(u_b, y_b, p_rel)
        step = ctrl.network.control(ctrl.theta, c) - u_b
        prior = ctrl.prior
        if prior is not None:
            c_p = prior.features.at_rest(u_b, y_b, p_rel)
            step = step + prior.network.control(prior.theta, c_p) - u_b
        return step[env]

    return torch.autograd.functional.jacobian(step, u_s[0])


def _rest_point(ctrl: RKNNController) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The plant's documented steady state on the controller's dtype and device: x_ss
    ``(1, n_x)`` (physical), u_ss and y_ss = g(x_ss, u_ss) ``(1, ·)`` (scaled)."""
    plant = ctrl.plant
    x, u = plant.steady_state(1, ctrl.theta.dtype)
    x, u = x.to(ctrl.theta), u.to(ctrl.theta)
    return x, plant.scale_u(u), plant.scale_y(plant.g(x, u))


def optimum_rest_gain(ctrl: RKNNController, env: int = 0, iterations: int = 5) -> torch.Tensor:
    """The K-step optimum's pull toward the model's steady input: ``(R, R)``, scaled inputs.

    At the plant's documented steady state (x_ss, u_ss), the reference at y_ss over the whole
    horizon, the loop's K-step objective (eqs. 2–5: :meth:`RKNNController.prediction_problem`,
    the model with the controller's θ̂ — nominal for a fresh controller — and environment
    ``env``'s λ) as a function of u[n−1] alone; returned is the Jacobian of the optimum's step
    u_opt − u[n−1] at u[n−1] = u_ss (u_opt the stationary point of
    :func:`~.objective.stationary_point`). Where the objective is ‖ê(u)‖² + ‖√λ (u − u[n−1])‖²
    with ê(u_ss) = 0 this is −(A + Λ)⁻¹A, A the tracking rows' JᵀJ, Λ = diag(λ): −I when λ is
    small beside A. Compare with :func:`rest_gain` of a network: imitating the optimum means
    this gain. ``iterations`` Gauss–Newton steps from u[n−1]: at the rest point the residual is
    0 and the first step is already exact to first order (measured on the built-in plants: 3 and
    40 steps give the same gain to 1e-16).
    """
    plant = ctrl.plant
    x, u_s, y_s = _rest_point(ctrl)
    B = ctrl.theta.shape[0]
    r_ahead = y_s.expand(B, -1)[:, None].expand(B, ctrl.config.controller.horizon, plant.n_y)
    x_b = x.expand(B, -1)

    def step(u_prev: torch.Tensor) -> torch.Tensor:
        u_b = u_prev[None].expand(B, -1)
        problem = ctrl.prediction_problem(x_b, r_ahead, u_b)
        return (stationary_point(problem, u_b, iterations) - u_b)[env]

    return torch.autograd.functional.jacobian(step, u_s[0])


def format_gain(gain: torch.Tensor | list, digits: int = 2) -> str:
    """A rest gain ``(R, R)`` (tensor or nested list) as ``[[a, b], [c, d]]``."""
    rows = gain.tolist() if isinstance(gain, torch.Tensor) else gain
    return "[" + ", ".join("[" + ", ".join(f"{v:.{digits}f}" for v in row) + "]" for row in rows) + "]"

"""A PI controller written into the RK-NN's weights: a warm start whose network alone tracks.

The RK-NN integrates a control dynamics, u[n] = u[n−1] + T_c/6 (K1 + 2K2 + 2K3 + K4) with
K = N_u([u; Ω], Θ) (eqs. 61–65), so a network whose output is a velocity-form PI law,

    T_c N_u,j ≈ s_q (k_p,q Δe_q[n] + k_i,q e_q[n]),     j = pairing[q]

(scaled units, :func:`rknn_torch.baselines.pid_rule.tune_pid`: RGA pairing, signs and SIMC
gains from the plant's own model), is an incremental PI controller with integral action: at
rest (e = Δe = 0) it holds u, and any steady error moves u. An RBF network represents it with
one **antisymmetric pair** of Gaussian neurons per loop q, centred at c0 ± a v_q:

    ψ₊ − ψ₋ = 2 exp(−(‖C − c0‖² + a²)/σ²) sinh(2a v_q·(C − c0)/σ²)
            ≈ (4a F/σ²) v_q·(C − c0)          for |v_q·(C − c0)| ≪ σ²/(2a),  F = e^(−a²/σ²)

where c0 is the operating point in feature space (u0 and y0 scaled, every error feature 0) and
v_q the unit vector along (k_i,q on e_q, k_p,q on Δe_q). With W_j,± = ±s_q ‖g_q‖ σ²/(4 a F T_c),
g_q = (k_i,q, k_p,q), the network's increment is the PI law near c0; the pair's output vanishes
exactly on the hyperplane e_q = Δe_q = 0 whatever u and y, so the law has no offset anywhere.
Away from c0 the common factor exp(−‖C − c0‖²/σ²) lowers the gain smoothly (σ = 4 scaled
units: by 12 % a unit away), and for large errors the sinh saturates and the envelope decays:
a bounded increment.

Decisions: σ = 4 (the cold start's σ0), a = 0.5 (linear within |v·e| ≲ 8 scaled units); the
network needs S ≥ 2 n_y neurons (extra neurons get W = 0, centred at c0) and the features
``e<q>`` and ``de<q>`` of every output (:func:`features_for_pi` adds what is missing).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ..plants.base import Plant
from .features import FeatureSpec
from .rbf import RBFLayout


def features_for_pi(plant: Plant, names: Sequence[str] | None = None) -> tuple[str, ...]:
    """``names`` (default: the plant's list) with ``e<q>`` and ``de<q>`` of every output added
    where missing, in the order y, e, de, d2e per output for the added ones."""
    out = list(names if names is not None else plant.controller_features())
    for q in range(1, plant.n_y + 1):
        for f in (f"e{q}", f"de{q}"):
            if f not in out:
                out.append(f)
    return tuple(out)


def embed_pi(
    plant: Plant,
    features: Sequence[str],
    neurons: int,
    T_c: float = 1.0,
    sigma: float = 4.0,
    a: float = 0.5,
    tau_c_factor: float = 1.0,
    x0: torch.Tensor | None = None,
    u0: torch.Tensor | None = None,
) -> torch.Tensor:
    """Θ ``(1, Z)`` of an RK-NN network (``neurons`` S, ``features`` Ω) whose output is the PI law
    of :func:`~rknn_torch.baselines.pid_rule.tune_pid` at the operating point ``(x0, u0)``
    (physical; default the plant's documented steady state) — see the module docstring.

    Raises:
        ValueError: fewer than 2 n_y neurons, a missing ``e<q>``/``de<q>`` feature, or no
            feasible pairing (from ``tune_pid``).
    """
    from ..baselines.pid_rule import tune_pid

    spec = FeatureSpec(tuple(features), plant.n_y, plant.n_u, tuple(plant.param_names))
    R, N, S = plant.n_u, spec.n_features, int(neurons)
    if S < 2 * plant.n_y:
        raise ValueError(f"embed_pi: needs ≥ {2 * plant.n_y} neurons (a pair per output), got {S}")
    for q in range(1, plant.n_y + 1):
        for f in (f"e{q}", f"de{q}"):
            if f not in spec.names:
                raise ValueError(f"embed_pi: the features must include {f!r}; got {list(spec.names)}")
    if x0 is None or u0 is None:
        xs, us = plant.steady_state(1, torch.float64)
        x0 = xs if x0 is None else x0
        u0 = us if u0 is None else u0
    x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(1, -1)
    u0 = torch.as_tensor(u0, dtype=torch.float64).reshape(1, -1)
    tun = tune_pid(plant, x0, u0, tau_c_factor=tau_c_factor)
    y0 = plant.scale_y(plant.g(x0, u0))[0]
    c0 = torch.zeros(N, dtype=torch.float64)
    c0[:R] = plant.scale_u(u0)[0]
    for i, name in enumerate(spec.names):
        if name[0] in "yr":  # y<q>, r<q>: the operating point's output; errors stay 0
            c0[R + i] = y0[int(name[1:]) - 1]
    w = torch.zeros(R, S, dtype=torch.float64)
    rho = c0.repeat(S, 1)
    f_env = math.exp(-(a * a) / sigma**2)
    for q in range(plant.n_y):
        g = torch.zeros(N, dtype=torch.float64)
        g[R + spec.names.index(f"e{q + 1}")] = tun.ki[q]
        g[R + spec.names.index(f"de{q + 1}")] = tun.kp[q]
        norm = float(g.norm())
        v = g / norm
        rho[2 * q] = c0 + a * v
        rho[2 * q + 1] = c0 - a * v
        gain = tun.signs[q] * norm * sigma**2 / (4.0 * a * f_env * T_c)
        w[tun.pairing[q], 2 * q] = gain
        w[tun.pairing[q], 2 * q + 1] = -gain
    layout = RBFLayout(S=S, R=R, N=N)
    return layout.join(
        w.unsqueeze(0), rho.unsqueeze(0), torch.full((1, S), float(sigma), dtype=torch.float64)
    )


__all__ = ["embed_pi", "features_for_pi"]

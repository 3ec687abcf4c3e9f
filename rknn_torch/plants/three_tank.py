"""Three-tank system (paper section 5.1, eqs. 77–78, Table 1).

Description
    Three cylindrical tanks in series; pumps feed tanks 1 and 2, tank 3 sits between them.
    The levels of tanks 1 and 2 are measured and controlled, the level of tank 3 is not.

State (n_x = 3)

    | Num | State | Unit | Description        | Bounds    |
    |-----|-------|------|--------------------|-----------|
    | 0   | h1    | m    | level of tank 1    | [0, ∞)    |
    | 1   | h2    | m    | level of tank 2    | [0, ∞)    |
    | 2   | h3    | m    | level of tank 3 (unmeasured) | [0, ∞) |

Inputs (n_u = 2)

    | Num | Input | Unit  | Min | Max  |
    |-----|-------|-------|-----|------|
    | 0   | u1    | m³/s  | 0   | 1e-4 |
    | 1   | u2    | m³/s  | 0   | 1e-4 |

Outputs (n_y = 2): y1 = h1, y2 = h2 [m].

Parameters (Table 1; order of ``p``)

    | Num | Name | Value  | Unit | Description                          | Estimable |
    |-----|------|--------|------|--------------------------------------|-----------|
    | 0   | az13 | 0.52   | –    | outflow coefficient tank 1 → 3       | yes       |
    | 1   | az32 | 0.55   | –    | outflow coefficient tank 3 → 2       | yes       |
    | 2   | az10 | 0.26   | –    | outflow coefficient tank 1 → reservoir | yes     |
    | 3   | az20 | 0.28   | –    | outflow coefficient tank 2 → reservoir | yes     |
    | 4   | az30 | 0.45   | –    | outflow coefficient tank 3 → reservoir | yes     |
    | 5   | A    | 0.0154 | m²   | cross-section of the cylinders       | no        |
    | 6   | Sn   | 5e-5   | m²   | section of the connection pipes      | no        |
    | 7   | g    | 9.81   | m/s² | gravitational acceleration           | no        |

Steady state (default initial state)
    h = (0.2, 0.15, 0.142999) m held by u = (5.32474e-5, 3.42092e-5) m³/s
    (solved from eqs. 77–78 with Table 1; the test suite re-solves it).

Time unit: seconds, T_s = 1 s.

Smoothing (a decision; the paper is silent)
    ``sgn(d)·sqrt(|d|)`` has an infinite derivative at ``d = 0``; its autograd gradient is NaN
    there, and ``h1 = h3`` or an empty tank are common. With ``flow_eps > 0`` the model uses
    ``d·(d² + ε²)^(-1/4)``, smooth everywhere, with slope ``ε^(-1/2)`` at 0 and a relative error
    ``≈ ε²/(4 d²)`` elsewhere (2.5e-7 at d = 0.1 m for ε = 1e-4 m). ``flow_eps = 0`` gives the
    paper's exact formula, used by the simulated true plant, which needs no derivatives.

Stiffness and the model's substeps (measured; ``model_substeps = 1``)
    The smoothing's slope ``ε^(-1/2)`` makes ∂f/∂h largest where a level difference or a level
    is 0. Over levels in [0.02, 0.8] m at every corner of the input box the largest decaying
    eigenvalue is |λ| = 2.33 1/s (|λ| T_s = 2.33 < RK4's 2.79; max |R(λ T_s)| = 0.997), so one
    RK4 step of T_s = 1 s — the paper's model — is stable there; only with tanks empty to the
    millimetre (|λ| T_s = 2.88) would it need two.

Example
    >>> import torch
    >>> from rknn_torch.plants import ThreeTank
    >>> plant = ThreeTank(flow_eps=0.0)  # the exact flows of eq. (78)
    >>> x, u = plant.steady_state()
    >>> bool(plant(x, u, plant.nominal_params()).abs().max() < 1e-12)
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .base import HeldDynamics, Plant, Signal
from .registry import register_plant


@dataclass(frozen=True)
class ThreeTankParams:
    az13: float = 0.52  # –, tank 1 → 3
    az32: float = 0.55  # –, tank 3 → 2
    az10: float = 0.26  # –, tank 1 → reservoir
    az20: float = 0.28  # –, tank 2 → reservoir
    az30: float = 0.45  # –, tank 3 → reservoir
    A: float = 0.0154  # m², cylinder cross-section
    Sn: float = 5e-5  # m², connection pipe section
    g: float = 9.81  # m/s²


def _quarter_root(d: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(d², ρ = d² + ε², ρ^(-1/4))`` — the one op sequence behind :func:`signed_sqrt` and its slope,
    so that ``f`` and ``f_jac`` give bit-identical values."""
    d2 = d * d
    rho = d2 + eps * eps
    return d2, rho, torch.rsqrt(torch.sqrt(rho))  # ρ^(-1/4), cheaper than pow


def signed_sqrt(d: torch.Tensor, eps: float) -> torch.Tensor:
    """``sgn(d)·sqrt(|d|)``, smoothed to ``d·(d² + ε²)^(-1/4)`` when ``eps > 0`` (finite gradient)."""
    if eps > 0.0:
        return d * _quarter_root(d, eps)[2]
    return torch.copysign(torch.sqrt(torch.abs(d)), d)


def signed_sqrt_and_slope(d: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`signed_sqrt` and its derivative.

    Smoothed: ``s = d ρ^(-1/4)``, ``s' = ρ^(-5/4) (d²/2 + ε²)`` with ``ρ = d² + ε²``.
    Exact (ε = 0): ``s' = 1 / (2 sqrt|d|)``, infinite at d = 0 — the reason for the smoothing.
    """
    if eps > 0.0:
        d2, rho, q = _quarter_root(d, eps)
        return d * q, q * (0.5 * d2 + eps * eps) / rho
    root = torch.sqrt(torch.abs(d))
    return torch.sign(d) * root, 0.5 / root


# The five orifice flows q_k = az_k c s(D_k·h) in the order (13, 32, 10, 20, 30) of ``p``, their
# head differences D (h ↦ (h1 − h3, h3 − h2, h1, h2, h3)) and where they go, N (dh/dt = (B u + N q)/A).
_D = ((1.0, 0.0, 1.0, 0.0, 0.0), (0.0, -1.0, 0.0, 1.0, 0.0), (-1.0, 1.0, 0.0, 0.0, 1.0))  # (3, 5): d = h D
_N = ((-1.0, 0.0, -1.0, 0.0, 0.0), (0.0, 1.0, 0.0, -1.0, 0.0), (1.0, -1.0, 0.0, 0.0, -1.0))  # (3, 5)
# ∂f/∂h = N diag(w) Dᵀ = Σ_k w_k N[:, k] D[:, k]ᵀ: row k of _NDT is that outer product flattened, so
# the Jacobian is one (B, 5) @ (5, 9) product (two ops at B = 1, one GEMM at large B)
_NDT = tuple(tuple(_N[i][k] * _D[j][k] for i in range(3) for j in range(3)) for k in range(5))


def lowest_levels(h0: torch.Tensor, t: torch.Tensor, params: ThreeTankParams | None = None) -> torch.Tensor:
    """The lowest levels tanks 1 and 2 can have at times ``t`` from ``h0 = (h1, h2)``, whatever
    the pumps do — a bound on every controller, used to check what an aim can ask for.

    In eq. (77) the outflow of tank 1 is q13 + q10 = c (az13 s(h1 − h3) + az10 s(h1)), c = Sn
    sqrt(2g), with |s(d)| ≤ sqrt|d| (exact or smoothed), so with u1 ≥ 0 and h3 ≥ 0 it is at most
    (az13 + az10) c sqrt(h1); likewise tank 2 loses at most (az32 + az20) c sqrt(h2) (q32 most
    negative when h3 = 0). Hence dh/dt ≥ −k sqrt(h), k = (sum of its coefficients) c / A, whose
    solution is (sqrt(h0) − k t / 2)², until empty. Args: ``h0 (2,)`` m; ``t (T,)`` s.
    Returns ``(T, 2)`` m.
    """
    p = params or ThreeTankParams()
    c = p.Sn * (2.0 * p.g) ** 0.5 / p.A
    k = torch.tensor([p.az13 + p.az10, p.az32 + p.az20], dtype=h0.dtype) * c
    root = torch.clamp(h0.sqrt() - 0.5 * k * t.unsqueeze(-1), min=0.0)
    return root * root


@register_plant
class ThreeTank(Plant):
    name = "three_tank"
    states = (
        Signal("h1", "m", "level of tank 1"),
        Signal("h2", "m", "level of tank 2"),
        Signal("h3", "m", "level of tank 3 (unmeasured)"),
    )
    inputs = (Signal("u1", "m³/s", "pump 1 flow"), Signal("u2", "m³/s", "pump 2 flow"))
    outputs = (Signal("y1", "m", "level of tank 1"), Signal("y2", "m", "level of tank 2"))
    params = (
        Signal("az13", "-", "outflow coefficient tank 1 -> 3"),
        Signal("az32", "-", "outflow coefficient tank 3 -> 2"),
        Signal("az10", "-", "outflow coefficient tank 1 -> reservoir"),
        Signal("az20", "-", "outflow coefficient tank 2 -> reservoir"),
        Signal("az30", "-", "outflow coefficient tank 3 -> reservoir"),
        Signal("A", "m²", "cross-section of the cylinders"),
        Signal("Sn", "m²", "section of the connection pipes"),
        Signal("g", "m/s²", "gravitational acceleration"),
    )
    nominal = ThreeTankParams()
    estimable = ("az13", "az32", "az10", "az20", "az30")
    # Outflow coefficients are fractions of an ideal orifice flow: physically in (0, 1].
    param_bounds = {n: (0.01, 1.0) for n in estimable}
    u_min = (0.0, 0.0)
    u_max = (1e-4, 1e-4)
    x_min = (0.0, 0.0, 0.0)
    x_max = (None, None, None)
    T_s = 1.0
    time_unit = "s"
    # Controller coordinates: levels in tenths of a metre around a mid-range operating point.
    y_offset = (0.2, 0.15)
    y_scale = (0.1, 0.1)
    x0 = (0.2, 0.15, 0.14299910804198854)
    u0 = (5.324744548906206e-05, 3.420923132183096e-05)
    output_states = (0, 1)
    features = ("y1", "y2", "de1", "e1", "d2e1", "de2", "e2", "d2e2")  # the paper's Ω[n] (section 5)
    # the box random set-points are drawn from (levels the pumps can hold; near the corners where one
    # level is high and the other low no steady state has both pumps ≥ 5 % inside their range)
    operating_range = ((0.1, 0.35), (0.1, 0.3))

    def __init__(self, flow_eps: float = 1e-4) -> None:
        super().__init__()
        if flow_eps < 0:
            raise ValueError(f"flow_eps must be ≥ 0 (m), got {flow_eps}")
        self.flow_eps = float(flow_eps)

    def f(self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Eq. (77)–(78): ``dh/dt (B, 3)`` in m/s.

            A dh1/dt = u1 − q13 − q10,   A dh2/dt = u2 + q32 − q20,   A dh3/dt = q13 − q32 − q30
            q_ij = az_ij Sn sgn(h_i − h_j) sqrt(2 g |h_i − h_j|)   (h_0 = 0: the reservoir)

        evaluated in the matrix form of :meth:`f_jac` (five flows at once: a few batched ops instead
        of five separate square roots; the tests compare it with the equations written out).
        """
        return HeldThreeTank(self, u, p).f(x)

    def f_jac(
        self, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Eq. (77)–(78) with hand-derived partials (see :meth:`Plant.f_jac` and :class:`HeldThreeTank`)."""
        return HeldThreeTank(self, u, p).f_jac(x, wrt)

    def hold(self, u: torch.Tensor, p: torch.Tensor) -> HeldThreeTank:
        """The dynamics with u and p held, their parameter terms computed once (:class:`HeldThreeTank`)."""
        return HeldThreeTank(self, u, p)

    def _incidence(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(D, N)`` as tensors of ``like``'s dtype and device (cached by :meth:`Plant.as_tensor`)."""
        return self.as_tensor(_D, like), self.as_tensor(_N, like)

    def casadi_rhs(self, x, u, p, ca, flow_eps: float | None = None):
        """Eq. (77) as a CasADi expression (``x, u, p`` CasADi vectors in the order of the class;
        ``ca`` the casadi module) — for the do-mpc reference. ``flow_eps`` defaults to the
        plant's own; 0 gives the exact signed root."""
        eps = self.flow_eps if flow_eps is None else flow_eps

        def sroot(d):
            if eps > 0:
                return d * (d * d + eps**2) ** (-0.25)
            return ca.sign(d) * ca.sqrt(ca.fabs(d))

        h1, h2, h3 = x[0], x[1], x[2]
        az13, az32, az10, az20, az30, area, sn, grav = (p[i] for i in range(8))
        c = sn * ca.sqrt(2.0 * grav)
        q13 = az13 * c * sroot(h1 - h3)
        q32 = az32 * c * sroot(h3 - h2)
        q10 = az10 * c * sroot(h1)
        q20 = az20 * c * sroot(h2)
        q30 = az30 * c * sroot(h3)
        return ca.vertcat((u[0] - q13 - q10) / area, (u[1] + q32 - q20) / area, (q13 - q32 - q30) / area)

    def g(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Measured levels ``(h1, h2)``: ``(B, 2)``."""
        return x[:, 0:2].clone()  # a copy: writing into y must never touch the state


class HeldThreeTank(HeldDynamics):
    """Eq. (77)–(78) with the pump flows and the parameters held (see :class:`HeldDynamics`).

    In matrix form the five flows are ``q = az ⊙ c s(h D)`` (D: head differences, 3 × 5) and
    ``dh/dt = (B u + N q) / A`` (N: where each flow goes, 3 × 5; B: pumps into tanks 1, 2), with
    c = Sn sqrt(2g). The constructor computes what depends on u and p only — az c / A (5 per
    environment), B u / A and ∂f/∂u = B / A — and every stage evaluates

        f      = B u / A + N (az c s(h D)) / A
        ∂f/∂h  = N diag(az c s'(h D)) Dᵀ / A
        ∂f/∂az_k = N_k c s_k / A,  ∂f/∂A = −f/A,  ∂f/∂Sn = φ/Sn,  ∂f/∂g = φ/(2g)

    with φ = N q / A the flow part of f (c is linear in Sn and ∝ sqrt(g)). ``f`` and ``f_jac``
    share one op sequence for f, so they give bit-identical values (the LM's gain ratio compares
    F from both).
    """

    def __init__(self, plant: ThreeTank, u: torch.Tensor, p: torch.Tensor) -> None:
        super().__init__(plant, u, p)
        self.eps = plant.flow_eps
        self.D, N = plant._incidence(p)
        self.N, self.NT = N, N.T
        self.area = p[:, 5:6]
        self.c_over_a = (p[:, 6:7] * torch.sqrt(2.0 * p[:, 7:8])) / self.area  # (B, 1)
        self.coef = p[:, 0:5] * self.c_over_a  # az c / A, (B, 5)
        self.pumps = torch.cat([u / self.area, torch.zeros_like(self.area)], dim=1)  # B u / A
        self._fu: torch.Tensor | None = None

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.pumps, self.coef * signed_sqrt(x @ self.D, self.eps), self.NT)

    def f_jac(
        self, x: torch.Tensor, wrt: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        s, ds = signed_sqrt_and_slope(x @ self.D, self.eps)  # (B, 5) each
        q = self.coef * s  # the flows over A
        f = torch.addmm(self.pumps, q, self.NT)  # the op sequence of f: bit-identical
        fx = ((self.coef * ds) @ self.plant.as_tensor(_NDT, x)).view(-1, 3, 3)  # N diag(w) Dᵀ
        if wrt == "x":
            return f, fx, None
        if wrt == "u":
            if self._fu is None:  # B / A: the same at every stage
                pump_into = self.plant.as_tensor(((1.0, 0.0), (0.0, 1.0), (0.0, 0.0)), x)
                self._fu = pump_into / self.area.unsqueeze(-1)
            return f, fx, self._fu
        if wrt == "p":
            p = self.p
            phi = q @ self.NT  # (B, 3): N q / A, the flow part of f
            f_az = (self.c_over_a * s).unsqueeze(1) * self.N  # (B, 3, 5)
            rest = torch.stack([-f / self.area, phi / p[:, 6:7], phi / (2.0 * p[:, 7:8])], dim=2)  # A, Sn, g
            return f, fx, torch.cat([f_az, rest], dim=2)
        raise ValueError(f"wrt must be 'x', 'u' or 'p', got {wrt!r}")

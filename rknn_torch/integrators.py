"""Explicit Runge–Kutta schemes as data, and one generic batched step.

A scheme is its Butcher tableau ``(a, b, c)``; :func:`rk_step` advances any batched
``f(x, u, p) -> dx/dt`` by one step of size ``h`` with the input ``u`` held (zero-order
hold). RK4 (the paper's eqs. 19–24, 57–58) is the default everywhere.

    k_i = f(x + h Σ_j a_ij k_j, u, p),   x⁺ = x + h Σ_i b_i k_i

The paper writes the slopes already multiplied by T_s (``K_{mX} = T_s f(...)``, eq. 21–24);
that is the same scheme with ``K_m = h k_m``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from .ops import baddbmm

Dynamics = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge–Kutta scheme: strictly lower-triangular ``a``, weights ``b``, nodes ``c``.

    ``order`` is the classical order of accuracy (the global error shrinks as ``h**order``).
    """

    name: str
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]
    order: int

    def __post_init__(self) -> None:
        s = len(self.b)
        if len(self.c) != s or len(self.a) != s:
            raise ValueError(f"tableau {self.name}: a, b, c must all have {s} stages")
        for i, row in enumerate(self.a):
            if len(row) != i:
                raise ValueError(
                    f"tableau {self.name}: row {i} of a must have {i} entries (explicit scheme), "
                    f"got {len(row)}"
                )
            if abs(sum(row) - self.c[i]) > 1e-12:
                raise ValueError(f"tableau {self.name}: row {i} of a must sum to c[{i}]")
        if abs(sum(self.b) - 1.0) > 1e-12:
            raise ValueError(f"tableau {self.name}: weights b must sum to 1")

    @property
    def stages(self) -> int:
        return len(self.b)


EULER = ButcherTableau("euler", a=((),), b=(1.0,), c=(0.0,), order=1)
MIDPOINT = ButcherTableau("midpoint", a=((), (0.5,)), b=(0.0, 1.0), c=(0.0, 0.5), order=2)
HEUN = ButcherTableau("heun", a=((), (1.0,)), b=(0.5, 0.5), c=(0.0, 1.0), order=2)
RK4 = ButcherTableau(
    "rk4",
    a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
    b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
    c=(0.0, 0.5, 0.5, 1.0),
    order=4,
)
RK38 = ButcherTableau(
    "rk38",
    a=((), (1 / 3,), (-1 / 3, 1.0), (1.0, -1.0, 1.0)),
    b=(1 / 8, 3 / 8, 3 / 8, 1 / 8),
    c=(0.0, 1 / 3, 2 / 3, 1.0),
    order=4,
)

TABLEAUX: dict[str, ButcherTableau] = {t.name: t for t in (EULER, MIDPOINT, HEUN, RK4, RK38)}


def get_tableau(name: str) -> ButcherTableau:
    """Look a scheme up by name (``euler``, ``midpoint``, ``heun``, ``rk4``, ``rk38``)."""
    try:
        return TABLEAUX[name]
    except KeyError:
        raise ValueError(f"unknown Runge–Kutta scheme {name!r}; known: {sorted(TABLEAUX)}") from None


def rk_step(
    f: Dynamics,
    x: torch.Tensor,
    u: torch.Tensor,
    p: torch.Tensor,
    h: float | torch.Tensor,
    tableau: ButcherTableau = RK4,
) -> torch.Tensor:
    """One explicit RK step of ``dx/dt = f(x, u, p)`` with ``u`` held.

    Args:
        f: batched dynamics, ``(B, n_x), (B, n_u), (B, n_p) -> (B, n_x)``.
        x: state ``(B, n_x)``; u: input ``(B, n_u)``; p: parameters ``(B, n_p)``.
        h: step size (same time unit as ``f``): a float, or a ``(B, 1)`` tensor of per-environment steps.
    Returns:
        ``x⁺ (B, n_x)`` — eqs. (19)–(24) for RK4.
    """
    return rk_advance(lambda z: f(z, u, p), x, h, tableau)


def rk_advance(
    f: Callable[[torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    h: float | torch.Tensor,
    tableau: ButcherTableau = RK4,
) -> torch.Tensor:
    """:func:`rk_step` for dynamics with the input and parameters already held, ``f(x) -> dx/dt``
    (a :meth:`HeldDynamics.f <rknn_torch.plants.base.HeldDynamics.f>`): ``x⁺ (B, n_x)``."""
    ks: list[torch.Tensor] = []
    for i in range(tableau.stages):
        ks.append(f(rk_combine(x, ks, tableau.a[i], h)))
    return rk_combine(x, ks, tableau.b, h)


def rk_combine(
    x: torch.Tensor | None, ks: list[torch.Tensor], weights: tuple[float, ...], h: float | torch.Tensor
) -> torch.Tensor | None:
    """``x + h Σ_j w_j k_j`` over the given slopes (a stage's input, or the step's output) — the
    one op sequence of every RK combination, so that a caller that repeats a step by hand (the
    controller's G pass) gets bit-identical values: one fused ``add(alpha=)`` per non-zero weight
    when h is a number, ``x + (h w_j) k_j`` when it is a per-environment ``(B, 1)`` tensor.

    ``x = None`` stands for a zero start (a sensitivity that starts at S = 0): the first term is
    then ``(h w_j) k_j`` itself, and the result stays None while every weight so far is 0."""
    scalar = not isinstance(h, torch.Tensor)
    out = x
    for w, k in zip(weights, ks, strict=True):
        if w != 0.0:
            if out is None:
                out = (h * w) * k
            else:
                out = torch.add(out, k, alpha=h * w) if scalar else out + (h * w) * k
    return out


HeldJacDynamics = Callable[[torch.Tensor, str], tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]]


def rk_advance_sensitivity(
    f_jac: HeldJacDynamics,
    x: torch.Tensor,
    h: float,
    wrt: str,
    s: torch.Tensor | None = None,
    index: list[int] | None = None,
    tableau: ButcherTableau = RK4,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One RK step and its forward sensitivity, propagated through the stages by the chain rule.

    With ``S = ∂x/∂w`` at the start of the step (w = the initial state, the held input or some
    parameters), every stage carries its own sensitivity:

        x_i = x + h Σ_j a_ij k_j,          S_i = S + h Σ_j a_ij dk_j
        k_i = f(x_i, u, p),                dk_i = f_x(x_i) S_i + f_w(x_i)   (f_w = 0 for w = x)
        x⁺ = x + h Σ_i b_i k_i,            S⁺ = S + h Σ_i b_i dk_i

    For RK4 these are the paper's recursions: eqs. (32)–(36) for A = ∂x⁺/∂x (w = x, S = I),
    (40)–(44) for ∂x⁺/∂θ (w = θ, S = 0) and, chained over the horizon with u held, (50)–(55) for
    ∂x̂[n+k]/∂u[n] (w = u, S = the previous step's). No autograd: ``f_jac`` supplies the partials
    with u and p held (:meth:`HeldDynamics.f_jac <rknn_torch.plants.base.HeldDynamics.f_jac>`,
    from a plant's :meth:`~rknn_torch.plants.base.Plant.hold`).

    Args:
        f_jac: ``(x, wrt) -> (f, ∂f/∂x, ∂f/∂wrt | None)``.
        x: ``(B, n_x)``; h: the step size (a float).
        wrt: ``"x"``, ``"u"`` or ``"p"``.
        s: ``∂x/∂w (B, n_x, m)`` at the start; ``None`` = the identity (w = x) or zero (w = u, p).
        index: for ``wrt="p"``, the columns of p (default: all).
    Returns:
        ``(x⁺ (B, n_x), S⁺ (B, n_x, m))``.
    """
    h = float(h)
    eye_start = wrt == "x" and s is None  # S = I: the first stage's dk is f_x itself
    if eye_start:
        s = torch.eye(x.shape[1], dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)
    ks: list[torch.Tensor] = []
    dks: list[torch.Tensor] = []
    for i in range(tableau.stages):
        xi, si = rk_combine(x, ks, tableau.a[i], h), rk_combine(s, dks, tableau.a[i], h)
        f, fx, fw = f_jac(xi, wrt)
        if fw is not None and index is not None:
            fw = fw[:, :, index]
        if si is None:  # S_i = 0 (w = u or p, first stage of a step that starts at S = 0)
            dk = fw
        elif eye_start and i == 0:
            dk = fx
        else:
            dk = fx @ si if fw is None else baddbmm(fw, fx, si)
        ks.append(f)
        dks.append(dk)
    return rk_combine(x, ks, tableau.b, h), rk_combine(s, dks, tableau.b, h)

"""A generic, documented rule for the decentralised PID of :mod:`rknn_torch.baselines.pid`.

From the plant's model at an operating point, without simulation or search:

1. **Gain and interaction.** The exact steady-state gain ``G`` of the linearisation in scaled
   units (:func:`rknn_torch.plants.steady.steady_state_gain`) and its relative gain array
   ``Λ = G ∘ (G⁻¹)ᵀ`` (Bristol 1966), :func:`rga`.
2. **Pairing** (:func:`choose_pairing`): every permutation output q → input j; keep those whose
   paired relative gains are all positive (a negative one means the loop changes sign when the
   others close: no decentralised integral controllability) and whose Niederlinski index is
   positive (NI ≤ 0 likewise rules out integral control with all loops closed); choose the
   smallest ``Σ_q |λ_q,j(q) − 1|`` — paired relative gains closest to 1, the least interaction.
   Signs: ``sign(G[q, j(q)])``.
3. **Loop model** (:func:`fopdt`): per paired loop, a first-order-plus-dead-time fit
   ``K e^(−θs) / (τs + 1)`` of the linearised model's step response (output q to input j(q),
   every other input held — the loops are tuned one at a time, as decentralised design does),
   exact on the sampling grid by the matrix exponential, by Smith's two-point method
   (Smith 1972; Seborg, Edgar & Mellichamp, *Process Dynamics and Control*, §7.2), plus T_s/2 of
   dead time for the zero-order hold.
4. **Gains** (:func:`simc_gains`): Skogestad's SIMC PI rule (S. Skogestad, "Simple analytic
   rules for model reduction and PID controller tuning", J. Process Control 13 (2003) 291–309,
   eqs. 27–28) with the "tight" closed-loop time constant τ_c = θ, as per-sample gains of the
   velocity form used by ``pid.py``.

:func:`tune_pid` runs the four steps and keeps every intermediate for the record
(:class:`PIDTuning`). Units: gains in scaled units (u ∈ [0, 1] by its bounds, y by the plant's
``y_scale``), per sample; times τ, θ in the plant's ``time_unit``.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass

import torch

from ..plants import Plant
from ..plants.steady import linearise, steady_state_gain

MAX_LOOPS = 4
""":func:`choose_pairing` enumerates all n! pairings; beyond 4 × 4 a search is the wrong tool."""

LEVEL_28 = 1.0 - math.exp(-1.0 / 3.0)
"""0.2835: a first-order response ``1 − e^(−(t−θ)/τ)`` reaches it at ``t = θ + τ/3`` (Smith's
t28)."""
LEVEL_63 = 1.0 - math.exp(-1.0)
"""0.6321: reached at ``t = θ + τ`` (Smith's t63)."""


def _matrix(G, name: str = "G") -> torch.Tensor:
    t = torch.as_tensor(G, dtype=torch.float64) if not isinstance(G, torch.Tensor) else G
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if t.dim() < 2 or t.shape[-1] != t.shape[-2]:
        raise ValueError(f"{name}: expected a square matrix (…, n, n), got shape {tuple(t.shape)}")
    return t


def rga(G) -> torch.Tensor:
    """Relative gain array ``Λ = G ∘ (G⁻¹)ᵀ`` (element-wise product; Bristol 1966).

    Args:
        G: ``(n, n)`` or batched ``(M, n, n)`` steady-state gain (tensor or nested sequence; any
            units — Λ does not depend on the scaling of inputs and outputs).
    Returns:
        Λ of the same shape; every row and every column sums to 1.
    Raises:
        ValueError: if G is not square or is singular.
    """
    G = _matrix(G)
    inv, info = torch.linalg.inv_ex(G)
    if bool((info != 0).any()) or not bool(torch.isfinite(inv).all()):
        raise ValueError(f"rga: G is singular, no relative gain array: G = {G.tolist()}")
    return G * inv.transpose(-1, -2)


def niederlinski(G, pairing: tuple[int, ...]) -> float:
    """Niederlinski index ``NI = det G̃ / Π_q G[q, j(q)]`` of a pairing (output q → input j(q)),
    ``G̃[:, q] = G[:, j(q)]`` (the columns rearranged so that the paired elements are on the
    diagonal: ``det G̃ = ±det G`` with the parity of the permutation).

    Args:
        G: ``(n, n)`` steady-state gain; pairing: ``(n,)`` input index per output.
    Returns:
        NI (dimensionless). NI ≤ 0 means that, for a stable plant, the loops cannot all have
        integral action and be stable together (Niederlinski 1971; Grosdidier, Morari & Holt
        1985); for 2 × 2, NI = 1/λ11 of the pairing.
    """
    G = _matrix(G)
    Gp = G[:, list(pairing)]  # paired elements on the diagonal
    return float(torch.linalg.det(Gp) / torch.diagonal(Gp).prod())


def choose_pairing(G) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The decentralised pairing by the RGA rule, and the sign of each loop.

    Args:
        G: ``(n, n)`` (or ``(1, n, n)``) steady-state gain, n ≤ :data:`MAX_LOOPS`, any units.
    Returns:
        ``(pairing, signs)``: ``pairing[q]`` = the input that controls output q, ``signs[q] =
        sign(G[q, pairing[q]]) ∈ {−1.0, +1.0}``.
    Raises:
        ValueError: G not square, n > 4, G singular, or no pairing with all paired relative
            gains positive (then no decentralised PI with integral action in every loop works).

    The rule (Bristol 1966; Skogestad & Postlethwaite, *Multivariable Feedback Control*, §10.6):
    among the n! pairings keep those with every paired λ > 0; prefer those with Niederlinski
    index > 0 (NI ≤ 0 proves, like a negative λ, that the pairing is not decentrally integral
    controllable — so it is treated as a filter rather than a mere tie-break, and a
    ``RuntimeWarning`` says so if no pairing passes it; for 2 × 2 it never bites: NI = 1/λ11);
    among those the smallest ``Σ_q |λ_q,pairing[q] − 1|``; exact ties go to the
    lexicographically first pairing (the diagonal first).
    """
    G = _matrix(G)
    if G.dim() == 3 and G.shape[0] == 1:
        G = G[0]
    if G.dim() != 2:
        raise ValueError(f"choose_pairing: expected one (n, n) matrix, got shape {tuple(G.shape)}")
    n = G.shape[0]
    if n > MAX_LOOPS:
        raise ValueError(
            f"choose_pairing: {n} × {n} has {math.factorial(n)} pairings; at most {MAX_LOOPS} × {MAX_LOOPS}"
        )
    lam = rga(G)
    candidates = []
    for perm in itertools.permutations(range(n)):  # lexicographic: the diagonal comes first
        paired = torch.stack([lam[q, perm[q]] for q in range(n)])
        if bool((paired > 0).all()):
            ni = niederlinski(G, perm)
            candidates.append((ni <= 0.0, float((paired - 1.0).abs().sum()), perm, ni))
    if not candidates:
        raise ValueError(
            f"choose_pairing: no pairing has all paired relative gains positive (RGA = "
            f"{[[round(float(v), 4) for v in row] for row in lam]}); decentralised integral "
            f"control is impossible for G = {G.tolist()}"
        )
    bad_ni, _, perm, ni = min(candidates, key=lambda c: (c[0], c[1]))  # min is stable: ties → first
    if bad_ni:
        warnings.warn(
            f"choose_pairing: every pairing with positive relative gains has Niederlinski index ≤ 0; "
            f"chosen {perm} has NI = {ni:.3g}: the loops will not be stable together with integral action",
            RuntimeWarning,
            stacklevel=2,
        )
    signs = tuple(1.0 if float(G[q, perm[q]]) > 0 else -1.0 for q in range(n))
    return tuple(perm), signs


@dataclass(frozen=True)
class FOPDT:
    """A first-order-plus-dead-time model ``K e^(−θs) / (τs + 1)`` of one loop.

    Attributes:
        K: steady-state gain (the units of the response: scaled for :func:`fopdt`).
        tau: time constant τ, plant time unit.
        theta: effective dead time θ ≥ T_s/2 (includes the zero-order hold's T_s/2), time unit.
        q, j: the output and the input of the loop.
    """

    K: float
    tau: float
    theta: float
    q: int = 0
    j: int = 0


def step_response(
    A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor, T_s: float, steps: int
) -> torch.Tensor:
    """Exact unit-step responses of ``dx/dt = A x + B u``, ``y = C x + D u`` on the sampling grid.

    Args:
        A ``(n_x, n_x)``, B ``(n_x, n_u)``, C ``(n_y, n_x)``, D ``(n_y, n_u)``: continuous-time,
            time in the unit of ``T_s``.
        T_s: sampling time; steps: the last sample N.
    Returns:
        ``Y (N + 1, n_y, n_u)``: ``Y[k, q, j]`` = output q at ``t = k T_s`` after a unit step of
        input j at t = 0 from x = 0 (``Y[0] = D``).

    Why the augmented exponential: ``exp([[A, B], [0, 0]] t) = [[e^(At), ∫₀ᵗ e^(As) ds B], [0, I]]``
    gives the state response to a held input exactly — no integration error and no need for A
    to be invertible — and one batched ``matrix_exp`` over all k has no accumulated round-off.
    """
    nx, nu = B.shape
    aug = torch.zeros(nx + nu, nx + nu, dtype=A.dtype, device=A.device)
    aug[:nx, :nx], aug[:nx, nx:] = A, B
    t = torch.arange(steps + 1, dtype=A.dtype, device=A.device) * T_s
    gamma = torch.linalg.matrix_exp(aug * t.view(-1, 1, 1))[:, :nx, nx:]  # (N + 1, n_x, n_u)
    return C @ gamma + D


def _crossing(t: torch.Tensor, s: torch.Tensor, level: float, start: int) -> float:
    """First time after sample ``start`` at which the normalised response ``s`` reaches ``level``.

    Interpolated in ``log(1 − s)`` where both samples are below 1: linear in t for a first-order
    response, so a first-order system is fitted exactly whatever the sampling; linearly otherwise
    (an overshoot past 1 within the interval).
    """
    hit = (s[start + 1 :] >= level).nonzero()
    if hit.numel() == 0:
        raise ValueError(f"fopdt: the normalised response never reaches {level:.3f}: lengthen horizon_steps")
    k = start + 1 + int(hit[0])
    ta, tb, sa, sb = float(t[k - 1]), float(t[k]), float(s[k - 1]), float(s[k])
    if sb < 1.0:
        la, lb, lv = math.log1p(-sa), math.log1p(-sb), math.log1p(-level)
        return ta + (tb - ta) * (lv - la) / (lb - la) if lb != la else tb
    return ta + (tb - ta) * (level - sa) / (sb - sa)


def smith_fit(response: torch.Tensor, K: float, T_s: float, q: int = 0, j: int = 0) -> FOPDT:
    """Smith's two-point FOPDT fit of one sampled step response.

    Args:
        response: ``(N + 1,)`` the response at ``t = k T_s``, k = 0 … N, to a unit step at t = 0.
        K: its final value (the exact steady-state gain; ≠ 0).
        T_s: sampling time (the grid, and the hold's T_s/2 of dead time).
    Returns:
        :class:`FOPDT` with ``τ = 1.5 (t63 − t28)``, ``θ = max(t63 − τ, 0) + T_s/2``.

    t28 and t63 are where ``s = response / K`` first reaches 1 − e^(−1/3) and 1 − e^(−1) (the
    exact "28 %" and "63 %" of a first-order response, so that one is recovered exactly).
    Inverse response: where s dips below 0 first (a right-half-plane zero: the Van de Vusse C_B
    answers F/V the wrong way first), both crossings are taken after the last sample with
    s < 0 — the undershoot then counts as dead time, in the spirit of Skogestad's half rule,
    which adds the inverse-response time constant to θ. The T_s/2 is the zero-order hold's
    average delay: the input of a sampled loop acts, on average, half a period late.
    """
    if K == 0.0 or not math.isfinite(K):
        raise ValueError(f"fopdt: loop y{q} ← u{j} has steady-state gain {K}: nothing to fit")
    s = response / K
    t = torch.arange(s.shape[0], dtype=s.dtype) * T_s
    neg = (s < 0).nonzero()
    start = int(neg[-1]) if neg.numel() else 0
    t28 = _crossing(t, s, LEVEL_28, start)
    t63 = _crossing(t, s, LEVEL_63, start)
    tau = 1.5 * (t63 - t28)
    theta = max(t63 - tau, 0.0) + 0.5 * T_s
    return FOPDT(K=float(K), tau=tau, theta=theta, q=q, j=j)


def fopdt_linear(
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor,
    T_s: float,
    pairing: tuple[int, ...],
    horizon_steps: int | None = None,
) -> tuple[FOPDT, ...]:
    """FOPDT fits of the paired loops of a linear model (the entry point of :func:`fopdt`).

    Args:
        A ``(n_x, n_x)``, B ``(n_x, n_u)``, C ``(n_y, n_x)``, D ``(n_y, n_u)``: a stable
            continuous-time model (time in the unit of ``T_s``; a leading batch of 1 is dropped).
        T_s: sampling time. pairing: ``pairing[q]`` = the input of output q's loop.
        horizon_steps: samples of the step response; None → 10 of the slowest time constants
            (``1 / min |Re λ(A)|``), at least 20, at most 100 000.
    Returns:
        One :class:`FOPDT` per output q (K in the units of C/B, τ and θ in the unit of T_s).
    Raises:
        ValueError: if A is not asymptotically stable (a step response that does not settle
            has no FOPDT fit) or a response never reaches 63 %.
    """
    A, B, C, D = (m[0] if m.dim() == 3 else m for m in (A, B, C, D))
    eig = torch.linalg.eigvals(A)
    if bool((eig.real >= 0).any()):
        raise ValueError(f"fopdt: the linear model is not stable (eigenvalues {eig.tolist()})")
    if horizon_steps is None:
        slowest = 1.0 / float((-eig.real).min())
        horizon_steps = int(min(max(math.ceil(10.0 * slowest / T_s), 20), 100_000))
    G = D - C @ torch.linalg.solve(A, B)
    Y = step_response(A, B, C, D, T_s, horizon_steps)
    return tuple(smith_fit(Y[:, q, j], float(G[q, j]), T_s, q, j) for q, j in enumerate(pairing))


def fopdt(
    plant: Plant,
    x: torch.Tensor,
    u: torch.Tensor,
    pairing: tuple[int, ...],
    p: torch.Tensor | None = None,
    horizon_steps: int | None = None,
) -> tuple[FOPDT, ...]:
    """Per paired loop, the FOPDT fit (K, τ, θ) of the plant's linearisation at ``(x, u)``.

    Args:
        plant: any plant; x ``(n_x,)`` or ``(1, n_x)`` and u ``(n_u,)`` or ``(1, n_u)``: a steady
            state, physical units; pairing: ``pairing[q]`` = the input of output q's loop;
            p: ``(n_p,)``, ``(1, n_p)`` or None (nominal); horizon_steps: see :func:`fopdt_linear`.
    Returns:
        One :class:`FOPDT` per output: K in scaled units (the step response of ``scale_y(y_q)``
        to a step of ``scale_u(u_j)``; equals the scaled ``G[q, j]``), τ and θ in the plant's
        time unit, θ including T_s/2 for the hold. Every other input is held at its value.
    """
    A, B, C, D = linearise(plant, x, u, p)
    lo, hi = plant.u_bounds(B)
    span, ysc = hi - lo, plant.as_tensor(plant.y_scale, B)
    B, D = B * span, D * span  # per unit of scaled input
    C, D = C / ysc.unsqueeze(-1), D / ysc.unsqueeze(-1)  # scaled output
    return fopdt_linear(A, B, C, D, plant.T_s, pairing, horizon_steps)


def simc_gains(
    K: float,
    tau: float,
    theta: float,
    T_s: float,
    tau_c: float | None = None,
    tau_c_min: float | None = None,
) -> tuple[float, float, float]:
    """SIMC PI gains (Skogestad 2003, eqs. 27–28) as per-sample velocity-form gains.

    Args:
        K, tau, theta: the loop's FOPDT model (K in the controller's units; τ > 0, θ ≥ 0 in the
            time unit of T_s).
        T_s: sampling time.
        tau_c: desired closed-loop time constant; None → θ (Skogestad's "tight" choice: fast
            but robust, gain margin ≈ 3, ~ 10 % overshoot to a set-point step).
        tau_c_min: floor on τ_c, default T_s — with θ ≈ 0 the rule would otherwise give an
            unbounded gain, and a closed loop faster than the sampling is not realisable. 0
            disables the floor.
    Returns:
        ``(k_p, k_i, k_d)`` for ``Δu[n] = k_p (e[n] − e[n−1]) + k_i e[n]`` (``pid.py``'s law):
        ``k_p = K_c``, ``k_i = K_c T_s / τ_I``, ``k_d = 0`` (PI), with
        ``K_c = τ / (K (τ_c + θ))`` and ``τ_I = min(τ, 4 (τ_c + θ))`` — the min detunes the
        integral of a slow (near-integrating) loop for good disturbance rejection. K_c carries
        the sign of K (``pid.py`` applies the loop sign separately: pass |K| there).
    Raises:
        ValueError: K = 0, τ ≤ 0, θ < 0 or τ_c + θ ≤ 0.
    """
    if K == 0.0 or not math.isfinite(K):
        raise ValueError(f"simc_gains: K must be finite and non-zero, got {K}")
    if not tau > 0.0 or not theta >= 0.0:
        raise ValueError(f"simc_gains: need τ > 0 and θ ≥ 0, got τ = {tau}, θ = {theta}")
    tc = theta if tau_c is None else float(tau_c)
    tc = max(tc, T_s if tau_c_min is None else tau_c_min)
    if not tc + theta > 0.0:
        raise ValueError(f"simc_gains: τ_c + θ must be > 0, got τ_c = {tc}, θ = {theta}")
    kc = tau / (K * (tc + theta))
    tau_i = min(tau, 4.0 * (tc + theta))
    return kc, kc * T_s / tau_i, 0.0


@dataclass(frozen=True)
class PIDTuning:
    """The gains of :func:`tune_pid` with everything they came from.

    Attributes:
        plant: the plant's name.
        pairing: ``pairing[q]`` = the input that controls output q (:class:`~rknn_torch.baselines.pid.PIDController`'s pairing).
        signs: the sign of each loop's steady-state gain (applied by the controller).
        kp, ki, kd: per-sample gains per output q, scaled units (``pid.py``'s ``PIDConfig``).
        G: ``(n_y, n_u)`` scaled steady-state gain at the operating point.
        rga: ``(n_y, n_u)`` its relative gain array.
        niederlinski: NI of the pairing.
        models: the FOPDT fit per output (K scaled, τ and θ in the plant's time unit).
        tau_c: the closed-loop time constant used per output (after the T_s floor).
        x, u: ``(n_x,)``, ``(n_u,)`` the operating point, physical.
    """

    plant: str
    pairing: tuple[int, ...]
    signs: tuple[float, ...]
    kp: tuple[float, ...]
    ki: tuple[float, ...]
    kd: tuple[float, ...]
    G: torch.Tensor
    rga: torch.Tensor
    niederlinski: float
    models: tuple[FOPDT, ...]
    tau_c: tuple[float, ...]
    x: torch.Tensor
    u: torch.Tensor

    def gains(self) -> dict[str, tuple[float, ...]]:
        """``{"kp": …, "ki": …, "kd": …}``, the gains of :class:`~rknn_torch.baselines.pid.PIDConfig`."""
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}


def tune_pid(
    plant: Plant,
    x: torch.Tensor | None = None,
    u: torch.Tensor | None = None,
    p: torch.Tensor | None = None,
    tau_c_factor: float = 1.0,
    horizon_steps: int | None = None,
) -> PIDTuning:
    """Pairing, signs and SIMC PI gains of the decentralised PID from the plant's model.

    Args:
        plant: a plant with n_u = n_y ≤ 4 and a stable linearisation at the operating point.
        x, u: ``(n_x,)``/``(1, n_x)`` and ``(n_u,)``/``(1, n_u)`` a steady state, physical; None →
            the documented one (:meth:`Plant.steady_state`).
        p: ``(n_p,)``, ``(1, n_p)`` or None (nominal).
        tau_c_factor: τ_c = factor · θ per loop (1 = SIMC "tight"; larger = smoother, more
            robust), floored at T_s (:func:`simc_gains`).
        horizon_steps: see :func:`fopdt_linear`.
    Returns:
        :class:`PIDTuning` (kd = 0: PI). The gains are computed from |K|: the sign lives in
        ``signs``, as ``pid.py`` applies it.
    Raises:
        ValueError: from :func:`choose_pairing` (no feasible pairing) or :func:`fopdt`.

    A ``RuntimeWarning`` is issued if ``(x, u)`` is not a steady state (``|f| T_s / x_scale``
    above 1e-6): the steady-state gain and the step response assume one.
    """
    if x is None or u is None:
        x0, u0 = plant.steady_state()
        x = x0 if x is None else x
        u = u0 if u is None else u
    x = torch.as_tensor(x, dtype=torch.float64).reshape(1, -1)
    u = torch.as_tensor(u, dtype=torch.float64).reshape(1, -1)
    pp = plant.nominal_params() if p is None else torch.as_tensor(p, dtype=torch.float64).reshape(1, -1)
    drift = float((plant.f(x, u, pp).abs() * plant.T_s / (x.abs() + 1e-2)).max())
    if drift > 1e-6:
        warnings.warn(
            f"tune_pid: ({x.tolist()}, {u.tolist()}) is not a steady state of {plant.name!r} "
            f"(relative drift {drift:.3g} per sample); the tuning assumes one",
            RuntimeWarning,
            stacklevel=2,
        )
    G = steady_state_gain(plant, x, u, pp)[0]
    lam = rga(G)
    pairing, signs = choose_pairing(G)
    models = fopdt(plant, x, u, pairing, pp, horizon_steps)
    kp, ki, kd, tcs = [], [], [], []
    for m in models:
        tc = max(tau_c_factor * m.theta, plant.T_s)
        a, b, c = simc_gains(abs(m.K), m.tau, m.theta, plant.T_s, tau_c=tc)
        kp.append(a)
        ki.append(b)
        kd.append(c)
        tcs.append(tc)
    return PIDTuning(
        plant=plant.name,
        pairing=pairing,
        signs=signs,
        kp=tuple(kp),
        ki=tuple(ki),
        kd=tuple(kd),
        G=G,
        rga=lam,
        niederlinski=niederlinski(G, pairing),
        models=models,
        tau_c=tuple(tcs),
        x=x[0],
        u=u[0],
    )

"""Steady states, operating points and linearisations of a :class:`~rknn_torch.plants.base.Plant`.

The numerical building blocks behind pretraining's feasible levels, the PID rule
(:mod:`rknn_torch.baselines.pid_rule`) and any check of "which inputs hold this set-point":

- :func:`solve_steady_state` — batched: output targets ``y (M, n_y)`` → steady ``(x, u)`` with a
  residual, a convergence flag and an inside-the-bounds flag (:class:`SteadyState`);
- :func:`operating_point` — one set-point, or a ``ValueError`` that says why there is none;
- :func:`steady_state_gain` — the exact steady-state gain of the linearisation;
- :func:`linearise` — the continuous-time ``(A, B, C, D)``.

Everything is in the plant's physical units unless a docstring says "scaled": inputs scaled by
their bounds to [0, 1] (:meth:`Plant.scale_u`), outputs by ``(y − y_offset)/y_scale``
(:meth:`Plant.scale_y`), time in the plant's ``time_unit``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._checks import check_float, check_shape
from ..ops import one_by_one
from .base import Plant

RESTARTS: tuple[float, ...] = (0.25, 0.5, 0.75)
"""Default restart inputs of :func:`solve_steady_state`, as fractions of each input's range."""

BOUND_TOL = 1e-9
"""Slack of the inside-the-bounds test in scaled units (a fraction of the input range; for the
states, of the state scale): a steady state computed to ~1e-12 exactly at a bound counts inside."""


@dataclass(frozen=True)
class SteadyState:
    """The result of :func:`solve_steady_state` for M targets.

    Attributes:
        x: ``(M, n_x)`` steady state, physical units.
        u: ``(M, n_u)`` the input that holds it, physical units.
        residual: ``(M,)`` max-norm of the scaled equations ``[f·T_s/x_scale; scale_y(g) −
            scale_y(y)]`` at ``(x, u)``; ``inf`` where Newton produced a non-finite value.
        ok: ``(M,)`` bool, ``residual ≤ tol`` (converged).
        inside: ``(M,)`` bool, the inputs lie within ``[u_min, u_max]`` and the states within
            ``[x_min, x_max]`` (a ``None`` bound is no bound), up to :data:`BOUND_TOL`. It says
            nothing about convergence: read it together with ``ok``.
    """

    x: torch.Tensor
    u: torch.Tensor
    residual: torch.Tensor
    ok: torch.Tensor
    inside: torch.Tensor

    @property
    def feasible(self) -> torch.Tensor:
        """``(M,)`` bool: converged and inside the bounds — a set-point the plant can hold."""
        return self.ok & self.inside


def _rows(name: str, t, n: int, M: int | None, like: torch.Tensor | None) -> torch.Tensor:
    """``t`` as an ``(M, n)`` tensor: a ``(n,)`` or ``(1, n)`` value is repeated over the batch;
    a sequence becomes a tensor of ``like``'s dtype and device (float64 without ``like``)."""
    if not isinstance(t, torch.Tensor):
        dtype = like.dtype if like is not None else torch.float64
        device = like.device if like is not None else "cpu"
        t = torch.as_tensor(t, dtype=dtype, device=device)
    elif like is not None:
        t = t.to(dtype=like.dtype, device=like.device)
    if t.dim() == 1:
        t = t.unsqueeze(0)
    if M is not None and t.shape[0] == 1 and M != 1 and t.dim() == 2:
        t = t.expand(M, -1)
    check_shape(name, t, ("M" if M is None else M, n))
    return t


def _x_scale(plant: Plant, like: torch.Tensor) -> torch.Tensor:
    """``(n_x,)`` state scale ``|x0| + 1e-2`` from the documented steady state.

    As in pretraining's ``steady_states`` (:mod:`rknn_torch.app.pretrain`): O(1) state
    coordinates for Newton and the residual (C_A ≈ 1.4 mol/l and T ≈ 407 K of the reactor weigh
    alike); the 1e-2 keeps a state documented at 0 from a zero scale. Fixed per plant, not per
    guess, so residuals of different guesses and restarts are comparable.
    """
    return plant.as_tensor(plant.x0, like).abs() + 1e-2


def _scaled_system(plant: Plant, x, u, p, ys, xs):
    """Residual ``r (M, n_x + n_y)`` and its Jacobian ``(M, n_x + n_y, n_x + n_u)`` in the Newton
    coordinates ``z = (x/xs, scale_u(u))``, from the plant's own partials (exact: hand-derived for
    the built-in plants, torch.func otherwise)."""
    lo, hi = plant.u_bounds(u)
    span = hi - lo
    ts = plant.T_s
    f, fx, fu = plant.f_jac(x, u, p, "u")
    y, H, Du = plant.g_jac(x, u)
    ysc = plant.as_tensor(plant.y_scale, x)
    r = torch.cat([f * ts / xs, plant.scale_y(y) - ys], dim=1)
    # chain rule for x = xs ⊙ z_x, u = lo + span ⊙ z_u; rows divided by the residual's scales
    row_f = (ts / xs).unsqueeze(-1)
    j_fx = fx * row_f * xs
    j_fu = fu * row_f * span
    j_gx = H / ysc.unsqueeze(-1) * xs
    j_gu = (
        Du / ysc.unsqueeze(-1) * span
        if Du is not None
        else torch.zeros(x.shape[0], plant.n_y, plant.n_u, dtype=x.dtype, device=x.device)
    )
    jac = torch.cat([torch.cat([j_fx, j_fu], dim=2), torch.cat([j_gx, j_gu], dim=2)], dim=1)
    return r, jac


def _scaled_equations(plant: Plant, z: torch.Tensor, p, ys, xs) -> torch.Tensor:
    """``(M, n_x + n_y)`` the scaled equations ``[f T_s / xs, scale_y(g) − ys]`` at ``z`` (the
    residual of :func:`_scaled_system`, without its Jacobian)."""
    nx = plant.n_x
    x, u = z[:, :nx] * xs, plant.unscale_u(z[:, nx:])
    return torch.cat([plant.f(x, u, p) * plant.T_s / xs, plant.scale_y(plant.g(x, u)) - ys], dim=1)


def _residual(plant: Plant, z: torch.Tensor, p, ys, xs) -> torch.Tensor:
    """``(M,)`` max-norm of the scaled equations at ``z`` (inf where non-finite)."""
    res = _scaled_equations(plant, z, p, ys, xs).abs().amax(-1)
    return torch.where(torch.isfinite(res), res, torch.full_like(res, torch.inf))


LINE_SEARCH = tuple(0.5**k for k in range(10))
"""Step fractions tried by :func:`_newton`'s backtracking, longest first."""


def _newton(plant: Plant, z: torch.Tensor, p, ys, xs, iterations: int, tol: float):
    """Damped Newton from ``z (M, n_x + n_u)``; returns ``(z, residual (M,))``.

    Two safeguards on the full Newton step ``dz``:

    - the cap of pretraining's ``steady_states`` (:mod:`rknn_torch.app.pretrain`): no coordinate
      moves by more than 0.5 (half an input range, half a state scale) per iteration — far from
      the solution the square roots and Arrhenius factors make the linear model poor, and a long
      step can leave the region where f is defined well (negative levels, runaway temperatures);
    - a backtracking line search (new here): of the fractions :data:`LINE_SEARCH` of the capped
      step, the longest one that decreases the residual's 2-norm by the Armijo factor
      ``1 − 1e-4 α``, else the one with the smallest residual. Without it the exact three-tank
      flows ``sgn(d) sqrt|d|`` (infinite slope at d = 0) stall Newton next to a steady state with
      two levels nearly equal — (0.15, 0.25) m has h3 = h1 − 0.2 mm: measured, 3e-4 after 50
      iterations, 3e-16 with the search. All fractions are evaluated in one batched call of f
      (one call per fraction from :data:`~rknn_torch.ops.ONE_BY_ONE_BATCH` environments on: the
      same step, bit for bit).

    A singular or non-finite step is replaced by no step (that environment stays where it is and
    is reported as not converged).
    """
    nx = plant.n_x
    for _ in range(iterations):
        x, u = z[:, :nx] * xs, plant.unscale_u(z[:, nx:])
        r, jac = _scaled_system(plant, x, u, p, ys, xs)
        res = r.abs().amax(-1)
        # stop once every environment is far below tol (or hopeless): the rest is round-off
        if bool(((res <= 1e-3 * tol) | ~torch.isfinite(res)).all()):
            break
        z = _damped_step(plant, z, r, jac, p, ys, xs)
    return z, _residual(plant, z, p, ys, xs)


def _damped_step(plant: Plant, z, r, jac, p, ys, xs) -> torch.Tensor:
    """One step of :func:`_newton` from ``z (M, n)`` with the residual ``r`` and its Jacobian
    ``jac`` there: the capped Newton step, then the backtracking line search (no host sync)."""
    n = z.shape[1]
    alphas = plant.as_tensor(LINE_SEARCH, z)
    S, M = alphas.numel(), z.shape[0]
    dz = torch.linalg.solve_ex(jac, -r.unsqueeze(-1))[0].squeeze(-1)
    dz = torch.where(torch.isfinite(dz), dz, torch.zeros_like(dz))
    dz = dz * torch.clamp(0.5 / dz.abs().amax(-1, keepdim=True).clamp_min(1e-300), max=1.0)
    r_norm = r.norm(dim=-1)
    if one_by_one(M):
        return _line_search_one_by_one(plant, z, dz, alphas, r_norm, p, ys, xs)
    cand = z.unsqueeze(0) + alphas.view(S, 1, 1) * dz.unsqueeze(0)  # (S, M, n)
    norm = _candidate_norm(plant, cand.reshape(S * M, n), p.repeat(S, 1), ys.repeat(S, 1), xs).view(S, M)
    armijo = norm <= (1.0 - 1e-4 * alphas.view(S, 1)) * r_norm.unsqueeze(0)
    first = torch.where(armijo.any(0), armijo.to(torch.int8).argmax(0), norm.argmin(0))  # (M,)
    return cand[first, torch.arange(M, device=z.device)].reshape(M, n)


def _candidate_norm(plant: Plant, zc: torch.Tensor, p, ys, xs) -> torch.Tensor:
    """``(M,)`` 2-norm of the scaled equations at the candidates ``zc (M, n)``, +Inf where not finite."""
    norm = _scaled_equations(plant, zc, p, ys, xs).norm(dim=-1)
    return torch.where(torch.isfinite(norm), norm, torch.full_like(norm, torch.inf))


def _line_search_one_by_one(plant: Plant, z, dz, alphas, r_norm, p, ys, xs) -> torch.Tensor:
    """:func:`_damped_step`'s search, one fraction after the other (:func:`rknn_torch.ops.one_by_one`):
    the first fraction that meets the Armijo test, else the first of least norm."""
    found = best = best_norm = chosen = None
    for k, alpha in enumerate(alphas):
        cand = z + alphas[k : k + 1] * dz  # the batched form's z + α dz, row by row
        norm = _candidate_norm(plant, cand, p, ys, xs)
        armijo = norm <= (1.0 - 1e-4 * alpha) * r_norm
        if k == 0:
            found, chosen, best, best_norm = armijo, cand, cand, norm
            continue
        take = armijo & ~found  # the first fraction that passes
        chosen = torch.where(take.unsqueeze(-1), cand, chosen)
        found = found | armijo
        better = norm < best_norm  # strict: the first of equal norms stays, as in argmin
        best = torch.where(better.unsqueeze(-1), cand, best)
        best_norm = torch.where(better, norm, best_norm)
    return torch.where(found.unsqueeze(-1), chosen, best)


def newton_step(
    plant: Plant, x: torch.Tensor, u: torch.Tensor, y_target: torch.Tensor, p: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One damped Newton step of :func:`solve_steady_state` from ``(x (M, n_x), u (M, n_u))``
    towards the outputs ``y_target (M, n_y)`` with parameters ``p (M, n_p)`` (physical units), no
    restarts and no host sync: for a caller that iterates across sampling steps (the controller's
    steady-state target, :mod:`rknn_torch.control.retarget`). Returns ``(x, u, residual (M,),
    inside (M,))`` after the step, ``residual`` and ``inside`` as in :class:`SteadyState`."""
    xs = _x_scale(plant, x)
    ys = plant.scale_y(y_target)
    z = torch.cat([x / xs, plant.scale_u(u)], dim=1)
    r, jac = _scaled_system(plant, x, u, p, ys, xs)
    z = _damped_step(plant, z, r, jac, p, ys, xs)
    nx = plant.n_x
    return z[:, :nx] * xs, plant.unscale_u(z[:, nx:]), _residual(plant, z, p, ys, xs), _inside(plant, z, xs)


def _inside(plant: Plant, z: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
    """``(M,)`` bool: scaled inputs in [0, 1] and states within their physical bounds (± BOUND_TOL)."""
    nx = plant.n_x
    us = z[:, nx:]
    ok = ((us >= -BOUND_TOL) & (us <= 1.0 + BOUND_TOL)).all(-1)
    x = z[:, :nx] * xs
    for i, (lo, hi) in enumerate(zip(plant.x_min, plant.x_max, strict=True)):
        if lo is not None:
            ok &= x[:, i] >= lo - BOUND_TOL * xs[i]
        if hi is not None:
            ok &= x[:, i] <= hi + BOUND_TOL * xs[i]
    return ok & torch.isfinite(z).all(-1)


def solve_steady_state(
    plant: Plant,
    y_target: torch.Tensor,
    p: torch.Tensor | None = None,
    x_guess: torch.Tensor | None = None,
    u_guess: torch.Tensor | None = None,
    iterations: int = 50,
    tol: float = 1e-10,
    restarts: tuple[float, ...] = RESTARTS,
) -> SteadyState:
    """Steady states ``f(x, u, p) = 0`` whose outputs are ``g(x, u) = y_target``, batched.

    Args:
        plant: any plant with ``n_u == n_y`` (as many inputs as outputs to pin: the system is then
            square, n_x + n_y equations in n_x + n_u unknowns).
        y_target: ``(M, n_y)`` (or ``(n_y,)``) output targets, physical units.
        p: ``(M, n_p)``, ``(n_p,)`` or None (the nominal parameters).
        x_guess: ``(M, n_x)`` or ``(n_x,)`` physical; None → the documented steady state ``x0``.
        u_guess: ``(M, n_u)`` or ``(n_u,)`` physical; None → the documented input ``u0``.
        iterations: Newton iterations per attempt.
        tol: convergence threshold on the residual's max-norm (scaled, see below).
        restarts: input fractions of the restarts (see below); ``()`` for none.
    Returns:
        :class:`SteadyState` with ``x (M, n_x)``, ``u (M, n_u)`` physical, ``residual``, ``ok``,
        ``inside`` ``(M,)``. Environments are independent: the result of one does not depend on M.
    Raises:
        ValueError: if ``n_u != n_y`` (naming the plant and both sizes) or a shape is wrong.

    Decisions
        Equations and unknowns (as pretraining's ``steady_states``, :mod:`rknn_torch.app.pretrain`):
        Newton solves ``[f·T_s / x_scale; scale_y(g) − scale_y(y)] = 0`` over
        ``z = (x / x_scale, scale_u(u))`` with ``x_scale = |x0| + 1e-2`` — every equation and
        unknown O(1), so one ``tol`` fits all plants. ``f·T_s / x_scale`` is the relative state
        change per sampling period that the residual would cause. The inputs are not constrained
        during the solve: a target that needs an input beyond its bounds still converges
        (``ok``), and ``inside`` tells.

        Jacobian: ``plant.f_jac(…, "u")`` and ``plant.g_jac`` — exact and hand-derived for the
        built-in plants (torch.func for any other), chained into the scaled coordinates.

        Damping: the Newton step is shortened so that no scaled coordinate moves more than 0.5
        per iteration (as in pretraining), then a backtracking line search on the residual's
        2-norm picks the step length (not in pretraining: it rescues steady states next to the
        infinite slope of the exact three-tank flows, see ``_newton``); non-finite steps are
        dropped. Float64 is assumed: in float32 pass ``tol`` ≈ 1e-5.

        Restarts: an environment whose first attempt (from the guess) did not converge, or
        converged with inputs or states outside the bounds, is solved again from the guessed state
        with every input at each fraction in ``restarts`` of its range (default 0.25, 0.5, 0.75),
        and, where a state was guessed (``x_guess``), also from the documented steady state with
        those inputs — a poor state guess then does not spoil every restart.
        A plant with several steady states for one output (the Van de Vusse reactor: two
        dilution rates give the same C_B at a given T) may have one branch inside the bounds and
        one outside, or Newton from the guess may fail where a start elsewhere succeeds.

        Choice among the attempts: converged and inside first, then converged (outside), then
        the smallest residual; among equals the solution closest to the guess in the Newton
        coordinates z (Euclidean), so a guess on a branch selects that branch. The first
        attempt's solution is kept whenever it converged inside (no restart is run for it).
    """
    if plant.n_u != plant.n_y:
        raise ValueError(
            f"solve_steady_state: plant {plant.name!r} has n_u = {plant.n_u} inputs and n_y = "
            f"{plant.n_y} outputs; a steady state for given outputs needs n_u == n_y"
        )
    like = y_target if isinstance(y_target, torch.Tensor) and y_target.is_floating_point() else None
    y_target = _rows("y_target", y_target, plant.n_y, None, like)
    check_float("y_target", y_target)
    M, dt, dev = y_target.shape[0], y_target.dtype, y_target.device
    x0, u0 = plant.steady_state(M, dt, dev)
    p = plant.nominal_params(M, dt, dev) if p is None else _rows("p", p, plant.n_p, M, y_target)
    xg = x0 if x_guess is None else _rows("x_guess", x_guess, plant.n_x, M, y_target)
    ug = u0 if u_guess is None else _rows("u_guess", u_guess, plant.n_u, M, y_target)
    xs = _x_scale(plant, y_target)
    ys = plant.scale_y(y_target)
    nx = plant.n_x

    z_guess = torch.cat([xg / xs, plant.scale_u(ug)], dim=1)
    z, res = _newton(plant, z_guess, p, ys, xs, iterations, tol)
    inside = _inside(plant, z, xs)
    retry = ~((res <= tol) & inside)
    if restarts and bool(retry.any()):
        idx = retry.nonzero().flatten()
        m = idx.numel()
        starts = [z_guess[idx]]  # the guessed state, and the documented one if a state was guessed
        if x_guess is not None:
            starts.append(torch.cat([x0[idx] / xs, z_guess[idx, nx:]], dim=1))
        frac = torch.tensor(restarts, dtype=dt, device=dev)
        # attempt a = (start s, fraction k) of environment idx[i] is row a·m + i
        zr = torch.cat(starts, dim=0).repeat(len(restarts), 1)
        R = zr.shape[0] // m
        zr[:, nx:] = frac.repeat_interleave(len(starts) * m).unsqueeze(-1).expand(-1, plant.n_u)
        zr, rr = _newton(plant, zr, p[idx].repeat(R, 1), ys[idx].repeat(R, 1), xs, iterations, tol)
        # candidates (1 + R, m, ·): the first attempt, then the restarts
        zc = torch.cat([z[idx].unsqueeze(0), zr.view(R, m, -1)], dim=0)
        rc = torch.cat([res[idx].unsqueeze(0), rr.view(R, m)], dim=0)
        ic = torch.cat([inside[idx].unsqueeze(0), _inside(plant, zr, xs).view(R, m)], dim=0)
        okc = rc <= tol
        dist = (zc - z_guess[idx].unsqueeze(0)).norm(dim=-1)
        dist = torch.where(torch.isfinite(dist), dist, torch.full_like(dist, torch.inf))
        # lexicographic rank: (converged & inside) > converged > not; then the residual (among
        # the non-converged only: converged ones tie at 0 here); then the distance to the guess
        tier = torch.where(okc & ic, 0.0, torch.where(okc, 1.0, 2.0)).to(dt)
        res_key = torch.where(okc, torch.zeros_like(rc), rc)
        order = torch.stack([tier, res_key, dist], dim=-1)  # (1 + R, m, 3)
        best = torch.zeros(m, dtype=torch.long, device=dev)
        for a in range(1, R + 1):
            cur = order[best, torch.arange(m, device=dev)]
            cand = order[a]
            better = (cand[:, 0] < cur[:, 0]) | (
                (cand[:, 0] == cur[:, 0])
                & ((cand[:, 1] < cur[:, 1]) | ((cand[:, 1] == cur[:, 1]) & (cand[:, 2] < cur[:, 2])))
            )
            best = torch.where(better, torch.full_like(best, a), best)
        ar = torch.arange(m, device=dev)
        z, res, inside = z.clone(), res.clone(), inside.clone()
        z[idx], res[idx], inside[idx] = zc[best, ar], rc[best, ar], ic[best, ar]
    x, u = z[:, :nx] * xs, plant.unscale_u(z[:, nx:])
    return SteadyState(x=x, u=u, residual=res, ok=res <= tol, inside=inside)


def _fmt(signals, values) -> str:
    return ", ".join(f"{s.name} = {float(v):.6g} {s.unit}" for s, v in zip(signals, values, strict=True))


def operating_point(
    plant: Plant, y, p: torch.Tensor | None = None, **solver
) -> tuple[torch.Tensor, torch.Tensor]:
    """The steady state that holds one set-point, inside the bounds, or a clear error.

    Args:
        plant: a plant with ``n_u == n_y``.
        y: ``(n_y,)`` set-point, physical units (a tensor or a sequence of floats).
        p: ``(n_p,)``, ``(1, n_p)`` or None (nominal parameters).
        **solver: passed to :func:`solve_steady_state` (``x_guess``, ``u_guess``, ``iterations``,
            ``tol``, ``restarts``).
    Returns:
        ``(x (1, n_x), u (1, n_u))`` physical units (float64 unless ``y`` is a float tensor).
    Raises:
        ValueError: naming the plant and the requested outputs with their units, and saying
            whether Newton did not converge (with the residual) or the inputs (or states) needed
            lie outside the bounds (with the values found and the bounds).
    """
    like = y if isinstance(y, torch.Tensor) and y.is_floating_point() else None
    yt = _rows("y", y, plant.n_y, 1, like)
    st = solve_steady_state(plant, yt, p, **solver)
    want = _fmt(plant.outputs, yt[0])
    if not bool(st.ok[0]):
        raise ValueError(
            f"plant {plant.name!r}: no steady state found for outputs {want}: Newton did not "
            f"converge (scaled residual {float(st.residual[0]):.3g} > tol, from the guess and "
            f"every restart)"
        )
    if not bool(st.inside[0]):
        u_found = ", ".join(
            f"{s.name} = {float(v):.6g} {s.unit} (bounds [{lo:g}, {hi:g}])"
            for s, v, lo, hi in zip(plant.inputs, st.u[0], plant.u_min, plant.u_max, strict=True)
        )
        x_found = ", ".join(
            f"{s.name} = {float(v):.6g} {s.unit} (bounds [{'-inf' if lo is None else lo}, "
            f"{'inf' if hi is None else hi}])"
            for s, v, lo, hi in zip(plant.states, st.x[0], plant.x_min, plant.x_max, strict=True)
        )
        raise ValueError(
            f"plant {plant.name!r}: outputs {want} have no steady state inside the bounds: the "
            f"steady state found needs inputs outside the bounds: {u_found}; states {x_found}"
        )
    return st.x, st.u


def _point(plant: Plant, x, u, p):
    """``(x (M, n_x), u (M, n_u), p (M, n_p))`` from batched or single values (p None → nominal)."""
    like = x if isinstance(x, torch.Tensor) and x.is_floating_point() else None
    x = _rows("x", x, plant.n_x, None, like)
    u = _rows("u", u, plant.n_u, None, x)
    M = max(x.shape[0], u.shape[0])  # a single x or u is repeated over the other's batch
    x, u = _rows("x", x, plant.n_x, M, x), _rows("u", u, plant.n_u, M, x)
    p = plant.nominal_params(M, x.dtype, x.device) if p is None else _rows("p", p, plant.n_p, M, x)
    return x, u, p


def linearise(
    plant: Plant, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Continuous-time linearisation ``dδx/dt = A δx + B δu``, ``δy = C δx + D δu`` at ``(x, u)``.

    Args:
        x: ``(M, n_x)`` or ``(n_x,)`` physical; u: ``(M, n_u)`` or ``(n_u,)`` physical;
        p: ``(M, n_p)``, ``(n_p,)`` or None (nominal). ``(x, u)`` need not be a steady state.
    Returns:
        ``A (M, n_x, n_x)`` [1/time], ``B (M, n_x, n_u)``, ``C (M, n_y, n_x)``, ``D (M, n_y, n_u)``
        in physical units (time in the plant's ``time_unit``), from the plant's own partials
        (:meth:`Plant.f_jac`, :meth:`Plant.g_jac`); ``D`` is zero where ``g`` ignores ``u``.
    """
    x, u, p = _point(plant, x, u, p)
    _, A, B = plant.f_jac(x, u, p, "u")
    _, C, D = plant.g_jac(x, u)
    if D is None:
        D = torch.zeros(x.shape[0], plant.n_y, plant.n_u, dtype=x.dtype, device=x.device)
    # the built-in partials may be shared or expanded constants: hand out independent tensors
    return A.clone(), B.expand(x.shape[0], -1, -1).clone(), C.clone(), D.clone()


def slowest_time_constant(
    plant: Plant, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor | None = None
) -> float:
    """The slowest open-loop time constant 1/min |Re λ| of ∂f/∂x over the points ``(x, u)`` (the
    plant's time unit): how long a level takes to settle without control. The pretraining warns
    when its reference holds are shorter (:mod:`rknn_torch.app.pretrain`); the stress study
    holds each level for several of them."""
    A, *_ = linearise(plant, x, u, p)
    re = torch.linalg.eigvals(A).real.abs().clamp_min(1e-12)
    return float(1.0 / re.min())


def steady_state_gain(
    plant: Plant, x: torch.Tensor, u: torch.Tensor, p: torch.Tensor | None = None, scaled: bool = True
) -> torch.Tensor:
    """Exact steady-state gain of the linearisation at ``(x, u)``: ``G = D − C A⁻¹ B``.

    That is ``∂g/∂u − H (∂f/∂x)⁻¹ ∂f/∂u``: the output change per input change once the state
    has settled (``0 = A δx + B δu`` → ``δx = −A⁻¹ B δu``). Meaningful at a steady state with
    ``A`` invertible (a singular A, e.g. an integrating plant, gives inf/NaN entries).

    Args:
        x: ``(M, n_x)`` or ``(n_x,)`` physical; u: ``(M, n_u)`` or ``(n_u,)`` physical;
        p: ``(M, n_p)``, ``(n_p,)`` or None (nominal).
        scaled: True → in controller coordinates, ``G_s[q, j] = G[q, j] (u_max_j − u_min_j) /
            y_scale_q`` (the units of :mod:`rknn_torch.baselines.pid`); False → physical
            (output unit per input unit).
    Returns:
        ``G (M, n_y, n_u)``.
    """
    A, B, C, D = linearise(plant, x, u, p)
    G = D - C @ torch.linalg.solve(A, B)
    if scaled:
        lo, hi = plant.u_bounds(G)
        G = G * (hi - lo) / plant.as_tensor(plant.y_scale, G).unsqueeze(-1)
    return G

"""The K-step prediction objective (paper eqs. 2, 5, 10–11, 71).

For one sampling step, with the state estimate x̃[n], the parameter estimate θ̂, the future
references r[n+1..n+K] and the previous control u[n−1] fixed, the residual is a function of
the (held) control u[n] alone:

    ê(u) = [ r_1[n+1] − ŷ_1[n+1], …, r_1[n+K] − ŷ_1[n+K], …, r_Q[n+K] − ŷ_Q[n+K],
             √λ_1 (u_1 − u_1[n−1]), …, √λ_R (u_R − u_R[n−1]) ]                 (5), (71)
    F(u) = ‖ê(u)‖²                                                             (2)

Decisions (docs/decisions.md):
- eq. (71) writes √λ(Δu[n] − Δu[n−1]); eq. (2) and (5) write √λ(u[n] − u[n−1]): we follow (2).
- u[n−1] is the caller's choice (``u_prev``): the loop passes the network's own last output
  u⁺[n−1] clamped to the bounds by default, or the applied u*[n−1] (see ``loop.py``).
- The prediction uses u[n] unclipped: clipping inside the model would zero the gradient
  whenever an input saturates and stall the LM adaptation; the bounds are applied to u*.
  But an unbounded model lets the optimum lie at physically impossible inputs (a negative pump
  flow that drains a tank): the LM then drives the network there, its clamped integrator
  saturates and the RBF widths collapse (measured on the three tanks). So the loop adds R rows
  √κ·max(0, u − 1, −u) on the scaled inputs (``controller.bound_penalty`` = κ; 0 gives eq. 5
  exactly): F is then the paper's objective plus a penalty that is zero inside the bounds.
- Everything is in the controller's scaled coordinates (u ∈ [0,1], y by the plant's scale).
- An environment that left a parked set-point (:mod:`.retarget`) gets R more rows
  √w·(u − u_ss), u_ss the model's steady-state input for the reference (w = 0 elsewhere).

``J_m = ∂ê/∂u`` (eq. 11): its prediction rows are −∂ŷ[n+k]/∂u[n], from the paper's recursions
(50)–(55) carried through the RK stages (``derivatives="analytic"``, the default) or from
``torch.func`` (``"autograd"``, the reference); its √λ rows are diag(√λ) (eq. 11 writes a full
row of √λ_r — the derivative of √λ_r (u_r − u_r[n−1]) is diagonal), the bound rows
√κ·diag(1[u > 1] + 1[u < 0]).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..jacobians import batched_jacobian, check_method
from ..model import RKModel
from ..ops import one_by_one, solve, sum_last


@dataclass
class PredictionProblem:
    """The fixed data of one step's objective.

    Attributes:
        model: the RK model (plant + scheme), physical units.
        x: x̃[n] ``(B, n_x)``, physical.
        p: θ̂ ``(B, n_p)``, physical.
        r: r[n+1..n+K] ``(B, K, Q)``, scaled.
        u_prev: u[n−1] ``(B, R)``, scaled (the network's clamped u⁺[n−1] or the applied u*[n−1]).
        sqrt_lam: √λ ``(R,)`` or per environment ``(B, R)``.
        sqrt_bound: √κ of the input-bound penalty (0 = none, the paper's eq. 5 exactly); a float or
            a per-environment ``(B, 1)`` tensor.
        derivatives: ``"analytic"`` (the RK sensitivity recursions) or ``"autograd"`` (torch.func),
            for J_m here and for G = ∂u/∂Θ in the structured LM step.
        u_target: the model's steady-state input for the reference ``(B, R)``, scaled, or None: with
            it the residual ends with the target rows √w·(u − u_target) (:mod:`.retarget`).
        sqrt_target: √w of those rows, ``(B, 1)`` (0 for an environment that is not recovering).
    """

    model: RKModel
    x: torch.Tensor
    p: torch.Tensor
    r: torch.Tensor
    u_prev: torch.Tensor
    sqrt_lam: torch.Tensor
    sqrt_bound: float | torch.Tensor = 0.0
    derivatives: str = "analytic"
    input_margin: float | None = None
    sqrt_terminal: float = 0.0
    x_ss: torch.Tensor | None = None
    u_target: torch.Tensor | None = None
    sqrt_target: float | torch.Tensor = 0.0

    def __post_init__(self) -> None:
        check_method(self.derivatives)

    @property
    def has_terminal_rows(self) -> bool:
        return self.sqrt_terminal > 0

    def steady(self, u_s: torch.Tensor, iterations: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x_ss (B, n_x), ok (B,))``: the model's steady state under the held input ``u_s`` —
        Newton on f(x, u, θ̂) = 0 from the warm start ``x_ss`` (the last step's); ``ok`` where it
        converged (|f| T_s below 1e-6 of the state's scale), the terminal rows are 0 elsewhere."""
        plant = self.model.plant
        u = plant.unscale_u(self.model_input(u_s))
        x = self.x_ss if self.x_ss is not None else self.x
        for _ in range(iterations):
            f, fx, _ = plant.f_jac(x, u, self.p, "x")
            dx, info = torch.linalg.solve_ex(fx, -f.unsqueeze(-1))  # no raise on a singular ∂f/∂x
            dx = dx.squeeze(-1)
            good = (info == 0).unsqueeze(-1) & torch.isfinite(dx).all(-1, keepdim=True)
            x = torch.where(good, plant.clip_x(x + torch.where(good, dx, torch.zeros_like(dx))), x)
        f = plant.f(x, u, self.p)
        scale = self.x.abs() + 1e-2
        ok = (f.abs() * self.model.T_s / scale).amax(-1) < 1e-6
        return x, ok

    @property
    def has_bound_rows(self) -> bool:
        return isinstance(self.sqrt_bound, torch.Tensor) or self.sqrt_bound > 0

    @property
    def horizon(self) -> int:
        return self.r.shape[1]

    def model_input(self, u_s: torch.Tensor) -> torch.Tensor:
        """The scaled input the model predicts with: ``u_s`` clamped to [−m, 1 + m] with
        m = ``input_margin`` (m = 0: what the plant will get; None: ``u_s`` as it is)."""
        if self.input_margin is None:
            return u_s
        return torch.clamp(u_s, -self.input_margin, 1.0 + self.input_margin)

    def _inside_margin(self, u_s: torch.Tensor) -> torch.Tensor:
        """∂(model_input)/∂u_s: 1 inside the clamp's range, 0 outside (the bound rows take over)."""
        m = self.input_margin
        return ((u_s >= -m) & (u_s <= 1.0 + m)).to(u_s.dtype)

    def predict(self, u_s: torch.Tensor) -> torch.Tensor:
        """ŷ[n+1..n+K] scaled, ``(B, K, Q)``, for the held scaled control ``u_s (B, R)`` (eq. 45),
        the model fed :meth:`model_input`."""
        plant = self.model.plant
        _, y = self.model.rollout(self.x, plant.unscale_u(self.model_input(u_s)), self.p, self.horizon)
        return plant.scale_y(y)

    def residual(self, u_s: torch.Tensor) -> torch.Tensor:
        """ê ``(B, QK + R [+ R] [+ Q] [+ R])`` in the paper's order (5): output-major errors, then
        √λ Δu, then (when ``sqrt_bound > 0``) √κ times the bound violation of each scaled input, then
        (when ``sqrt_terminal > 0``) √w times the error of the steady state the held input leads to,
        then (with ``u_target``) the target rows √w·(u − u_target)."""
        y_ss = None
        if self.has_terminal_rows:
            x_ss, ok = self.steady(u_s)
            plant = self.model.plant
            y_ss = (plant.scale_y(plant.g(x_ss, plant.unscale_u(u_s))), ok)
        return self._assemble(self.predict(u_s), u_s, y_ss)

    def _assemble(self, y_s: torch.Tensor, u_s: torch.Tensor, y_ss=None) -> torch.Tensor:
        """ê from the scaled prediction ``y_s (B, K, Q)`` at ``u_s`` — eq. (5), (71)."""
        e = self.r - y_s  # (B, K, Q)
        e = e.transpose(1, 2).reshape(e.shape[0], -1)  # q-major: e_1[n+1..n+K], e_2[…]
        parts = [e, self.sqrt_lam * (u_s - self.u_prev)]
        if self.has_bound_rows:
            parts.append(self.sqrt_bound * bound_violation(u_s))
        if y_ss is not None:
            ys, ok = y_ss
            rows = self.sqrt_terminal * (self.r[:, -1] - ys)
            parts.append(torch.where(ok.unsqueeze(-1), rows, torch.zeros_like(rows)))
        if self.u_target is not None:
            parts.append(self.sqrt_target * (u_s - self.u_target))
        return torch.cat(parts, dim=1)

    def residual_and_jacobian(self, u_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ê, J_m = ∂ê/∂u (B, rows, R))`` — eqs. (5), (11), (50)–(55)."""
        if self.derivatives == "autograd":
            jm, e = batched_jacobian(self.residual, u_s)
            return e, jm
        plant = self.model.plant
        B, R = u_s.shape
        u_m = self.model_input(u_s)  # what the model gets
        _, y, dy = self.model.rollout_sensitivity(self.x, plant.unscale_u(u_m), self.p, self.horizon)
        lo, hi = plant.u_bounds(u_s)
        y_scale = plant.as_tensor(plant.y_scale, u_s)
        # ∂ŷ_s/∂u_s = diag(1/y_scale) ∂y/∂u diag(u_max − u_min); the residual is r − ŷ
        jp = dy * ((hi - lo) / y_scale.unsqueeze(-1))  # (B, K, Q, R)
        if self.input_margin is not None:
            jp = jp * self._inside_margin(u_s).view(B, 1, 1, R)
        j_parts = [-jp.transpose(1, 2).reshape(B, -1, R), torch.diag_embed(self.sqrt_lam.expand(B, R))]
        if self.has_bound_rows:
            outside = ((u_s > 1.0) | (u_s < 0.0)).to(u_s.dtype)
            j_parts.append(torch.diag_embed(self.sqrt_bound * outside))
        y_ss = None
        if self.has_terminal_rows:  # ∂y_ss/∂u = ∂g/∂u − H f_x⁻¹ f_u at the steady state (implicit function)
            x_ss, ok = self.steady(u_s)
            u_m = plant.unscale_u(self.model_input(u_s))
            _, fx, fu = plant.f_jac(x_ss, u_m, self.p, "u")
            ys, H, gu = plant.g_jac(x_ss, u_m)
            sens, info = torch.linalg.solve_ex(fx, fu)
            ok = ok & (info == 0) & torch.isfinite(sens).flatten(1).all(-1)
            dys = -H @ torch.where(ok.view(B, 1, 1), sens, torch.zeros_like(sens))
            if gu is not None:
                dys = dys + gu
            dys = dys * ((hi - lo) / y_scale.unsqueeze(-1))
            if self.input_margin is not None:
                dys = dys * self._inside_margin(u_s).view(B, 1, R)
            rows = -self.sqrt_terminal * dys
            j_parts.append(torch.where(ok.view(B, 1, 1), rows, torch.zeros_like(rows)))
            y_ss = (plant.scale_y(ys), ok)
        if self.u_target is not None:
            j_parts.append(torch.diag_embed(self.sqrt_target * torch.ones_like(u_s)))
        return self._assemble(plant.scale_y(y), u_s, y_ss), torch.cat(j_parts, dim=1)


def bound_violation(u_s: torch.Tensor) -> torch.Tensor:
    """Signed violation of the scaled bounds [0, 1]: ``u − 1`` above, ``u`` below, 0 inside."""
    return torch.relu(u_s - 1.0) - torch.relu(-u_s)


def objective(e: torch.Tensor) -> torch.Tensor:
    """F = ‖ê‖² per environment, ``(B,)`` — eq. (2)."""
    return sum_last(e * e)


def correction(e: torch.Tensor, jm: torch.Tensor, reg: float = 1e-8) -> torch.Tensor:
    """The second-order correction ``δu = −(J_mᵀJ_m + η I)⁻¹ J_mᵀ ê`` — eqs. (9)–(13).

    Decision: J_mᵀJ_m is singular when an input has no effect inside the horizon and λ = 0
    (eq. 13 divides by it). With λ > 0 the √λ rows already make it positive definite; the extra
    η = ``reg``·(1 + trace/R) keeps the solve well posed in every case, scaled to the matrix so it
    is negligible when J_mᵀJ_m is well conditioned. Returns ``δu (B, R)`` (scaled).
    """
    m = jm.transpose(1, 2) @ jm  # (B, R, R)
    R = m.shape[-1]
    eye = torch.eye(R, dtype=m.dtype, device=m.device)
    eta = reg * (1.0 + torch.diagonal(m, dim1=1, dim2=2).sum(-1) / R)
    rhs = (jm.transpose(1, 2) @ e.unsqueeze(-1)).squeeze(-1)
    return -solve(m + eta[:, None, None] * eye, rhs)


def stationary_point(
    problem: PredictionProblem,
    u: torch.Tensor,
    iterations: int = 30,
    reg: float = 1e-12,
    bounded: bool = False,
) -> torch.Tensor:
    """``(B, R)`` u after ``iterations`` plain Gauss–Newton steps u ← u + δu(u) (eqs. 10–13) from
    ``u (B, R)``: the stationary point of F where they converge — the K-step optimum u_opt the
    zero-δu analysis compares with (scripts/warmstart_compare.py, scripts/feature_gap.py).
    ``bounded``: each step is the box-constrained one of :func:`bounded_correction` (the loop's δu),
    so where the steps converge the point is a stationary point of F over the scaled input box
    [0, 1] — the target of the pretraining's imitation term (for R > ``MAX_BOX_INPUTS`` the steps are
    only clipped into the box). Full steps, no line search and no convergence test (measured on the
    built-in plants' samples: the last of 30 steps below 1e-8): an analysis tool, not a step of the
    loop (the NMPC baseline's iteration clips and may backtrack)."""
    for _ in range(iterations):
        e, jm = problem.residual_and_jacobian(u)
        u = u + (bounded_correction(e, jm, u, reg) if bounded else correction(e, jm, reg))
    return u


MAX_BOX_INPUTS = 4
""":func:`bounded_correction` enumerates the 3^R faces of the input box; beyond R = 4 it clips."""


def bounded_correction(
    e: torch.Tensor, jm: torch.Tensor, u: torch.Tensor, reg: float = 1e-8, tol: float = 1e-12
) -> torch.Tensor:
    """The correction of eqs. (10)–(13) with the input bounds: the box-constrained Gauss–Newton step

        δu = argmin ‖ê + J_m δ‖² + η‖δ‖²   subject to   0 ≤ u + δ ≤ 1   (scaled inputs)

    A decision (the paper clips u* = clip(u⁺ + δu) after an unconstrained δu): when the unconstrained
    step leaves the box, clipping it component by component is not the constrained optimum — the
    inputs still free should be re-optimised with the saturated ones held at their bounds. Measured
    on a simultaneous Van de Vusse step (C_B up, T down; docs/robustness.md), the clipped step
    drove Q to its cooling bound with F/V computed as if Q could go on, which pushed the reactor
    onto the high-dilution branch and kept it there. The quadratic is strictly convex (η > 0), so
    its minimiser on the box is the unconstrained minimiser of one of the box's 3^R faces (each
    input free, at its lower or at its upper bound) that is feasible; all faces are solved in one
    batched solve — the fixed inputs' rows replaced by δ_i = bound — and the feasible one of least
    value is kept (no host sync). From :data:`~rknn_torch.ops.ONE_BY_ONE_BATCH` environments on,
    the faces are solved one after the other, with the same result bit for bit and a working set
    of one face. ``u (B, R)``: the point the step starts from (u⁻); η as in
    :func:`correction`. For R > :data:`MAX_BOX_INPUTS` the unconstrained step is clipped into the box.
    """
    m = jm.transpose(1, 2) @ jm  # (B, R, R)
    B, R = u.shape
    eye = torch.eye(R, dtype=m.dtype, device=m.device)
    eta = reg * (1.0 + torch.diagonal(m, dim1=1, dim2=2).sum(-1) / R)
    m = m + eta[:, None, None] * eye
    g = (jm.transpose(1, 2) @ e.unsqueeze(-1)).squeeze(-1)  # J_mᵀ ê
    lo, hi = -u, 1.0 - u  # bounds of δ
    if R > MAX_BOX_INPUTS:
        return torch.minimum(torch.maximum(-solve(m, g), lo), hi)
    faces = _box_faces(R, u.device)  # (C, R): 0 free, 1 at the lower bound, 2 at the upper bound
    if one_by_one(B):
        out = _best_face_one_by_one(m, g, lo, hi, faces, eye, tol)
    else:
        out = _best_face_batched(m, g, lo, hi, faces, eye, tol)
    return torch.minimum(torch.maximum(out, lo), hi)  # rounding at the faces


def _face_system(
    m: torch.Tensor, g: torch.Tensor, fixed: torch.Tensor, bound: torch.Tensor, eye: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The system of the faces ``fixed (…, R)`` (1 = input held at ``bound``): free rows M δ = −g,
    fixed rows δ_i = bound_i. ``m (B, R, R)``, ``g (B, R)``, ``bound (…, B, R)``; the leading
    dimension of ``fixed`` and ``bound`` is the faces' (absent for one face)."""
    sys_m = m * (1.0 - fixed).unsqueeze(-2).unsqueeze(-1) + (fixed.unsqueeze(-2).unsqueeze(-1) * eye)
    rhs = -g * (1.0 - fixed).unsqueeze(-2) + fixed.unsqueeze(-2) * bound
    return sys_m, rhs


def _face_value(
    delta: torch.Tensor, m: torch.Tensor, g: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, tol: float
) -> torch.Tensor:
    """½ δᵀMδ + gᵀδ of the steps ``delta (…, B, R)``, +Inf where a step leaves the box or is not finite."""
    inside = ((delta >= lo - tol) & (delta <= hi + tol)).all(-1)
    value = 0.5 * ((delta.unsqueeze(-2) @ m).squeeze(-2) * delta).sum(-1) + (g * delta).sum(-1)
    return torch.where(inside & torch.isfinite(value), value, torch.full_like(value, float("inf")))


def _best_face_batched(m, g, lo, hi, faces, eye, tol) -> torch.Tensor:
    """The feasible face of least value, all 3^R faces in one batched solve: ``δ (B, R)``."""
    B, R = g.shape
    C = faces.shape[0]
    fixed = (faces > 0).to(m.dtype)  # (C, R)
    bound = torch.where(faces.unsqueeze(1) == 1, lo.unsqueeze(0), hi.unsqueeze(0))  # (C, B, R)
    sys_m, rhs = _face_system(m, g, fixed, bound, eye)  # (C, B, R, R), (C, B, R)
    delta = solve(sys_m.reshape(C * B, R, R), rhs.reshape(C * B, R)).reshape(C, B, R)
    best = _face_value(delta, m, g, lo, hi, tol).argmin(0)  # (B,)
    return delta.gather(0, best.view(1, B, 1).expand(1, B, R)).squeeze(0)


def _best_face_one_by_one(m, g, lo, hi, faces, eye, tol) -> torch.Tensor:
    """:func:`_best_face_batched` face by face, keeping a running minimum: ``δ (B, R)``."""
    fixed = (faces > 0).to(m.dtype)  # (C, R)
    best_delta = best_value = None
    for face, fix in zip(faces, fixed, strict=True):
        bound = torch.where(face == 1, lo, hi)  # (B, R)
        sys_m, rhs = _face_system(m, g, fix, bound, eye)
        delta = solve(sys_m, rhs)
        value = _face_value(delta, m, g, lo, hi, tol)
        if best_value is None:
            best_delta, best_value = delta, value
        else:
            better = value < best_value  # strict: the first of equal values stays, as in argmin
            best_delta = torch.where(better.unsqueeze(-1), delta, best_delta)
            best_value = torch.where(better, value, best_value)
    return best_delta


_FACES: dict[tuple[int, str], torch.Tensor] = {}


def _box_faces(R: int, device) -> torch.Tensor:
    """All 3^R assignments (free, lower, upper) of R inputs, cached per (R, device)."""
    key = (R, str(device))
    if key not in _FACES:
        with torch.inference_mode(False):
            _FACES[key] = torch.cartesian_prod(*[torch.arange(3, device=device)] * R).reshape(-1, R)
    return _FACES[key]

"""Batched Runge–Kutta model based extended Kalman filter, RK-EKF (paper section 3.2, eqs. 26–36).

The plant is discretised by its RK model (eq. 25), ``x[n+1] = f̂(x[n], u[n], θ) + w[n]``,
``y[n] = g(x[n], u[n−1]) + v[n]`` with ``w ~ N(0, Q)``, ``v ~ N(0, R)`` (eq. 26), and the
filter runs B independent environments at once, each with its own state, covariance, Q, R and
model parameters. Everything is batch first: ``x (B, n_x)``, ``P (B, n_x, n_x)``,
``y (B, n_y)``, ``u (B, n_u)``, ``p (B, n_p)``.

Prediction (eq. 27), with ``A = ∂f̂/∂x`` at ``(x̃[n−1], u[n−1])`` (eqs. 30–36, by
:func:`rknn_torch.jacobians.state_jacobian`)::

    x̃⁻[n] = f̂(x̃[n−1], u[n−1], θ)
    P⁻[n] = A P[n−1] Aᵀ + Q

Correction (eq. 28), with ``H = ∂g/∂x`` (eq. 30, :func:`~rknn_torch.jacobians.output_jacobian`)::

    ν    = y[n] − g(x̃⁻[n], u[n−1])          innovation
    S    = H P⁻ Hᵀ + R                       innovation covariance
    K    = P⁻ Hᵀ S⁻¹                         gain (Cholesky solve, never an inverse)
    x̃[n] = x̃⁻[n] + K ν
    P[n] = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ  Joseph form, then symmetrised

Decisions where the paper is silent
    * **H is taken at the prior.** Eq. (30) writes ``H`` at ``x̃[n−1]``; the standard EKF,
      and eq. (28) itself (which evaluates ``g`` at ``x̃⁻[n]``), linearise the measurement
      at the prior ``x̃⁻[n]``. We do the latter (for both paper plants ``g`` is linear, so
      ``H`` is the same either way).
    * **Joseph form** instead of eq. (28)'s ``(I − K H) P⁻``: identical in exact arithmetic,
      but it stays symmetric positive semi-definite under rounding and for a sub-optimal K
      (float32, ill-conditioned S). Covariances are symmetrised after every step.
    * **Order relative to the pseudocode.** Step 3 of section 4.3 says to "apply the
      candidate control u⁻[n] once to the RK-EKF to acquire x̃[n]", but eq. (27) predicts
      with ``u[n−1]``, the input actually applied over the last period. We follow eq. (27):
      at sample n the loop calls :meth:`step` ``(y[n], u*[n−1], θ̂)`` — predict with the
      applied (clipped) input of the previous period, then correct with the new measurement —
      or, equivalently, :meth:`update` with ``y[n]`` right after the measurement and
      :meth:`predict` with ``u*[n]`` right after the input is applied. The candidate u⁻[n]
      never enters the filter: it has not acted on the plant.
    * **Initial belief.** ``x0, P0`` are the current belief; the first call may be either
      :meth:`update` (x0 is then the prior for y[0]) or :meth:`predict` (x0 is x̃[0]).
    * **Missing or non-finite measurements.** If any entry of ``y[b]`` is NaN/Inf, environment
      b is predict-only for that sample (posterior = prior), counted in ``skipped_updates``.
      If ``S[b]`` is not positive definite (Cholesky fails), the correction is non-finite or
      the NIS overflows (a finite reading so far off that νᵀS⁻¹ν is Inf or NaN, e.g. 1e304 m:
      no gate could judge it), the update of b is skipped the same way and also counted in
      ``failed_updates``.
      A non-finite prediction (e.g. a NaN input) holds the previous posterior, inflates its
      covariance by Q and is counted in ``failed_predicts``. The state never becomes NaN.
    * **State clipping** (``clip_state=True``, off by default): after the prediction and
      after the correction the mean is projected onto the plant's physical bounds
      (``plant.clip_x``, e.g. levels ≥ 0), so the measurement equation is never evaluated
      outside them (a ``√h`` sensor at h < 0) and a skipped update cannot leave the belief
      there. Only the mean is projected; the covariance is left as computed — a cheap
      heuristic that keeps the model out of regions where it is undefined, not a constrained
      filter. A mean inside the bounds is unchanged, bit for bit.
    * **Re-synchronisation** (``gate``): after ``gate_patience`` gated readings in a row the
      next one is accepted whatever its NIS, with the filter's own covariance. With the small P
      of a converged filter that reading moves the mean by a fraction of a real jump, so the
      readings after it may be gated again and the filter re-synchronises over several
      patience cycles. Widening the prior by ``P0`` for that correction re-synchronises at
      once, but it made the estimate unstable on the paper's three-tank uncertain case, whose
      model mismatch gates readings (its ISE many times the filter's without it), so it is not
      done.

Diagnostics: ``innovation``, ``S``, ``K`` and the normalised innovation squared
``nis = νᵀ S⁻¹ ν`` (B,) of the last update; ``nis[b]`` is NaN where environment b skipped its
update (no measurement, no NIS: use ``torch.nanmean``), ``updated (B,) bool`` says which
environments were corrected. :meth:`nees` gives ``(x − x̃)ᵀ P⁻¹ (x − x̃)`` for a known true
state. For a consistent filter both are χ²-distributed with n_y and n_x degrees of freedom.

The step has no host synchronisation: masks are applied with ``torch.where`` and counters are
tensors. All methods run under ``torch.no_grad()`` (the ``torch.func`` Jacobians ignore it).
"""

from __future__ import annotations

import torch

from .._checks import check_float, check_shape
from ..jacobians import check_method, output_jacobian, state_jacobian
from ..model import RKModel, expand_params
from ..ops import finite_rows, solve_small, sum_last

__all__ = ["RKEKF", "validate_covariance"]


def spd_factor(S: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
    """The Cholesky factor of ``S (B, n, n)`` and where it exists: ``(L, ok (B,))``.

    Eager steps call ``torch.linalg.cholesky_ex``. While ``torch.compile`` traces (the compiled
    step) and n ≤ 2, where :func:`spd_solve` uses its closed form and never reads L, the factor is
    not formed (``L`` is None) and positive definiteness is Sylvester's criterion on finite
    entries — s₁₁ > 0 and det S > 0 — in place of a LAPACK call that cannot be fused.
    """
    n = S.shape[-1]
    if torch.compiler.is_compiling() and n <= 2:
        a = S[:, 0, 0]
        ok = (a > 0) & finite_rows(S)
        if n == 2:
            ok = ok & (a * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0] > 0)
        return None, ok
    L, info = torch.linalg.cholesky_ex(S)
    return L, (info == 0) & finite_rows(L)


def spd_solve(S: torch.Tensor, L: torch.Tensor | None, rhs: torch.Tensor) -> torch.Tensor:
    """``S⁻¹ rhs`` for symmetric positive definite ``S (B, n, n)`` with Cholesky factor ``L``.

    For n ≤ 2 (both paper plants measure two outputs) the closed form — 1/s, or the adjugate
    over the determinant (:func:`rknn_torch.ops.solve_small`; S is exactly symmetric, so it is
    the symmetric formula) — replaces ``torch.cholesky_solve``, whose batched call costs ~10 ms at
    B = 16 384 for 2 × 2 systems on this CPU against well under 1 ms for the formula; the
    accuracy is the same order (relative error ~cond(S)·ε). Larger n uses ``L`` (unused for
    n ≤ 2). The result is meaningful only where S is positive definite (the caller's ``chol_ok``).
    """
    if S.shape[-1] <= 2:
        return solve_small(S, rhs)
    return torch.cholesky_solve(rhs, L)


def validate_covariance(
    name: str,
    M: torch.Tensor,
    n: int,
    batch: int,
    like: torch.Tensor,
    definite: bool,
) -> torch.Tensor:
    """Check a covariance matrix and return it as a symmetrised ``(batch, n, n)`` tensor.

    Args:
        name: argument name for the messages (``"Q"``, ``"R"``, ``"P0"``).
        M: ``(n, n)`` shared by every environment or ``(batch, n, n)`` one per environment;
            anything ``torch.as_tensor`` accepts. Converted to ``like``'s dtype and device.
        definite: ``True`` requires positive definite (R), ``False`` positive semi-definite.
    Raises:
        ValueError: wrong shape, non-finite entries, not symmetric (relative asymmetry above
            ``1000·eps`` of the dtype) or not positive (semi-)definite (smallest eigenvalue
            below ``−1000·eps·‖M‖``, resp. Cholesky failure), naming the environments.
    """
    M = torch.as_tensor(M, dtype=like.dtype, device=like.device)
    wrong_shape = ValueError(
        f"{name}: expected shape ({n}, {n}) or (B={batch}, {n}, {n}), got {tuple(M.shape)}"
    )
    if M.dim() == 2:
        if tuple(M.shape) != (n, n):
            raise wrong_shape
        M = M.unsqueeze(0).expand(batch, n, n)
    elif M.dim() != 3 or tuple(M.shape) != (batch, n, n):
        raise wrong_shape

    def envs(mask: torch.Tensor) -> str:
        idx = torch.nonzero(mask).flatten().tolist()
        more = "" if len(idx) <= 5 else f" … ({len(idx)} in all)"
        return f"environment(s) {idx[:5]}{more}"

    bad = ~torch.isfinite(M).all(dim=(1, 2))
    if bad.any():
        raise ValueError(f"{name}: contains non-finite entries (NaN or Inf) in {envs(bad)}")
    tol = 1000.0 * torch.finfo(M.dtype).eps
    scale = M.abs().amax(dim=(1, 2)).clamp_min(torch.finfo(M.dtype).tiny)
    asym = (M - M.transpose(1, 2)).abs().amax(dim=(1, 2)) / scale
    bad = asym > tol
    if bad.any():
        raise ValueError(
            f"{name}: must be symmetric; relative asymmetry max|M − Mᵀ|/max|M| = "
            f"{asym[bad].max().item():.3g} > {tol:.3g} in {envs(bad)}"
        )
    M = 0.5 * (M + M.transpose(1, 2))
    eig_min = torch.linalg.eigvalsh(M)[:, 0]
    if definite:
        info = torch.linalg.cholesky_ex(M).info
        bad = (info != 0) | (eig_min <= 0)
        what = "positive definite"
    else:
        bad = eig_min < -tol * scale
        what = "positive semi-definite"
    if bad.any():
        raise ValueError(
            f"{name}: must be {what}; smallest eigenvalue {eig_min[bad].min().item():.3g} in {envs(bad)}"
        )
    return M


class RKEKF:
    """Batched RK-EKF (eqs. 27–36) over B environments. See the module docstring for the decisions.

    Args:
        model: the RK model whose step ``f̂`` is the transition (eq. 25).
        Q: process-noise covariance, ``(n_x, n_x)`` shared or ``(B, n_x, n_x)``; symmetric PSD.
        R: measurement-noise covariance, ``(n_y, n_y)`` shared or ``(B, n_y, n_y)``; symmetric PD.
        x0: initial state estimate ``(B, n_x)``; sets B, dtype and device.
        P0: initial covariance, ``(n_x, n_x)`` shared or ``(B, n_x, n_x)``; symmetric PSD.
        clip_state: project the posterior mean onto the plant's physical state bounds.
        gate: innovation gate on the NIS; a measurement with NIS > gate is treated as an outlier
            (predict-only, counted in ``gated_updates``). None = no gate.
        gate_patience: after this many consecutive gated samples the next one is accepted
            whatever its NIS, so a genuine jump (or a sensor back from a fault) re-synchronises
            the filter instead of being rejected for ever.

    Attributes (filterpy names, batch first):
        x, P: current belief ``(B, n_x)``, ``(B, n_x, n_x)`` (the prior after :meth:`predict`,
            the posterior after :meth:`update`).
        x_prior, P_prior: last prediction; x_post, P_post: last correction.
        A: last transition Jacobian ``(B, n_x, n_x)``; H: last measurement Jacobian ``(B, n_y, n_x)``.
        innovation ``(B, n_y)``, S ``(B, n_y, n_y)``, K ``(B, n_x, n_y)`` (zero where skipped),
        nis ``(B,)`` (NaN where skipped), updated ``(B,)`` bool.
        skipped_updates, failed_updates, failed_predicts, gated_updates: ``(B,)`` long counters.
    """

    def __init__(
        self,
        model: RKModel,
        Q: torch.Tensor,
        R: torch.Tensor,
        x0: torch.Tensor,
        P0: torch.Tensor,
        *,
        clip_state: bool = False,
        gate: float | None = None,
        gate_patience: int = 5,
        derivatives: str = "analytic",
    ) -> None:
        check_method(derivatives)
        self.derivatives = derivatives
        self.model = model
        self.plant = model.plant
        n_x, n_y = self.plant.n_x, self.plant.n_y
        check_shape("x0", x0, ("B", n_x))
        check_float("x0", x0)
        if not torch.isfinite(x0).all():
            raise ValueError("x0: contains non-finite entries (NaN or Inf)")
        self.batch = x0.shape[0]
        self.n_x, self.n_y = n_x, n_y
        self.clip_state = bool(clip_state)
        if gate is not None and not gate > 0:
            raise ValueError(f"gate: must be > 0 (a NIS threshold) or None, got {gate}")
        if gate_patience < 1:
            raise ValueError(f"gate_patience: must be ≥ 1, got {gate_patience}")
        self.gate = gate
        self.gate_patience = int(gate_patience)
        self.x = x0.detach().clone()
        self.P = validate_covariance("P0", P0, n_x, self.batch, self.x, definite=False).clone()
        self.Q = Q
        self.R = R
        like = self.x
        B = self.batch
        self.x_prior, self.P_prior = self.x.clone(), self.P.clone()
        self.x_post, self.P_post = self.x.clone(), self.P.clone()
        self.A = torch.eye(n_x, dtype=like.dtype, device=like.device).expand(B, n_x, n_x).clone()
        self.H = torch.zeros(B, n_y, n_x, dtype=like.dtype, device=like.device)
        self.innovation = torch.zeros(B, n_y, dtype=like.dtype, device=like.device)
        self.S = torch.zeros(B, n_y, n_y, dtype=like.dtype, device=like.device)
        self.K = torch.zeros(B, n_x, n_y, dtype=like.dtype, device=like.device)
        self.nis = torch.full((B,), float("nan"), dtype=like.dtype, device=like.device)
        self.updated = torch.zeros(B, dtype=torch.bool, device=like.device)
        self.skipped_updates = torch.zeros(B, dtype=torch.long, device=like.device)
        self.failed_updates = torch.zeros(B, dtype=torch.long, device=like.device)
        self.failed_predicts = torch.zeros(B, dtype=torch.long, device=like.device)
        self.gated_updates = torch.zeros(B, dtype=torch.long, device=like.device)
        self.gated_run = torch.zeros(B, dtype=torch.long, device=like.device)  # consecutive gated
        self._u_last: torch.Tensor | None = None
        self._eye = torch.eye(n_x, dtype=like.dtype, device=like.device)

    # ---- noise covariances (validated on every assignment) -------------------------------------
    @property
    def Q(self) -> torch.Tensor:
        """Process-noise covariance ``(B, n_x, n_x)`` (eq. 26–27)."""
        return self._Q

    @Q.setter
    def Q(self, value: torch.Tensor) -> None:
        self._Q = validate_covariance("Q", value, self.n_x, self.batch, self.x, definite=False)

    @property
    def R(self) -> torch.Tensor:
        """Measurement-noise covariance ``(B, n_y, n_y)`` (eq. 26, 28)."""
        return self._R

    @R.setter
    def R(self, value: torch.Tensor) -> None:
        self._R = validate_covariance("R", value, self.n_y, self.batch, self.x, definite=True)

    # ---- the filter ----------------------------------------------------------------------------
    def _check(self, name: str, t: torch.Tensor, n: int) -> None:
        check_shape(name, t, (self.batch, n))
        if t.dtype != self.x.dtype:
            raise TypeError(f"{name}: expected dtype {self.x.dtype} (same as the filter), got {t.dtype}")

    @torch.no_grad()
    def predict(self, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Prediction, eq. (27): ``x_prior = f̂(x, u, p)``, ``P_prior = A P Aᵀ + Q``.

        Args:
            u: u[n−1] ``(B, n_u)``, the input applied over the last period.
            p: model parameters θ ``(B, n_p)`` or ``(n_p,)``.
        Returns:
            ``x_prior (B, n_x)``.
        """
        self._check("u", u, self.plant.n_u)
        p = expand_params(p, self.batch, self.plant.n_p)
        if p.dtype != self.x.dtype:
            raise TypeError(f"p: expected dtype {self.x.dtype} (same as the filter), got {p.dtype}")
        A, x_new = state_jacobian(self.model, self.x, u, p, self.derivatives)  # eqs. (30)–(36)
        if self.clip_state:  # g is evaluated at the prior: never outside the physical bounds
            x_new = self.plant.clip_x(x_new)
        P_new = A @ self.P @ A.transpose(1, 2) + self.Q
        P_new = 0.5 * (P_new + P_new.transpose(1, 2))
        ok = finite_rows(x_new) & finite_rows(P_new)
        # A failed prediction holds the last estimate with the uncertainty of one more period.
        self.x = torch.where(ok[:, None], x_new, self.x)
        self.P = torch.where(ok[:, None, None], P_new, self.P + self.Q)
        self.A = torch.where(ok[:, None, None], A, self._eye)
        self.failed_predicts += (~ok).long()
        self.x_prior, self.P_prior = self.x, self.P
        self._u_last = u
        return self.x

    @torch.no_grad()
    def update(self, y: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        """Correction, eq. (28), Joseph form; predict-only for environments without a valid y.

        Args:
            y: measurement y[n] ``(B, n_y)``; a row with any NaN/Inf means "no measurement".
            u: the input of the measurement equation ``g(x, u)``, u[n−1] ``(B, n_u)``;
                defaults to the input of the last :meth:`predict`.
        Returns:
            ``x_post (B, n_x)``.
        """
        self._check("y", y, self.n_y)
        if u is None:
            if self._u_last is None:
                raise ValueError("update: no input u given and no predict() call to take it from")
            u = self._u_last
        self._check("u", u, self.plant.n_u)
        x_pr, P_pr = self.x, self.P
        H, y_hat = output_jacobian(self.model, x_pr, u, self.derivatives)  # eq. (30), at the prior
        measured = finite_rows(y)
        innovation = y - y_hat
        nu = torch.where(measured[:, None], innovation, torch.zeros_like(innovation))
        PHt = P_pr @ H.transpose(1, 2)  # (B, n_x, n_y)
        S = H @ PHt + self.R
        S = 0.5 * (S + S.transpose(1, 2))
        L, chol_ok = spd_factor(S)
        # Environments whose S failed get an identity factor, so no NaN enters the arithmetic;
        # their results are discarded below.
        if L is not None:
            eye_y = torch.eye(self.n_y, dtype=S.dtype, device=S.device)
            L = torch.where(chol_ok[:, None, None], L, eye_y)
        # one solve for both S⁻¹ H P (the gain) and S⁻¹ ν (the NIS)
        sol = spd_solve(S, L, torch.cat([PHt.transpose(1, 2), nu.unsqueeze(-1)], dim=2))
        K = sol[:, :, : self.n_x].transpose(1, 2)  # P Hᵀ S⁻¹, (B, n_x, n_y)
        x_new = x_pr + (K @ nu.unsqueeze(-1)).squeeze(-1)
        I_KH = self._eye - K @ H
        P_new = I_KH @ P_pr @ I_KH.transpose(1, 2) + K @ self.R @ K.transpose(1, 2)
        P_new = 0.5 * (P_new + P_new.transpose(1, 2))
        nis = sum_last(nu * sol[:, :, self.n_x])  # νᵀ S⁻¹ ν
        numeric_ok = chol_ok & finite_rows(x_new) & finite_rows(P_new) & torch.isfinite(nis)
        ok = measured & numeric_ok
        if self.gate is not None:
            gated = ok & (nis > self.gate) & (self.gated_run < self.gate_patience)
            ok = ok & ~gated
            self.gated_updates += gated.long()
            self.gated_run = torch.where(gated, self.gated_run + 1, torch.zeros_like(self.gated_run))
        if self.clip_state:
            x_new = self.plant.clip_x(x_new)
        self.x = torch.where(ok[:, None], x_new, x_pr)
        self.P = torch.where(ok[:, None, None], P_new, P_pr)
        self.H, self.S, self.innovation = H, S, innovation
        self.K = torch.where(ok[:, None, None], K, torch.zeros_like(K))
        self.nis = torch.where(ok, nis, torch.full_like(nis, float("nan")))
        self.updated = ok
        self.skipped_updates += (~ok).long()
        self.failed_updates += (measured & ~numeric_ok).long()
        self.x_post, self.P_post = self.x, self.P
        return self.x

    def step(self, y: torch.Tensor, u_prev: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """One sample in the paper's order: predict with u[n−1] (eq. 27), correct with y[n] (eq. 28).

        Args:
            y: y[n] ``(B, n_y)`` (NaN rows = missing); u_prev: u[n−1] ``(B, n_u)``;
            p: model parameters ``(B, n_p)`` or ``(n_p,)``.
        Returns:
            ``x̃[n] = x_post (B, n_x)``.
        """
        self.predict(u_prev, p)
        return self.update(y, u_prev)

    @torch.no_grad()
    def nees(self, x_true: torch.Tensor) -> torch.Tensor:
        """Normalised estimation error squared ``(x − x̃)ᵀ P⁻¹ (x − x̃)`` of the current belief: ``(B,)``.

        NaN where P is not positive definite (e.g. P = 0).
        """
        self._check("x_true", x_true, self.n_x)
        L, info = torch.linalg.cholesky_ex(self.P)
        eye = self._eye
        L = torch.where((info == 0)[:, None, None], L, eye)
        w = torch.linalg.solve_triangular(L, (x_true - self.x).unsqueeze(-1), upper=False).squeeze(-1)
        out = (w * w).sum(dim=1)
        return torch.where(info == 0, out, torch.full_like(out, float("nan")))

"""Batched Runge–Kutta model based online parameter estimator, RK-estimator (paper section 3.3, eqs. 37–44).

From two consecutive state estimates x̃[n], x̃[n+1] (from the RK-EKF) and the input u[n]
applied between them, the model's one-step prediction error (eq. 39)

    e = x̃[n+1] − x̂[n+1],    x̂[n+1] = f̂(x̃[n], u[n], θ[n])

is reduced by the normalised-gradient rule of eq. (37)

    θ[n+1] = θ[n] − J_θᵀ e / (J_θᵀ J_θ),    J_θ = −∂x̂[n+1]/∂θ  (eq. 38)

with the sensitivity ∂x̂[n+1]/∂θ of the RK step (eqs. 40–44, computed by
:func:`rknn_torch.jacobians.param_jacobian`). For a single parameter this is the Gauss–Newton
step that removes the component of e along the sensitivity in one go.

Decisions where the paper is silent (a floor, a gain and clipping)
    * **Parameter normalisation.** θ is estimated in units of its physical range,
      ``θ_s = θ / (hi − lo)`` from ``plant.param_bounds``, so that parameters of very different
      magnitude (k10 ≈ 1e12 next to C_A0 ≈ 5) are comparable in one solve and the floor below
      is dimensionless. For one parameter and no floor this leaves eq. (37) unchanged (the
      rule is invariant to a rescaling of θ). A parameter without bounds uses ``|θ0|`` (or 1).
    * **State weighting** (``state_scale``, optional). The error and the sensitivity are
      divided by a per-state scale d, i.e. the rule minimises ``‖D⁻¹ e‖²`` instead of
      ``‖e‖²``. Default ``None`` = all ones, the paper's unweighted rule in physical units.
      For the Van de Vusse reactor (C ~ 1 mol/l next to T ~ 400 K) this default was measured
      to track C_A0(t) well (tests/test_param_estimator.py): the one-step sensitivities of
      C_A and T to C_A0 are of similar size in physical units, so no reweighting is needed
      there. Pass e.g. the EKF's posterior standard deviations to weight by confidence.
    * **Denominator floor** (``min_curvature``). With the normalised, weighted sensitivity
      J_s (B, n_x, n_θ) and gradient ``g = J_sᵀ r`` (r = D⁻¹ e), the step is
      ``Δθ_s = M⁺ g`` with ``M = J_sᵀ J_s`` whose eigenvalues are floored at ``min_curvature``:
      for n_θ = 1 exactly ``g / max(J_sᵀ J_s, floor)`` — eq. (37) with a floor; for several
      parameters the same floor per eigen-direction of ``M`` (a spectral, not additive,
      regularisation: well-excited directions get the paper's full Gauss–Newton step,
      unexcited ones a step of at most ``|g|/floor``). Zero sensitivity gives ``g = 0`` and
      hence no change, never a NaN. Default 1e-10 (normalised units): five orders of magnitude
      below the curvature at the paper's operating points (≈ 2e-5 for az13 of the three tanks,
      ≈ 10 for C_A0 of the Van de Vusse reactor), so it only acts where the sensitivity has
      collapsed (e.g. h1 ≈ h3 for az13).
    * **Step gain** γ ∈ (0, 1] (``gain``): ``θ ← θ + γ·Δθ``. γ = 1 is the paper; γ < 1 averages
      the estimate over about 1/γ samples, trading tracking lag for less noise.
    * **Clipping** (``clip=True``): the estimated parameters are clipped to
      ``plant.param_bounds`` after every step.
    * **Non-finite data.** If any input of environment b (x̃[n], u[n], x̃[n+1] or its current θ)
      or its computed step is non-finite, b keeps its θ for this sample and ``skipped_updates[b]``
      is incremented.

Shapes: ``p (B, n_p)`` is the full parameter vector every other module takes, ``theta (B, n_θ)``
the estimated subset in the order of ``names``. No host synchronisation in :meth:`update`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .._checks import as_names, check_float, check_shape
from ..jacobians import check_method, param_jacobian
from ..model import RKModel

__all__ = ["RKParameterEstimator"]


class RKParameterEstimator:
    """Per-environment online estimate of a subset of the plant's parameters (eqs. 37–44).

    Args:
        model: the RK model ``f̂`` whose parameters are estimated.
        names: estimable parameter name(s) of ``model.plant`` (any subset of ``plant.estimable``).
        p0: initial full parameter vector ``(B, n_p)``; sets B, dtype and device. The estimated
            entries must lie inside their bounds when ``clip`` is on.
        gain: step gain γ, ``0 < γ ≤ 1``.
        min_curvature: floor on the eigenvalues of ``J_sᵀ J_s`` (normalised units), > 0.
        state_scale: per-state scale d ``(n_x,)`` or ``(B, n_x)``, > 0; ``None`` = ones.
        clip: clip the estimates to ``plant.param_bounds``.

    Attributes:
        p ``(B, n_p)``, theta ``(B, n_θ)``, index (positions of ``names`` in p),
        lower, upper ``(n_θ,)`` bounds, error ``(B, n_x)`` = e of the last update (eq. 39),
        sensitivity ``(B, n_x, n_θ)`` = ∂x̂[n+1]/∂θ (so J_θ = −sensitivity, eq. 38),
        delta ``(B, n_θ)`` the last applied change, skipped_updates ``(B,)`` long.
    """

    def __init__(
        self,
        model: RKModel,
        names: str | Sequence[str],
        p0: torch.Tensor,
        *,
        gain: float = 1.0,
        min_curvature: float = 1e-10,
        state_scale: torch.Tensor | Sequence[float] | None = None,
        clip: bool = True,
        derivatives: str = "analytic",
    ) -> None:
        check_method(derivatives)
        self.derivatives = derivatives
        self.model = model
        plant = self.plant = model.plant
        names = as_names(names)
        if not names:
            raise ValueError("names: give at least one parameter to estimate")
        if len(set(names)) != len(names):
            raise ValueError(f"names: duplicate parameter names in {list(names)}")
        self.index = plant.param_index(names)  # unknown name -> ValueError naming it
        plant.check_estimable(names)  # known but not estimable -> ValueError naming it
        self.names = names
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain: expected 0 < gain ≤ 1, got {gain}")
        if not min_curvature > 0.0:
            raise ValueError(f"min_curvature: expected > 0, got {min_curvature}")
        self.gain = float(gain)
        self.min_curvature = float(min_curvature)
        self.clip = bool(clip)

        check_shape("p0", p0, ("B", plant.n_p))
        check_float("p0", p0)
        if not torch.isfinite(p0).all():
            raise ValueError("p0: contains non-finite entries (NaN or Inf)")
        self.batch = p0.shape[0]
        self.p = p0.detach().clone()
        like = self.p
        self._idx = torch.as_tensor(self.index, dtype=torch.long, device=like.device)

        lo, hi, rng = [], [], []
        for name, i in zip(names, self.index, strict=True):
            if name in plant.param_bounds:
                a, b = plant.param_bounds[name]
                lo.append(float(a))
                hi.append(float(b))
                rng.append(float(b) - float(a))
            else:  # no physical bounds known: no clipping, scale by the initial magnitude
                lo.append(-float("inf"))
                hi.append(float("inf"))
                mag = float(p0[:, i].abs().max())
                rng.append(mag if mag > 0 else 1.0)
        self.lower = torch.tensor(lo, dtype=like.dtype, device=like.device)
        self.upper = torch.tensor(hi, dtype=like.dtype, device=like.device)
        self.range = torch.tensor(rng, dtype=like.dtype, device=like.device)
        if self.clip:
            th = self.theta
            out = (th < self.lower) | (th > self.upper)
            if out.any():
                j = int(torch.nonzero(out.any(dim=0))[0])
                raise ValueError(
                    f"p0: initial {names[j]!r} outside its bounds [{lo[j]}, {hi[j]}] in "
                    f"environment(s) {torch.nonzero(out[:, j]).flatten().tolist()[:5]}"
                )

        n_x = plant.n_x
        if state_scale is None:
            d = torch.ones(n_x, dtype=like.dtype, device=like.device)
        else:
            d = torch.as_tensor(state_scale, dtype=like.dtype, device=like.device)
            if d.dim() == 1:
                check_shape("state_scale", d, (n_x,))
            else:
                check_shape("state_scale", d, (self.batch, n_x))
            if not (torch.isfinite(d).all() and (d > 0).all()):
                raise ValueError("state_scale: every entry must be finite and > 0")
        self.state_scale = d.expand(self.batch, n_x)

        n_th = len(names)
        self.error = torch.zeros(self.batch, n_x, dtype=like.dtype, device=like.device)
        self.sensitivity = torch.zeros(self.batch, n_x, n_th, dtype=like.dtype, device=like.device)
        self.delta = torch.zeros(self.batch, n_th, dtype=like.dtype, device=like.device)
        self.skipped_updates = torch.zeros(self.batch, dtype=torch.long, device=like.device)

    @property
    def theta(self) -> torch.Tensor:
        """The estimated parameters ``(B, n_θ)``, in the order of ``names``."""
        return self.p.index_select(1, self._idx)

    @property
    def J_theta(self) -> torch.Tensor:
        """Eq. (38) of the last update: ``J_θ = −∂x̂[n+1]/∂θ``, ``(B, n_x, n_θ)``."""
        return -self.sensitivity

    @torch.no_grad()
    def update(self, x_prev: torch.Tensor, u_prev: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """One step of eq. (37) for every environment.

        Args:
            x_prev: x̃[n] ``(B, n_x)``; u_prev: u[n] ``(B, n_u)``, applied between the two;
            x_next: x̃[n+1] ``(B, n_x)``.
        Returns:
            the updated full parameter vector ``p (B, n_p)``.
        """
        plant = self.plant
        B, n_x = self.batch, plant.n_x
        for name, t, n in (("x_prev", x_prev, n_x), ("u_prev", u_prev, plant.n_u), ("x_next", x_next, n_x)):
            check_shape(name, t, (B, n))
            if t.dtype != self.p.dtype:
                raise TypeError(f"{name}: expected dtype {self.p.dtype} (same as p), got {t.dtype}")
        ok = (
            torch.isfinite(x_prev).all(dim=1)
            & torch.isfinite(u_prev).all(dim=1)
            & torch.isfinite(x_next).all(dim=1)
            & torch.isfinite(self.p).all(dim=1)
        )
        # Non-finite rows are replaced by harmless values so nothing NaN enters the Jacobian;
        # their result is discarded below.
        okc = ok[:, None]
        x_prev = torch.where(okc, x_prev, torch.zeros_like(x_prev))
        x_next = torch.where(okc, x_next, torch.zeros_like(x_next))
        u_prev = torch.where(okc, u_prev, torch.zeros_like(u_prev))

        sens, x_hat = param_jacobian(
            self.model, x_prev, u_prev, self.p, self.index, self.derivatives
        )  # eqs. (40)–(44)
        e = x_next - x_hat  # eq. (39)
        d = self.state_scale
        r = e / d
        Js = sens * self.range / d[:, :, None]  # (B, n_x, n_θ), normalised and weighted
        g = (Js.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1)  # = −J_θᵀ e (scaled), (B, n_θ)
        M = Js.transpose(1, 2) @ Js  # J_θᵀ J_θ (scaled), (B, n_θ, n_θ)
        if len(self.index) == 1:
            step_s = g / M[:, :, 0].clamp_min(self.min_curvature)
        else:
            lam, V = torch.linalg.eigh(M)
            lam = lam.clamp_min(self.min_curvature)
            step_s = (V @ ((V.transpose(1, 2) @ g.unsqueeze(-1)).squeeze(-1) / lam).unsqueeze(-1)).squeeze(-1)
        theta = self.theta
        new = theta + self.gain * self.range * step_s  # θ − J_θᵀe / (J_θᵀJ_θ), eq. (37)
        if self.clip:
            new = torch.maximum(torch.minimum(new, self.upper), self.lower)
        ok = ok & torch.isfinite(new).all(dim=1)
        new = torch.where(ok[:, None], new, theta)
        self.delta = new - theta
        self.error = torch.where(okc & ok[:, None], e, torch.zeros_like(e))
        self.sensitivity = sens
        self.skipped_updates += (~ok).long()
        self.p = self.p.index_copy(1, self._idx, new)
        return self.p

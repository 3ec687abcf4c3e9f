"""The observer of a model-based controller: the RK-EKF and the RK parameter estimator together.

One sampling step n (pseudocode steps 3 and 10 of the paper's section 4.3):

    3   EKF        predict with u*[n−1] (n > 0), correct with y[n]              → x̃[n]   (27–36)
    10  estimator  θ̂ from (x̃[n−1], u*[n−1], x̃[n]) (n > 0)                     → θ̂[n]   (37–44)

The paper runs step 10 after applying u[n]; running it at the start of step n+1 uses the same
data and makes θ̂[n+1] available to that step's prediction. The RK-NN controller and the
RK-model NMPC share this class, so both see exactly the same estimates.

Defaults where the configuration leaves a value open (``None``), relative to the operating
point ``x_ref`` (the documented steady state unless the caller sets another): process noise
σ_q = 1e-4·(|x_ref| + 0.01) per state and period, initial σ = 1e-2·(|x_ref| + 0.01), measurement
σ_r = the expected sensor noise floored at ``r_floor``·y_scale (an isotropic relative Q: a larger
Q on the unmeasured tank level alone made the az13 estimate fail). Prior and posterior means are
kept inside the plant's physical state bounds (``clip_state``); an innovation gate rejects outliers.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch

from ..clock import clock
from ..config import EKFConfig, EstimatorConfig
from ..model import RKModel
from .ekf import RKEKF
from .param_estimator import RKParameterEstimator

_EKF_STATE = (
    "x",
    "P",
    "x_prior",
    "P_prior",
    "x_post",
    "P_post",
    "skipped_updates",
    "failed_updates",
    "failed_predicts",
    "gated_updates",
    "gated_run",
    "_u_last",
)
_EKF_FINITE = _EKF_STATE[:6]  # the belief: the filter never lets it become non-finite
_ESTIMATOR_STATE = ("p", "skipped_updates")


def measurement_std(
    r_std: Sequence[float] | None,
    r_floor: float,
    noise_std: Sequence[float] | None,
    y_scale: Sequence[float],
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """The EKF's measurement σ_r ``(Q,)`` (physical; R = diag(σ_r²)): ``ekf.r_std`` where given,
    else the expected sensor noise ``noise_std`` (none: 0) floored at ``r_floor``·y_scale."""
    if r_std is not None:
        return torch.tensor(r_std, dtype=dtype)
    noise = torch.tensor(list(noise_std or ()) or [0.0] * len(y_scale), dtype=dtype)
    return torch.maximum(noise, r_floor * torch.tensor(y_scale, dtype=dtype))


class Observer:
    """RK-EKF + RK parameter estimator over B environments (see the module docstring).

    Args:
        model: the RK model both run on.
        ekf, estimator: their settings.
        x_ref: the operating point the relative covariances scale with, ``(n_x,)`` or ``(B, n_x)``
            (row 0 is used).
        batch, dtype, device: B and the numerics.
        noise_std: the expected measurement noise σ per output (physical), if known; used where
            ``ekf.r_std`` is None.
        estimate: the parameters to estimate where ``estimator.params`` is None (empty: none).
    """

    def __init__(
        self,
        model: RKModel,
        ekf: EKFConfig,
        estimator: EstimatorConfig,
        x_ref: torch.Tensor,
        *,
        batch: int,
        dtype: torch.dtype,
        device: torch.device,
        derivatives: str = "analytic",
        noise_std: Sequence[float] | None = None,
        estimate: Sequence[str] = (),
    ) -> None:
        self.model, self.plant = model, model.plant
        self.ekf_cfg, self.est_cfg = ekf, estimator
        self.batch, self.dtype, self.device = batch, dtype, device
        self.derivatives = derivatives
        pl, dt = self.plant, dtype
        base = getattr(pl, "base", pl)  # the plant itself, or the plant inside a disturbance model
        xs = x_ref.reshape(-1, base.n_x)[0].to(dt).abs().cpu() + 1e-2
        self.q_std = torch.tensor(ekf.q_std, dtype=dt) if ekf.q_std is not None else 1e-4 * xs
        self.p0_std = torch.tensor(ekf.p0_std, dtype=dt) if ekf.p0_std is not None else 1e-2 * xs
        if base is not pl:  # the output disturbances: a random walk of disturbance_std·y_scale per period
            ys = torch.tensor(base.y_scale, dtype=dt)
            self.q_std = torch.cat([self.q_std, ekf.disturbance_std * ys])
            self.p0_std = torch.cat([self.p0_std, 10.0 * ekf.disturbance_std * ys])
        self.r_std = measurement_std(ekf.r_std, ekf.r_floor, noise_std, pl.y_scale, dt)
        self.x0_error = (
            torch.tensor(ekf.x0_error, dtype=dt, device=device) if ekf.x0_error is not None else 0.0
        )
        if base is not pl and ekf.x0_error is not None:  # no initial error on the disturbances
            self.x0_error = torch.cat([self.x0_error, torch.zeros(base.n_y, dtype=dt, device=device)])
        names = estimator.params if estimator.params is not None else list(estimate)
        self.estimated: tuple[str, ...] = tuple(names)
        self.ekf: RKEKF
        self.estimator: RKParameterEstimator | None = None
        # θ̂[0] at every reset, ``(B, n_p)``; None: the plant's nominal parameters
        self.p_prior: torch.Tensor | None = None

    def reset(self, x0: torch.Tensor) -> None:
        """A fresh filter with the belief x̂[0] = ``x0 (B, n_x)`` (+ ``ekf.x0_error``) and θ̂ =
        :attr:`p_prior` (None: the nominal parameters)."""
        ec, dev = self.ekf_cfg, self.device
        self.ekf = RKEKF(
            self.model,
            Q=torch.diag(self.q_std**2).to(dev),
            R=torch.diag(self.r_std**2).to(dev),
            x0=x0 + self.x0_error,
            P0=torch.diag(self.p0_std**2).to(dev),
            clip_state=True,
            gate=ec.gate,
            gate_patience=ec.gate_patience,
            derivatives=self.derivatives,
        )
        if self.p_prior is None:
            self.p_hat = self.plant.nominal_params(self.batch, self.dtype, dev)
        else:
            n_p = len(self.plant.param_names)
            if tuple(self.p_prior.shape) != (self.batch, n_p):
                raise ValueError(
                    f"Observer.p_prior: expected shape ({self.batch}, {n_p}), got {tuple(self.p_prior.shape)}"
                )
            self.p_hat = self.p_prior.to(dtype=self.dtype, device=dev).clone()
        self.estimator = None
        if self.estimated:
            self.estimator = RKParameterEstimator(
                self.model,
                self.estimated,
                self.p_hat,
                gain=self.est_cfg.gain,
                min_curvature=self.est_cfg.min_curvature,
                derivatives=self.derivatives,
            )
            self.p_hat = self.estimator.p  # one tensor, as after every estimator step (a compiled
            # step's graph assumes the same aliasing at every step)
        self.x_hat_prev = self.ekf.x.clone()

    def observe(
        self, y: torch.Tensor, u_prev: torch.Tensor, first: bool
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Steps 3 and 10: ``x̃[n] (B, n_x)`` from ``y[n] (B, n_y)`` and the input ``u*[n−1]
        (B, n_u)`` applied over the last period (physical); ``first``: n = 0 (no prediction, no
        estimator step). θ̂[n] is in :attr:`p_hat`, whether y[n] was used in
        :attr:`measurement_used`. Returns the times (ms) of both."""
        t0 = clock()
        if not first:
            self.ekf.predict(u_prev, self.p_hat)
        x_hat = self.ekf.update(y, u_prev)
        t1 = clock()
        if self.estimator is not None and not first:
            self.p_hat = self.estimator.update(self.x_hat_prev, u_prev, x_hat)
        self.x_hat_prev = x_hat.clone()
        return x_hat, {"ekf": (t1 - t0) * 1e3, "estimator": (clock() - t1) * 1e3}

    @property
    def measurement_used(self) -> torch.Tensor:
        """``(B,)`` bool: the EKF corrected with the last reading (False: missing, non-finite, gated)."""
        return self.ekf.updated

    @property
    def estimated_index(self) -> list[int]:
        return self.plant.param_index(list(self.estimated)) if self.estimated else []

    def counters(self) -> dict[str, torch.Tensor]:
        out = {
            "ekf_skipped_updates": self.ekf.skipped_updates.clone(),
            "ekf_gated_updates": self.ekf.gated_updates.clone(),
            "ekf_failed_predicts": self.ekf.failed_predicts.clone(),
        }
        if self.estimator is not None:
            out["estimator_skipped"] = self.estimator.skipped_updates.clone()
        return out

    def state_dict(self) -> dict:
        out = {
            "ekf": {a: getattr(self.ekf, a) for a in _EKF_STATE},
            "p_hat": self.p_hat,
            "x_hat_prev": self.x_hat_prev,
        }
        if self.estimator is not None:
            out["estimator"] = {a: getattr(self.estimator, a) for a in _ESTIMATOR_STATE}
        return _cloned(out)

    def load_state_dict(self, state: dict) -> None:
        load_attrs(self.ekf, state["ekf"], _EKF_STATE, "observer.ekf", finite=_EKF_FINITE)
        if self.estimator is not None:
            if "estimator" not in state:
                raise ValueError("controller state: no 'observer.estimator' section")
            load_attrs(
                self.estimator, state["estimator"], _ESTIMATOR_STATE, "observer.estimator", finite=("p",)
            )
        load_attrs(self, state, ("p_hat", "x_hat_prev"), "observer", finite=("p_hat", "x_hat_prev"))
        if self.estimator is not None:  # the estimator's θ̂ is p_hat (see reset); a saved state
            self.p_hat = self.estimator.p  # holds the two equal, the estimator's is the one kept


def _cloned(d):
    if isinstance(d, dict):
        return {k: _cloned(v) for k, v in d.items()}
    return d.clone() if isinstance(d, torch.Tensor) else d


def load_attrs(
    obj: object,
    state: dict,
    names: Sequence[str],
    where: str,
    finite: Sequence[str] = (),
    optional: Mapping[str, Callable[[], object]] | None = None,
    like: Mapping[str, torch.Tensor] | None = None,
) -> None:
    """Set ``obj.<name> = state[name]`` for each name; ``ValueError`` naming a missing entry, a
    shape or dtype that differs from the current one (a checkpoint of another batch, plant or
    dtype), or a non-finite entry in one of ``finite`` (what the step never lets become
    non-finite, so such a state was not saved by a controller). ``None`` is
    accepted for a tensor attribute: it is what a controller that has not stepped yet saves (the
    EKF's last input), so that state must load back. Every entry is checked before any is set,
    so a refused state leaves ``obj`` as it was.

    ``optional`` maps the names a state saved by an earlier version lacks (kept since) to the
    factory of their value then; an entry absent or ``None`` gets it. ``like`` gives the tensor
    whose shape, dtype and device an entry must have where the attribute itself may be ``None``
    (a warm start not made yet)."""
    optional, like = optional or {}, like or {}
    new_values = {}
    for a in names:
        if a in optional and state.get(a) is None:
            new_values[a] = optional[a]()
            continue
        if a not in state:
            raise ValueError(f"controller state: no {where}.{a}")
        cur, new = like.get(a, getattr(obj, a)), state[a]
        if isinstance(cur, torch.Tensor) and new is not None:
            if not isinstance(new, torch.Tensor) or new.shape != cur.shape:
                got = tuple(new.shape) if isinstance(new, torch.Tensor) else type(new).__name__
                raise ValueError(
                    f"controller state: {where}.{a} expected shape {tuple(cur.shape)}, got {got}"
                )
            if new.dtype != cur.dtype:  # a state of a controller of another dtype
                raise ValueError(f"controller state: {where}.{a} expected dtype {cur.dtype}, got {new.dtype}")
            if a in finite and new.is_floating_point() and not bool(torch.isfinite(new).all()):
                raise ValueError(f"controller state: {where}.{a} holds non-finite entries (NaN or Inf)")
            new = new.to(cur.device)
        new_values[a] = new.clone() if isinstance(new, torch.Tensor) else new
    for a, v in new_values.items():
        setattr(obj, a, v)

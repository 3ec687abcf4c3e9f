"""The shared harness of the baseline controllers: :class:`ClosedLoop` with another control law.

A baseline keeps everything of the RK-NN closed loop that is not the controller — the
counter-based measurement noise, the RK-EKF, the RK parameter estimator, the simulated true
plant, the :class:`~rknn_torch.loop.Trajectory` it records and the Table 3 timing — and replaces
pseudocode steps 2 and 5–9 (features, u⁻, prediction, LM, u⁺, u*) by :meth:`BaselineLoop.control`.

Why a copy of the step. ``ClosedLoop.step`` is one function: measurement, EKF, estimator,
control and plant in sequence, with no hook between the estimator and the plant. Rather than
edit ``loop.py`` (owned elsewhere), :meth:`BaselineLoop.step` repeats its ~40 lines of
measurement/EKF/estimator/apply/record code verbatim in structure (marked below) and calls
:meth:`control` where the RK-NN law sits. A two-line refactor of ``ClosedLoop.step`` (a
``control()`` method holding steps 2 and 5–9) would let this class override only that; see the
report of issue 9.

What a baseline records, so that :func:`rknn_torch.metrics.compute_metrics` stays comparable:
``y, y_meas, r, u, x, x_hat, theta_hat, theta_true`` exactly as the RK-NN loop; ``u_nn`` the
controller's own output before the last clip (documented per baseline), ``du`` the baseline's
correction (physical units, documented per baseline), ``F`` the objective (eq. 2) where the
baseline has one, else NaN; ``mu`` NaN; ``theta`` an empty ``(B, 0)`` (no weights). The δu duty
share is meaningless for a baseline: :func:`baseline_metrics` sets it to NaN.

Timing (``times_ms``): the same keys as the RK-NN loop (:data:`rknn_torch.loop.OPERATIONS` +
``plant``); a baseline puts its control computation under ``prediction`` (NMPC, do-mpc) or
``control_law`` (PID) and 0 under the keys it has no counterpart for, so ``loop_ms.total`` is
the controller's whole time per step, comparable with the RK-NN loop's.

Not supported for baselines: ``ClosedLoop.state_dict``/resume (a baseline's own state — the PID's
error history, do-mpc's warm start — is not in it) and ``per_env`` hyperparameter grids.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from ..config import LoopConfig
from ..loop import ClosedLoop
from ..plants import Plant
from ..scenarios.cases import Case


@dataclass
class ControlOutput:
    """What :meth:`BaselineLoop.control` returns for one step (scaled coordinates, u ∈ [0, 1]).

    Attributes:
        u: u*[n] ``(B, R)`` to apply (the loop clamps it to [0, 1] again and replaces a non-finite
            row by u*[n−1]).
        u_nn: what the trajectory records as ``u_nn`` ``(B, R)``.
        du: what it records as ``du`` ``(B, R)``.
        F: the objective ``(B,)`` (NaN when the baseline has none).
        times: ms per operation of :data:`rknn_torch.loop.OPERATIONS` spent inside ``control``.
    """

    u: torch.Tensor
    u_nn: torch.Tensor
    du: torch.Tensor
    F: torch.Tensor
    times: dict[str, float] = field(default_factory=dict)


@dataclass
class StepData:
    """The data of step n a baseline may use (physical units unless noted).

    Attributes:
        n: the step; t: n·T_s; x_true: the true state x[n] ``(B, n_x)`` (only a perfect-model
        reference may use it); y_meas: y[n] ``(B, Q)``; x_hat: x̃[n] ``(B, n_x)`` (the true state
        for baselines that run no EKF); r_s: r[n..n+K] scaled ``(B, K+1, Q)`` (held at r[n] unless
        ``controller.preview``); r_grid: the whole physical reference grid ``(B, T, Q)``.
    """

    n: int
    t: float
    x_true: torch.Tensor
    y_meas: torch.Tensor
    x_hat: torch.Tensor
    r_s: torch.Tensor
    r_grid: torch.Tensor


class BaselineLoop(ClosedLoop):
    """:class:`ClosedLoop` whose control law is :meth:`control` (abstract).

    Args: those of :class:`ClosedLoop` (no ``theta0``/``per_env``: a baseline has no network).
    Class attribute ``uses_ekf``: run the RK-EKF (and the estimator, if the case estimates
    parameters); when False the baseline gets the true state as ``x_hat`` and the EKF/estimator
    cost nothing (the perfect-information reference).
    """

    uses_ekf: bool = True
    name: str = "baseline"

    def __init__(
        self,
        plant: str | Plant,
        case: Case,
        reference,
        cfg: LoopConfig,
        env_ids: torch.Tensor | None = None,
    ) -> None:
        super().__init__(plant, case, reference, cfg, env_ids=env_ids)
        B = self.batch
        self.theta = torch.zeros(B, 0, dtype=self.dtype, device=self.device)
        self._span = torch.tensor(self.plant.u_max, dtype=self.dtype, device=self.device) - torch.tensor(
            self.plant.u_min, dtype=self.dtype, device=self.device
        )

    # the control law --------------------------------------------------------------------------
    def control(self, d: StepData) -> ControlOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    # one sampling step ------------------------------------------------------------------------
    def step(self, r_grid: torch.Tensor, times: dict[str, float]) -> dict[str, torch.Tensor]:
        """One sampling step: measure, EKF, estimator, :meth:`control`, apply, record.

        The measurement/EKF/estimator/apply/record code mirrors ``ClosedLoop.step`` (loop.py);
        keep the two in step when that one changes.
        """
        pl, cc = self.plant, self.cfg.controller
        K = cc.horizon
        n = self.n
        clock = time.perf_counter

        # --- as ClosedLoop.step: measurement and reference ------------------------------------
        t0 = clock()
        x_true_now = self.x
        y_true, y_meas = self.measure()
        u_prev_phys = pl.unscale_u(self.u_prev)
        r_s = pl.scale_y(r_grid[:, n : n + K + 1])
        if not cc.preview:
            r_s = r_s[:, :1].expand(-1, K + 1, -1)
        t1 = clock()
        # --- as ClosedLoop.step: 3 EKF, 10 estimator -------------------------------------------
        if self.uses_ekf:
            if n > 0:
                self.ekf.predict(u_prev_phys, self.p_hat)
            x_hat = self.ekf.update(y_meas, u_prev_phys)
        else:
            x_hat = x_true_now.clone()
        if hasattr(self, "meas_faults"):
            self.meas_faults += (~torch.isfinite(y_meas).all(-1)).long()
        t2 = clock()
        if self.uses_ekf and self.estimator is not None and n > 0:
            self.p_hat = self.estimator.update(self.x_hat_prev, u_prev_phys, x_hat)
        t3 = clock()
        # --- the baseline's control law (replaces steps 2 and 5–9) ----------------------------
        t_now = n * pl.T_s
        out = self.control(StepData(n, t_now, x_true_now, y_meas, x_hat, r_s, r_grid))
        t4 = clock()
        # --- as ClosedLoop.step: 9 apply (a non-finite u* holds u*[n−1], counted) -------------
        u_star = torch.clamp(out.u, 0.0, 1.0)
        ok = torch.isfinite(u_star).all(-1)
        self.nonfinite += (~ok).long()
        u_star = torch.where(ok.unsqueeze(-1), u_star, self.u_prev)
        faults = getattr(self, "faults", None)
        if faults:  # actuator faults: what the plant really gets (and what u*[n−1] records)
            lo, hi = pl.u_bounds(u_star)
            u_star = pl.scale_u(faults.actuator(pl.unscale_u(u_star), n, self.env_ids, lo, hi))
        t5 = clock()
        self.x = self.sim.step(self.x, pl.unscale_u(u_star), t_now)
        t6 = clock()

        inner = {k: float(out.times.get(k, 0.0)) for k in ("prediction", "lm", "control_law")}
        times["ekf"] = (t2 - t1) * 1e3
        times["estimator"] = (t3 - t2) * 1e3
        times.update(inner)
        times["misc"] = ((t1 - t0) + (t5 - t4)) * 1e3 + max(0.0, (t4 - t3) * 1e3 - sum(inner.values()))
        times["plant"] = (t6 - t5) * 1e3

        B = self.batch
        nan = torch.full((B,), math.nan, dtype=self.dtype, device=self.device)
        rec = {
            "y": y_true,
            "y_meas": y_meas,
            "r": r_grid[:, n],
            "u": pl.unscale_u(u_star),
            "u_nn": pl.unscale_u(out.u_nn),
            "du": out.du * self._span,
            "theta_hat": self.p_hat[:, self._est_idx],
            "theta_true": self.sim.params_at(t_now)[:, self._est_idx],
            "F": out.F if out.F is not None else nan,
            "mu": nan,
            "theta": self.theta,
            "x": x_true_now,
            "x_hat": x_hat,
        }
        self.x_hat_prev = x_hat.clone()
        self.u_prev = u_star
        self.u_net = u_star
        self.n += 1
        return rec


def baseline_metrics(metrics: dict) -> dict:
    """Set the δu duty share of a baseline's metrics to NaN (it has no network to share with)."""
    for entry in metrics.get("inputs", {}).values():
        entry["du_share_late"] = {"mean": math.nan, "worst": math.nan}
    return metrics

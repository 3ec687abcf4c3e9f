"""The shared harness of the baseline controllers: :class:`ClosedLoop` with another control law.

A baseline keeps everything of the RK-NN closed loop that is not the controller — the
counter-based measurement noise, the RK-EKF, the RK parameter estimator, the simulated true
plant, the non-finite guard, the actuator faults, the :class:`~rknn_torch.loop.Trajectory` it
records and the Table 3 timing — by overriding only :meth:`ClosedLoop.control
<rknn_torch.loop.ClosedLoop.control>` (pseudocode steps 2 and 5–8). ``observe`` and ``apply`` are
the RK-NN loop's own.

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

import torch

from ..config import LoopConfig
from ..loop import ClosedLoop, ControlOutput, StepData
from ..plants import Plant
from ..scenarios.cases import Case


class BaselineLoop(ClosedLoop):
    """:class:`ClosedLoop` whose control law is :meth:`control` (abstract).

    Args: those of :class:`ClosedLoop` (no ``theta0``/``per_env``: a baseline has no network).
    Class attribute ``uses_ekf`` (of :class:`ClosedLoop`): run the RK-EKF (and the estimator, if
    the case estimates parameters); when False the baseline gets the true state as ``x_hat`` and
    the EKF/estimator cost nothing (the perfect-information reference).
    """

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
        self.theta = torch.zeros(self.batch, 0, dtype=self.dtype, device=self.device)

    # the control law --------------------------------------------------------------------------
    def control(self, d: StepData) -> ControlOutput:  # pragma: no cover - abstract
        raise NotImplementedError


def baseline_metrics(metrics: dict) -> dict:
    """Set the δu duty share of a baseline's metrics to NaN (it has no network to share with)."""
    for entry in metrics.get("inputs", {}).values():
        entry["du_share_late"] = {"mean": math.nan, "worst": math.nan}
    return metrics

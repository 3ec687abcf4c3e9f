"""What a controller is, for the simulation harness and for a user's own loop.

A controller maps a measurement and a reference to the input of the next sampling period, in the
spirit of do-mpc's ``make_step`` and Gymnasium's ``step``::

    controller.reset()                        # initial belief (x̂[0], u[−1]) and weights
    for n in range(steps):
        u = controller.step(y, r)             # y[n] (B, n_y), r over the horizon → u[n] (B, n_u)
        ...apply u for one period T_s...

Every signal at this boundary is in physical units and batch first. Anything a controller knows
about the step beyond u — its state estimate, the network's own output, the correction δu, the
objective, timings — is in ``controller.info`` (a :class:`StepInfo`), which the harness records.

The RK-NN controller (:class:`~rknn_torch.control.RKNNController`) and every baseline
(:mod:`rknn_torch.baselines`) implement :class:`Controller`; the harness
(:class:`~rknn_torch.sim.Simulation`) drives any object that does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch

from ..plants.base import Plant

OPERATIONS = ("ekf", "estimator", "prediction", "lm", "control_law", "misc")
"""Table 3's operations (the paper's timing table), in ms per step: EKF state estimation,
parameter estimator, K-step prediction (ŷ, ê, J_m, δu), LM training, control law (u⁻ and u⁺),
miscellaneous. A controller reports those it has in :attr:`StepInfo.times` (0 for the others)."""

Reference = torch.Tensor | Sequence | Callable[[torch.Tensor], torch.Tensor]
"""A reference as :meth:`Controller.step` takes it (physical units), a tensor or anything
``torch.as_tensor`` reads (a list such as ``[0.25, 0.2]``, nested lists, an array):

- ``(Q,)`` or ``(B, Q)``: a set-point held over the horizon (every environment / per environment);
- ``(B, H, Q)`` (or ``(1, H, Q)`` for all): r[n], r[n+1], …, r[n+H−1]; a controller that looks
  further ahead holds the last value;
- a callable ``t (H,) -> (H, Q)`` or ``(B, H, Q)``, evaluated at the controller's own times
  t = (n, n+1, …)·T_s.
"""


@dataclass
class StepInfo:
    """What a controller knows about its last step, beyond the input (physical units).

    Attributes:
        u: the input returned ``(B, R)``, after the controller's own guard and clip.
        u_nn: the controller's own output before the correction and the clip ``(B, R)`` (RK-NN:
            the network's u⁺; a baseline documents its meaning).
        du: the correction ``(B, R)`` (RK-NN: δu).
        x_hat: the state estimate x̃[n] ``(B, n_x)``, or None (no observer).
        p_hat: the parameter estimate θ̂[n] ``(B, n_p)``, or None.
        F: the objective (eq. 2) ``(B,)``, or None.
        mu: the LM damping ``(B,)``, or None.
        theta: the weights after the step ``(B, Z)``, or None (no weights).
        times: ms per :data:`OPERATIONS` entry spent in the step.
    """

    u: torch.Tensor
    u_nn: torch.Tensor
    du: torch.Tensor
    x_hat: torch.Tensor | None = None
    p_hat: torch.Tensor | None = None
    F: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    theta: torch.Tensor | None = None
    times: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """The interface the harness drives (see the module docstring).

    Attributes:
        plant: the plant model the controller was built for (units, bounds, T_s).
        batch: B, the number of environments.
        estimated: names of the parameters it estimates (recorded as ``theta_hat``).
        needs_state: True for a perfect-information reference that reads the true state
            (the harness then passes ``state=x[n]`` to :meth:`step`).
        info: the :class:`StepInfo` of the last step.
    """

    plant: Plant
    batch: int
    estimated: tuple[str, ...]
    needs_state: bool
    info: StepInfo | None

    def reset(self, x0: torch.Tensor | None = None, u0: torch.Tensor | None = None) -> None:
        """Start over from the belief x̂[0] = ``x0 (B, n_x)`` and the previous input
        u[−1] = ``u0 (B, n_u)`` (physical; default: the controller's operating point)."""

    def step(
        self,
        y: torch.Tensor,
        r: Reference,
        *,
        u_applied: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``u[n] (B, n_u)`` from the reading ``y[n] (B, n_y)`` (NaN = missing) and the reference.

        ``u_applied``: what the actuators really applied over the last period, if it differs from
        what the controller returned (an actuator fault or a readback); ``state``: the true x[n]
        for ``needs_state`` controllers only.
        """

    def counters(self) -> dict[str, torch.Tensor]:
        """Per-environment event counters ``(B,)`` (non-finite steps, rejected LM steps, …)."""

    def state_dict(self) -> dict:
        """Everything the next step depends on (for checkpoints)."""

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`."""

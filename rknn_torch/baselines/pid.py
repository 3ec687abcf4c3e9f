"""Decentralised discrete PID, one loop per output, in incremental (velocity) form.

Pairing, signs and gains come from the generic rule of :mod:`rknn_torch.baselines.pid_rule`,
applied to the plant's own model at the controller's operating point — no per-plant table:
the relative gain array of the steady-state gain picks the pairing (output q ↔ input j) and the
signs, a first-order-plus-dead-time fit of each paired loop's step response and Skogestad's SIMC
PI rule (τ_c = θ, "tight") give the gains. For the built-in plants at their documented steady
states this pairs every output with the input of the same index, with positive signs (three
tanks RGA λ11 = 1.45, Van de Vusse 0.61). Gains may also be set by hand (:class:`PIDConfig`).

The law, per loop, in scaled coordinates (u ∈ [0, 1] by its bounds, y by the plant's
``y_scale``) and per-sample gains (k_i = K_i·T_s, k_d = K_d/T_s)::

    Δu[n] = k_p (e[n] − e[n−1]) + k_i e[n] − k_d (y[n] − 2y[n−1] + y[n−2])
    v[n]  = b[n−1] + Δu[n],   u*[n] = clip(v[n], 0, 1)
    b[n]  = u*[n]   (anti-windup: the applied, clipped value is the base of the next increment)

Derivative on the output (no derivative kick at a set-point step). With ``anti_windup=False``
the base is the unclipped v[n] (b[n] = v[n]): the textbook integrator windup, kept to show that
the test of the anti-windup can tell the two apart.

Which y: ``source="filtered"`` (default) uses the RK-EKF's filtered output g(x̃[n]) — the same
signal the RK-NN features use by default, so both controllers see the same information; in the
noise cases the raw measurement would feed the sensor noise straight into k_p and k_d.
``source="measured"`` uses y[n] and runs no EKF at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..clock import clock
from ..config import RKNNConfig
from ..control.base import ControllerBase, LawOutput, StepContext
from ..plants import Plant


@dataclass
class PIDConfig:
    """Gains per output q (scaled units, per-sample); None → the generic rule
    (:func:`rknn_torch.baselines.pid_rule.tune_pid`). A gain may also be a ``(B, Q)`` tensor (one
    row per environment, a batched search)."""

    kp: tuple[float, ...] | torch.Tensor | None = None
    ki: tuple[float, ...] | torch.Tensor | None = None
    kd: tuple[float, ...] | torch.Tensor | None = None
    pairing: tuple[int, ...] | None = None  # pairing[q] = the input of output q; None → the RGA rule
    tau_c_factor: float = 1.0  # SIMC τ_c = factor·θ (1 = "tight"; larger = smoother), floored at T_s
    source: str = "filtered"  # "filtered": g(x̃[n]) of the RK-EKF; "measured": y[n], no EKF
    anti_windup: bool = True  # base the next increment on the clipped u* (False: textbook windup)

    def validate(self) -> None:
        if self.source not in ("filtered", "measured"):
            raise ValueError(f"pid.source: must be 'filtered' or 'measured', got {self.source!r}")
        if not self.tau_c_factor > 0:
            raise ValueError(f"pid.tau_c_factor: must be > 0, got {self.tau_c_factor}")


class PIDController(ControllerBase):
    """The decentralised PID (see the module docstring).

    Args: ``plant``; ``settings`` (:class:`PIDConfig`: gains, source, anti-windup); ``config`` the
    EKF, estimator and model of the filtered source (``controller`` settings are not used); the
    keywords of :class:`~rknn_torch.control.base.ControllerBase`.

    Reported: ``u_nn`` = v[n], the PID's unclipped output; ``du`` = Δu[n], the increment of the
    step; no objective. Timing under ``control_law``.
    """

    name = "pid"

    def __init__(
        self,
        plant: str | Plant,
        settings: PIDConfig | None = None,
        config: RKNNConfig | None = None,
        *,
        batch: int = 1,
        x0: torch.Tensor | Sequence[float] | None = None,
        u0: torch.Tensor | Sequence[float] | None = None,
        noise_std: Sequence[float] | None = None,
        estimate: Sequence[str] = (),
        dtype: str | torch.dtype = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        s = settings or PIDConfig()
        s.validate()
        self.settings = s
        super().__init__(
            plant,
            config,
            batch=batch,
            x0=x0,
            u0=u0,
            noise_std=noise_std,
            estimate=estimate,
            observe=s.source == "filtered",
            dtype=dtype,
            device=device,
        )
        pl, B, dt, dev = self.plant, self.batch, self.dtype, self.device
        if pl.n_u != pl.n_y:
            raise ValueError(
                f"pid: a decentralised PID needs n_u = n_y, plant {pl.name!r} has {pl.n_u}, {pl.n_y}"
            )
        from .pid_rule import rga, tune_pid

        # the rule at the operating point (environment 0's), with the nominal parameters
        self.tuning = tune_pid(
            pl, self.x_ref[:1].double(), self.u_ref[:1].double(), tau_c_factor=s.tau_c_factor
        )
        tuned = self.tuning.gains()
        pairing, signs = self.tuning.pairing, self.tuning.signs
        if s.pairing is not None:
            pairing = tuple(int(j) for j in s.pairing)
            if sorted(pairing) != list(range(pl.n_u)):
                raise ValueError(
                    f"pid.pairing: expected a permutation of 0..{pl.n_u - 1}, got {list(pairing)}"
                )
            G = self.tuning.G
            signs = tuple(1.0 if float(G[q, j]) >= 0 else -1.0 for q, j in enumerate(pairing))
            if rga(G)[list(range(pl.n_y)), list(pairing)].min() <= 0:
                import warnings

                warnings.warn(
                    f"pid.pairing {list(pairing)}: a negative relative gain (RGA) — a loop changes sign when the others close",
                    RuntimeWarning,
                    stacklevel=2,
                )

        def gain(key: str) -> torch.Tensor:
            v = getattr(s, key)
            v = tuned[key] if v is None else v
            g = torch.as_tensor(v, dtype=dt, device=dev)
            if g.dim() == 1:
                g = g.expand(B, -1)
            if tuple(g.shape) != (B, pl.n_y):
                raise ValueError(
                    f"pid.{key}: expected {pl.n_y} values or shape ({B}, {pl.n_y}), got {tuple(g.shape)}"
                )
            return g

        self.kp, self.ki, self.kd = gain("kp"), gain("ki"), gain("kd")
        self.pair = list(pairing)
        self.sign = torch.tensor(signs, dtype=dt, device=dev)
        self.reset()

    _STATE = (*ControllerBase._STATE, "e_prev", "y_hist", "base")

    def _reset_law(self) -> None:
        self.e_prev = None
        self.y_hist = None  # (y[n−1], y[n−2]) scaled
        self.base = self.u_prev.clone()  # b[n−1], scaled

    def _law(self, ctx: StepContext) -> LawOutput:
        t0 = clock()
        pl = self.plant
        y = self.model.plant.g(ctx.x_hat, ctx.u_prev_phys) if self.settings.source == "filtered" else ctx.y
        y_s = pl.scale_y(y)
        e = ctx.r_s[:, 0] - y_s
        if self.e_prev is None:  # first step: no history, the differences start at 0
            self.e_prev = e
            self.y_hist = (y_s, y_s)
        y1, y2 = self.y_hist
        dv_q = self.kp * (e - self.e_prev) + self.ki * e - self.kd * (y_s - 2 * y1 + y2)
        dv_q = self.sign * dv_q
        dv = torch.zeros_like(self.u_prev)
        dv[:, self.pair] = dv_q
        v = self.base + dv
        u = torch.clamp(v, 0.0, 1.0)
        self.base = u if self.settings.anti_windup else v
        self.base = torch.where(torch.isfinite(self.base), self.base, self.u_prev)
        self.e_prev = e
        self.y_hist = (y_s, y1)
        ms = (clock() - t0) * 1e3
        return LawOutput(u=u, u_nn=v, du=dv, times={"control_law": ms})

"""Decentralised discrete PID, one loop per output, in incremental (velocity) form.

Pairing (output q ↔ input j, :data:`PAIRING`) and signs, measured from the models' steady-state
gain matrices at the documented operating points (scaled units: u ∈ [0, 1] by its bounds, y by
the plant's ``y_scale``; ``G[q, j] = ∂y_q/∂u_j`` at steady state, finite differences of fsolve):

    three tanks  G = [[5.72, 2.79], [2.79, 4.42]]     y1↔u1, y2↔u2, both gains > 0, RGA λ11 = 1.45
    Van de Vusse G = [[43.6, −2.97], [150.3, 16.2]]   C_B↔F/V, T↔Q, both gains > 0, RGA λ11 = 0.61

(increasing F/V at the operating point raises C_B at steady state — after an inverse response
over the first sampling period, the reactor is non-minimum phase; raising Q, i.e. removing less
heat, raises T). Every loop therefore has sign +1: Δu_j grows with e_q = r_q − y_q.

The law, per loop, in scaled coordinates and per-sample gains (k_i = K_i·T_s, k_d = K_d/T_s)::

    Δu[n] = k_p (e[n] − e[n−1]) + k_i e[n] − k_d (y[n] − 2y[n−1] + y[n−2])
    v[n]  = b[n−1] + Δu[n],   u*[n] = clip(v[n], 0, 1)
    b[n]  = u*[n]   (anti-windup: the applied, clipped value is the base of the next increment)

Derivative on the output (no derivative kick at a set-point step). With ``anti_windup=False``
the base is the unclipped v[n] (b[n] = v[n]): the textbook integrator windup, kept to show that
the test of the anti-windup can tell the two apart.

Which y: ``source="filtered"`` (default) uses the RK-EKF's filtered output g(x̃[n]) — the same
signal the RK-NN features use by default, so both controllers see the same information; in the
noise cases the raw measurement would feed σ = 0.05 m of noise straight into k_p and k_d.
``source="measured"`` uses y[n] and runs no EKF at all.

Tuning (``python -m rknn_torch.baselines.tuning``, protocol in :mod:`rknn_torch.baselines.tuning`):
a batched grid search (one environment per grid point) on the nominal staircase (three tanks:
plus the constant reference (0.25, 0.2) m, the only nominal scenario that steps r2), filtered
source, cost = the ISE in scaled units summed over both outputs; gains normalised by the loop's
steady-state gain, k = (a, b, c)/G[q,q]; the least aggressive point within 2 % of the best cost
seen (the three tanks' ISE has no interior minimum: the pump limits the rise, and the plain
argmin is a relay at the grid's edge). The result is :data:`TUNED_GAINS`, with the grid and the
costs beside it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..config import RKNNConfig
from ..control.base import ControllerBase, LawOutput, StepContext
from ..plants import Plant

PAIRING: dict[str, tuple[int, ...]] = {"three_tank": (0, 1), "van_de_vusse": (0, 1)}
"""``PAIRING[plant][q]`` = the input index that controls output q (see the module docstring)."""

SIGNS: dict[str, tuple[float, ...]] = {"three_tank": (1.0, 1.0), "van_de_vusse": (1.0, 1.0)}
"""Sign of each loop's steady-state gain (measured, module docstring)."""

TUNED_GAINS: dict[str, dict[str, tuple[float, ...]]] = {
    # Per-sample gains in scaled units, one value per output q, from `python -m
    # rknn_torch.baselines.tuning` (grid a ∈ {0.2 … 50} × b ∈ {0.005 … 5}, 80 points, then c ∈
    # {0, 0.25, 1, 4}, then per-loop refinement; k = (a, b, c)/G[q,q]). Cost = scaled ISE summed.
    #
    # | plant | coarse best (a, b): cost | chosen (a, b, c) per loop          | cost   | best seen |
    # |-------|--------------------------|------------------------------------|--------|-----------|
    # | tanks | (20, 5): 17.25           | y1 (5, 7, 0), y2 (2.5, 5, 0)       | 17.54  | 17.21     |
    # | VdV   | (0.5, 0.2): 0.1349       | C_B (0.35, 0.196, 0.25), T (4, 3.2, 0.25) | 0.03294 | 0.03255 |
    #
    # (tanks: staircase + constant-reference ISE; VdV: staircase ISE; 2 cores, 459 s and 2117 s.)
    # The VdV T loop was still climbing at the 4th (last) round, +2× gain per round for −10 %
    # cost: T answers Q within a sampling period, so its loop tolerates nearly any gain.
    "three_tank": {"kp": (0.87413, 0.56561), "ki": (1.22378, 1.13122), "kd": (0.0, 0.0)},
    "van_de_vusse": {"kp": (0.0080275, 0.24691), "ki": (0.0044954, 0.19753), "kd": (0.0057339, 0.015432)},
}


@dataclass
class PIDConfig:
    """Gains per output q (scaled units, per-sample); None → :data:`TUNED_GAINS` of the plant.

    A gain may also be a ``(B, Q)`` tensor (one row per environment, the batched grid search).
    """

    kp: tuple[float, ...] | torch.Tensor | None = None
    ki: tuple[float, ...] | torch.Tensor | None = None
    kd: tuple[float, ...] | torch.Tensor | None = None
    source: str = "filtered"  # "filtered": g(x̃[n]) of the RK-EKF; "measured": y[n], no EKF
    anti_windup: bool = True  # base the next increment on the clipped u* (False: textbook windup)

    def validate(self) -> None:
        if self.source not in ("filtered", "measured"):
            raise ValueError(f"pid.source: must be 'filtered' or 'measured', got {self.source!r}")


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
        if pl.name not in PAIRING:
            raise ValueError(f"pid: no pairing for plant {pl.name!r}; known: {sorted(PAIRING)}")
        tuned = TUNED_GAINS[pl.name]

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
        self.pair = list(PAIRING[pl.name])
        self.sign = torch.tensor(SIGNS[pl.name], dtype=dt, device=dev)
        self.reset()

    _STATE = (*ControllerBase._STATE, "e_prev", "y_hist", "base")

    def _reset_law(self) -> None:
        self.e_prev = None
        self.y_hist = None  # (y[n−1], y[n−2]) scaled
        self.base = self.u_prev.clone()  # b[n−1], scaled

    def _law(self, ctx: StepContext) -> LawOutput:
        t0 = time.perf_counter()
        pl = self.plant
        y = pl.g(ctx.x_hat, ctx.u_prev_phys) if self.settings.source == "filtered" else ctx.y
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
        ms = (time.perf_counter() - t0) * 1e3
        return LawOutput(u=u, u_nn=v, du=dv, times={"control_law": ms})

"""Leaving a parked set-point: the model's steady-state input as a target (docs/robustness.md).

The paper's objective (eq. 2) scores K = 5 steps ahead. On a plant whose steady-state map folds
or whose short-horizon response is inverse, that objective has local minima away from the
set-point: on the Van de Vusse reactor a simultaneous step of C_B and T drives the loop onto
the high-dilution branch (F/V ≈ 100 1/h where the documented point has 25–45) or against the
cooling bound, and there δu and the LM step are zero with an output 3–25 % off (measured on the
stress study, ``scripts/stress.py``). A longer horizon is the direct cure but costs K/5 times
the prediction; a PID escapes because its sign is fixed. This module gives the controller the
one global fact the local objective lacks: *which input holds the set-point*.

- :class:`SteadyTarget` follows u_ss(r), the model's steady-state input for the current
  reference and the estimated parameters: one damped Newton step per sampling step
  (:func:`~rknn_torch.plants.steady.newton_step`), warm-started from the last one, so it
  converges within a few steps of a set-point change and stays on the branch it started on (the
  run's initial operating point). No host sync.
- :class:`Retarget` decides, per environment, when the loop is *parked*: the reference unchanged,
  an output more than ``tol`` (relative) off it, no progress — the worst relative error has not
  fallen by a tenth over a window of ``patience`` steps — and the applied input more than
  ``distance`` (scaled, max over inputs) from a converged u_ss inside the bounds. Then the
  environment jumps to u_ss (the caller restarts its network there) and is *recovering*: its
  objective gets the rows √w·(u − u_ss) (:class:`~rknn_torch.control.objective.PredictionProblem`)
  until every output is within ``tol`` or the reference changes.

Decisions (the paper is silent; measured on the stress study, docs/robustness.md):

- The jump, not only the rows: with a prototype, the rows alone (always on, any w from 0.01 to
  10⁴) left the local minimum in place or made the loop a feedforward (52–75 % of the stress
  study's Van de Vusse environments), the jump alone let the K-step objective walk back into it
  (77 %). Both together reach the set-points.
- A short window (3 steps): the rule then also fires early in a transient, in the reactor's
  inverse response, and the jump to u_ss acts as a feedforward at the start of the set-point
  change; that is what reaches the stress study's set-points within their one-hour holds
  (Van de Vusse, B = 256: patience 3 reaches 99.2 % nominal, 10 reaches 96.1 %, 0 — no
  retarget — 62.1 %; a prototype rule that waited for the plant to come to rest reached 80 %).
- The gate ``distance`` = 0.05 and ``weight`` = 1000: the settings that meet the study's aims
  without a single jump on the paper's Van de Vusse scenarios (their runs go as without the
  retarget); ``distance`` = 0.02 reaches 100 % but jumps about once per set-point
  change of the paper's staircases.
- Per plant (:attr:`~rknn_torch.plants.base.Plant.retarget_patience`: 3 for the Van de Vusse
  reactor, 0 — off — for the others and for a new plant). On the three tanks and the CSTR the
  rule jumped about once per set-point change of the paper's staircases and broke two of their
  aims (the three-tank uncertain case's late y2 error 2.2 %, the CSTR noise staircase's δu share
  10.2 %), and their stress studies meet the aims without it.
- "Far from u_ss" keeps a loop at u_ss whose output is off because the model is wrong (nothing a
  jump would change).
- Square plants only (n_u = n_y: the steady-state input for given outputs is then isolated);
  for any other plant the retarget is off.
- The outputs compared are the model's g(x̂[n]), not the noisy reading.
"""

from __future__ import annotations

import torch

from ..config import RetargetConfig
from ..estimation.observer import load_attrs
from ..plants import Plant
from ..plants.steady import newton_step

TARGET_TOL = 1e-6
"""Residual (max-norm of the scaled steady-state equations) below which u_ss counts as converged."""

PROGRESS = 0.9
"""A window of ``patience`` steps makes progress when the worst relative error falls below this
fraction of its value at the window's start."""


class SteadyTarget:
    """u_ss(r) for a batch, one Newton step per call (module docstring).

    Args:
        plant: the plant (physical units; ``n_u == n_y``).
        x0: ``(B, n_x)`` the first guess of the steady state (the run's initial state).
        u0: ``(B, n_u)`` the first guess of its input, physical.
    """

    def __init__(self, plant: Plant, x0: torch.Tensor, u0: torch.Tensor) -> None:
        self.plant = plant
        self.x = x0.clone()
        self.u = u0.clone()
        B = x0.shape[0]
        self.ok = torch.zeros(B, dtype=torch.bool, device=x0.device)

    def update(self, r: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step towards the reference ``r (B, n_y)`` (physical) with parameters ``p (B, n_p)``;
        returns ``(u_ss (B, n_u) scaled, ok (B,))``, ``ok`` where it converged inside the bounds.
        A non-finite step leaves an environment where it was."""
        x, u, res, inside = newton_step(self.plant, self.x, self.u, r, p)
        finite = (torch.isfinite(x).all(-1) & torch.isfinite(u).all(-1)).unsqueeze(-1)
        self.x = torch.where(finite, x, self.x)
        self.u = torch.where(finite, u, self.u)
        self.ok = (res <= TARGET_TOL) & inside
        return self.plant.scale_u(self.u), self.ok


class Retarget:
    """When to jump to u_ss, and who is recovering (module docstring). Every call is batched over
    ``B`` environments and sync-free."""

    def __init__(self, plant: Plant, config: RetargetConfig, x0: torch.Tensor, u0: torch.Tensor) -> None:
        self.plant, self.config = plant, config
        self.window = Retarget.patience(plant, config)
        self.target = SteadyTarget(plant, x0, u0)
        B, dt, dev = x0.shape[0], x0.dtype, x0.device
        self.r_last = torch.full((B, plant.n_y), float("nan"), dtype=dt, device=dev)
        self.run = torch.zeros(B, dtype=torch.long, device=dev)  # steps of the current window
        self.err_start = torch.zeros(B, dtype=dt, device=dev)  # worst relative error at its start
        self.recovering = torch.zeros(B, dtype=torch.bool, device=dev)
        self.count = torch.zeros(B, dtype=torch.long, device=dev)  # jumps (counters: "retargets")

    @staticmethod
    def patience(plant: Plant, config: RetargetConfig) -> int:
        """The window length in force: ``config.patience``, or the plant's when that is None."""
        return plant.retarget_patience if config.patience is None else int(config.patience)

    @staticmethod
    def available(plant: Plant, config: RetargetConfig) -> bool:
        """On for square plants with a patience > 0."""
        return Retarget.patience(plant, config) > 0 and plant.n_u == plant.n_y

    @property
    def u_ss(self) -> torch.Tensor:
        """The target's current input ``(B, n_u)``, scaled."""
        return self.plant.scale_u(self.target.u)

    def track(self, r: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Advance u_ss towards ``r (B, n_y)`` physical; returns it ``(B, n_u)`` scaled."""
        return self.target.update(r, p)[0]

    def row_weight(self, like: torch.Tensor) -> torch.Tensor:
        """√w per environment ``(B, 1)``: √weight while recovering, 0 otherwise."""
        return (self.config.weight**0.5) * self.recovering.to(like.dtype).unsqueeze(-1)

    def decide(self, r: torch.Tensor, y: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``jump (B,)``: the environments parked at this step, given the reference ``r`` and the
        model's outputs ``y`` (both ``(B, n_y)`` physical) and the input ``u (B, n_u)`` (scaled)
        the law would apply; updates the windows and who is recovering."""
        cfg = self.config
        err = ((r - y).abs() / r.abs().clamp_min(1e-12)).amax(-1)  # worst relative error
        err = torch.where(torch.isfinite(err), err, torch.full_like(err, float("inf")))
        same = (r == self.r_last).all(-1)
        off = same & (err > cfg.tol)
        far = self.target.ok & ((u - self.u_ss).abs().amax(-1) > cfg.distance)
        self.err_start = torch.where(off & (self.run == 0), err, self.err_start)
        self.run = torch.where(off, self.run + 1, torch.zeros_like(self.run))
        full = self.run >= self.window
        jump = full & far & (err > PROGRESS * self.err_start)
        self.run = torch.where(full, torch.zeros_like(self.run), self.run)  # a new window
        self.count += jump.long()
        self.recovering = (self.recovering | jump) & off
        self.r_last = r.clone()
        return jump

    # ---- state -------------------------------------------------------------------------------
    _OWN = ("r_last", "run", "err_start", "recovering", "count")
    _TARGET = ("x", "u", "ok")

    def state_dict(self) -> dict:
        """Everything the next step depends on (tensors cloned)."""
        out = {a: getattr(self, a).clone() for a in self._OWN}
        out["target"] = {a: getattr(self.target, a).clone() for a in self._TARGET}
        return out

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; ``ValueError`` naming a missing entry or a wrong shape."""
        if "target" not in state:
            raise ValueError("controller state: no retarget.target")
        load_attrs(self.target, state["target"], self._TARGET, "retarget.target")
        load_attrs(self, state, self._OWN, "retarget")

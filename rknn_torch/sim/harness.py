"""The simulation harness: a simulated true plant in closed loop with any controller.

One sampling step n, at t = n T_s:

    measure   y[n] = g(x[n]) + v[n]          the case's noise (counter-based: environment i's noise
                                             is the same whatever B), then any sensor fault
    control   u[n] = controller.step(y[n], r[n..])
    guard     a non-finite u[n] is replaced by the last applied input (counted)
    actuate   any actuator fault changes what the plant really gets (the controller is told)
    plant     x[n+1] from the true plant over T_s (:class:`~rknn_torch.sim.simulator.PlantSimulator`:
              the true — possibly time-varying — parameters, finer integration)
    record    y, readings, r, u and what the controller reports (:class:`~rknn_torch.control.StepInfo`)

The harness knows nothing about how the controller works: the RK-NN controller and every baseline
go through the same :class:`~rknn_torch.control.Controller` protocol, the same noise, faults,
guard, recording, timing and checkpoint/resume.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch

from ..config import SimConfig
from ..control.protocol import OPERATIONS, Controller
from ..noise import counter_normal
from ..ops import finite_rows
from ..scenarios.cases import Case
from .faults import ACTUATOR_FAULTS, Fault, FaultSchedule
from .simulator import PlantSimulator
from .trajectory import RECORDED, Trajectory

_STATE = ("n", "x", "u_applied", "last_reading", "nonfinite_inputs")


class Simulation:
    """A simulated true plant driven by ``controller`` over ``controller.batch`` environments.

    Args:
        controller: anything implementing :class:`~rknn_torch.control.Controller`.
        case: what is true about the plant and its sensors (noise, true-parameter laws).
        reference: callable ``t (T,) -> r (T, Q)`` (physical), or a tensor ``(T', Q)``/``(B, T', Q)``
            sampled on the grid n = 0, 1, … (it must cover the steps run; a controller that looks
            beyond its end sees the last value held).
        sim: the true plant's integration (substeps, exact three-tank flows).
        faults: scheduled sensor/actuator faults (:class:`~rknn_torch.sim.faults.Fault` or dicts).
        seed: the measurement-noise seed.
        env_ids: ids of the environments (noise streams, fault targets); default ``arange(B)``.
        x0, u0: the true initial state and the input applied before step 0 ``(B, ·)`` physical;
            default the controller's operating point (``x_ref``/``u_ref``) or the plant's documented
            steady state. The controller is reset to the same point.
    """

    def __init__(
        self,
        controller: Controller,
        case: Case | None = None,
        reference=None,
        *,
        sim: SimConfig | None = None,
        faults: Sequence[Fault | dict] = (),
        seed: int = 0,
        env_ids: torch.Tensor | None = None,
        x0: torch.Tensor | None = None,
        u0: torch.Tensor | None = None,
    ) -> None:
        self.controller = controller
        self.plant = pl = controller.plant
        self.case = case = case if case is not None else Case()
        case.validate(pl)
        if reference is None:
            raise ValueError("reference: give a callable t -> r(t) or a tensor sampled on the step grid")
        self.reference = reference
        self.sim_cfg = sim if sim is not None else SimConfig()
        self.sim_cfg.validate()
        self.batch = B = int(controller.batch)
        self.dtype = dt = getattr(controller, "dtype", torch.float64)
        self.device = dev = torch.device(getattr(controller, "device", "cpu"))
        self.seed = int(seed)
        self.env_ids = torch.arange(B, device=dev) if env_ids is None else env_ids.to(dev)
        truth_plant = pl
        if self.sim_cfg.exact_flows and hasattr(pl, "flow_eps"):
            truth_plant = type(pl)(flow_eps=0.0)
        self.sim = PlantSimulator(
            truth_plant, case.true_params(pl, B, dt, dev), substeps=self.sim_cfg.substeps
        )
        xs, us = pl.steady_state(B, dt, dev)
        self.x0 = x0 if x0 is not None else getattr(controller, "x_ref", xs)
        self.u0 = u0 if u0 is not None else getattr(controller, "u_ref", us)
        self.noise_std = torch.tensor(list(case.noise_std) or [0.0] * pl.n_y, dtype=dt, device=dev)
        self.has_noise = any(s > 0 for s in case.noise_std)  # decided once: no host sync per step
        self.faults = FaultSchedule([f if isinstance(f, Fault) else Fault(**f) for f in faults])
        self.tells_applied = any(f.kind in ACTUATOR_FAULTS for f in self.faults.faults)
        self.estimated = tuple(getattr(controller, "estimated", ()))
        self._est_idx = pl.param_index(list(self.estimated)) if self.estimated else []
        self.reset()

    def reset(self) -> None:
        """Back to step 0: the true state x0, the controller reset to (x0, u0), counters 0."""
        self.n = 0
        self.x = self.x0.to(dtype=self.dtype, device=self.device).clone()
        self.u_applied = self.u0.to(dtype=self.dtype, device=self.device).clone()
        self.last_reading: torch.Tensor | None = None
        self.nonfinite_inputs = torch.zeros(self.batch, dtype=torch.long, device=self.device)
        self.controller.reset(self.x, self.u_applied)

    # -------------------------------------------------------------------------------------------
    @property
    def lookahead(self) -> int:
        """How many steps beyond the current one the controller reads the reference."""
        return int(getattr(self.controller, "lookahead", 0))

    def reference_grid(self, steps: int) -> torch.Tensor:
        """r[n] for n = 0 … steps + lookahead (physical): ``(B, ≥ steps + 1, Q)``."""
        T = steps + self.lookahead + 1
        ref = self.reference
        if isinstance(ref, torch.Tensor):
            r = ref.to(dtype=self.dtype, device=self.device)
        else:
            t = torch.arange(T, dtype=self.dtype, device=self.device) * self.plant.T_s
            r = ref(t)
        if r.dim() == 2:
            r = r.unsqueeze(0).expand(self.batch, -1, -1)
        if r.dim() != 3 or r.shape[0] != self.batch or r.shape[1] < steps or r.shape[2] != self.plant.n_y:
            raise ValueError(
                f"reference: expected shape ({self.batch}, ≥{steps}, {self.plant.n_y}), got {tuple(r.shape)}"
            )
        return r

    def measure(self) -> tuple[torch.Tensor, torch.Tensor]:
        """True outputs and the readings at the current step ``(B, Q)`` each."""
        y = self.sim.measure(self.x, self.u_applied)
        meas = y
        if self.has_noise:
            z = counter_normal(self.seed, self.env_ids, self.n, self.plant.n_y, stream=1, dtype=self.dtype)
            meas = y + self.noise_std * z
        if self.faults:
            meas = self.faults.measurement(meas, self.n, self.env_ids, self.last_reading)
        self.last_reading = meas
        return y, meas

    def step(self, r_grid: torch.Tensor, times: dict[str, float]) -> dict[str, torch.Tensor]:
        """One sampling step (see the module docstring). Fills ``times`` (ms per Table 3 operation
        and ``plant``) and returns what the trajectory records."""
        pl, ctrl, n = self.plant, self.controller, self.n
        clock = time.perf_counter
        t0 = clock()
        x_true = self.x
        y_true, y_meas = self.measure()
        t_now = n * pl.T_s
        kw = {}
        if self.tells_applied and n > 0:
            kw["u_applied"] = self.u_applied
        if ctrl.needs_state:
            kw["state"] = x_true
        t1 = clock()
        u = ctrl.step(y_meas, r_grid[:, n:], **kw)
        t2 = clock()
        ok = finite_rows(u)
        self.nonfinite_inputs += (~ok).long()
        u = torch.where(ok.unsqueeze(-1), u, self.u_applied)
        if self.faults:
            lo, hi = pl.u_bounds(u)
            u = self.faults.actuator(u, n, self.env_ids, lo, hi)
        t3 = clock()
        self.x = self.sim.step(x_true, u, t_now)
        t4 = clock()
        info = ctrl.info
        inner = {k: float(info.times.get(k, 0.0)) for k in OPERATIONS}
        times.update(inner)
        times["misc"] = inner["misc"] + (t1 - t0 + t3 - t2) * 1e3
        times["plant"] = (t4 - t3) * 1e3
        B, dt, dev = self.batch, self.dtype, self.device
        nan = torch.full((B,), math.nan, dtype=dt, device=dev)
        p_hat = info.p_hat if info.p_hat is not None else pl.nominal_params(B, dt, dev)
        rec = {
            "y": y_true,
            "y_meas": y_meas,
            "r": r_grid[:, n],
            "u": u,
            "u_nn": info.u_nn,
            "du": info.du,
            "theta_hat": p_hat[:, self._est_idx],
            "theta_true": self.sim.params_at(t_now)[:, self._est_idx],
            "F": info.F if info.F is not None else nan,
            "mu": info.mu if info.mu is not None else nan,
            "theta": info.theta if info.theta is not None else torch.zeros(B, 0, dtype=dt, device=dev),
            "x": x_true,
            "x_hat": info.x_hat if info.x_hat is not None else torch.full_like(x_true, math.nan),
        }
        self.u_applied = u
        self.n += 1
        return rec

    def run(
        self,
        steps: int,
        progress: Callable[[int], None] | None = None,
        prior: Trajectory | None = None,
        checkpoint_every: int = 0,
        on_checkpoint: Callable[[Simulation, Trajectory], None] | None = None,
        stop: Callable[[], bool] | None = None,
        on_step: Callable[[int, dict, dict], None] | None = None,
    ) -> Trajectory:
        """Run ``steps`` sampling steps and return the recorded :class:`Trajectory`.

        Args:
            progress: called with the step counter after every step.
            prior: the trajectory recorded before this call (a resumed run); the result covers
                ``prior`` and the new steps.
            checkpoint_every: call ``on_checkpoint(simulation, trajectory_so_far)`` every that many
                steps (counted by the global step counter ``n``); 0 = never.
            stop: asked before every step; True ends the run there, between two steps (the state is
                then consistent: what a signal handler sets to stop a run it can resume).
            on_step: called after every step with its index, its record and its times (live logging).
        """
        r_grid = self.reference_grid(self.n + steps)
        recs: dict[str, list[torch.Tensor]] = {k: [] for k in RECORDED}
        times: dict[str, list[float]] = {k: [] for k in (*OPERATIONS, "plant")}
        t_start = self.n
        for _ in range(steps):
            if stop is not None and stop():
                break
            tm: dict[str, float] = {}
            rec = self.step(r_grid, tm)
            for k, v in rec.items():
                recs[k].append(v)
            for k, v in tm.items():
                times[k].append(v)
            if on_step is not None:
                on_step(self.n - 1, rec, tm)
            if progress is not None:
                progress(self.n)
            if checkpoint_every and on_checkpoint is not None and self.n % checkpoint_every == 0:
                on_checkpoint(self, self.trajectory(prior, recs, times, t_start))
        return self.trajectory(prior, recs, times, t_start)

    def trajectory(self, prior, recs, times, t_start) -> Trajectory:
        """The :class:`Trajectory` of the steps recorded so far (``prior`` first)."""
        B, dt = self.batch, self.dtype
        stacked = {}
        for k, v in recs.items():
            if v:
                stacked[k] = torch.stack(v, dim=1)
            else:  # no step yet: an empty (B, 0, …) record of the right width
                stacked[k] = getattr(prior, k)[:, :0] if prior is not None else torch.zeros(B, 0, dtype=dt)
        t = torch.arange(t_start, self.n, dtype=dt) * self.plant.T_s
        tms = {k: torch.tensor(v, dtype=torch.float64) for k, v in times.items()}
        if prior is not None:
            t = torch.cat([prior.t, t])
            tms = {k: torch.cat([prior.times_ms[k], v]) for k, v in tms.items()}
            stacked = {k: torch.cat([getattr(prior, k), v], dim=1) for k, v in stacked.items()}
        return Trajectory(t=t, times_ms=tms, counters=self.counters(), estimated=self.estimated, **stacked)

    def counters(self) -> dict[str, torch.Tensor]:
        """The controller's counters, with the harness's guard added to ``nonfinite_steps``."""
        out = dict(self.controller.counters())
        own = out.get("nonfinite_steps")
        out["nonfinite_steps"] = self.nonfinite_inputs.clone() if own is None else own + self.nonfinite_inputs
        return out

    # ---- checkpoint / resume ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the next step depends on: the true state, the last input and reading, the
        step counter and the controller's own state. The noise needs no RNG state (a function of
        seed, environment and step) and the true parameter law is a function of time."""
        own = {a: getattr(self, a) for a in _STATE}
        own = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in own.items()}
        own["controller"] = self.controller.state_dict()
        return own

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; ``ValueError`` naming a missing part or a shape mismatch."""
        from ..estimation.observer import load_attrs

        if "controller" not in state:
            raise ValueError("simulation state: no 'controller' section")
        backup = {a: getattr(self, a) for a in _STATE}
        load_attrs(self, state, _STATE, "simulation")
        try:
            self.controller.load_state_dict(state["controller"])
        except ValueError:
            for a, v in backup.items():  # the controller restored itself; so does the harness
                setattr(self, a, v)
            raise

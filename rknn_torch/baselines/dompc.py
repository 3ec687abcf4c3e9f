"""A perfect-model NMPC with do-mpc (CasADi + IPOPT): the upper reference of the comparison.

Needs the optional extra ``compare`` (``pip install do-mpc casadi``; measured with do-mpc 5.1.2,
CasADi 3.8.2). Importing this module without them raises ``ImportError``.

What "perfect" means here (decisions):

- **Model**: the plant's own equations (:func:`casadi_rhs`, a line-by-line CasADi transcription
  of ``Plant.f``) with the **true** parameters — in the uncertain cases the true law θ(t) over
  the whole horizon (a time-varying parameter of the do-mpc model) — discretised by do-mpc's
  orthogonal collocation (Radau, degree ``collocation_deg``, ``collocation_ni`` elements per
  T_s), so no RK4-at-T_s model error either. The three-tank flows use the smoothed signed root
  d·(d² + ε²)^(−1/4) with ε = ``flow_eps`` = 1e-4 m (IPOPT needs finite derivatives; relative
  error ≈ ε²/(4d²) = 2.5e-7 at d = 0.1 m), the truth the exact root.
- **State**: the true state x[n] (no EKF, no estimator: ``needs_state = True``), so the noise
  cases do not reach it at all — it shows what a controller could do with perfect information.
- **Objective**: the RK-NN's, made a real MPC: Σ_{k=1..N} ‖(y[n+k] − r)/y_scale‖² with r = r[n]
  held over the horizon (``controller.preview=false``; the reference grid r[n+k] with
  ``preview=true``) + Σ_k λ_j ((u_j[k] − u_j[k−1])/span_j)², λ = ``controller.lam`` (0.01 on
  scaled u), a free input move every T_s over N = ``n_horizon`` steps (the RK-NN and the RK NMPC
  hold one u over K = 5), input bounds as hard constraints, states ≥ their physical floor.

Recorded: ``u_nn`` = the optimiser's u[0] (scaled), ``du`` = u[0] − u*[n−1], ``F`` = NaN (do-mpc
does not keep the optimal cost); IPOPT solves that do not report success are counted
(``counters.solver_failures``). Timing: the solve under ``prediction`` (EKF/estimator 0). One do-mpc ``MPC`` per
environment (B is 1 in the comparison; each takes ~1.3 s to build and compile).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # do-mpc warns that its optional opcua feature is missing
    import casadi as ca
    import do_mpc

# do-mpc 5.1 calls numpy functions on CasADi values; CasADi ≥ 3.8 warns about it (FutureWarning,
# its issue #2959) and offers the legacy behaviour, the one do-mpc was written for, silently.
try:
    ca.GlobalOptions.setNumpyMode(-1)
except AttributeError:  # CasADi < 3.8: legacy behaviour is the only one
    pass

from collections.abc import Callable, Sequence

from ..config import RKNNConfig
from ..control.base import ControllerBase, LawOutput, StepContext, reference_window
from ..plants import Plant


@dataclass
class DoMPCConfig:
    """Settings of the do-mpc reference."""

    n_horizon: int = 20  # N, prediction horizon in sampling periods
    collocation_deg: int = 2
    collocation_ni: int = 1  # finite elements per sampling period
    flow_eps: float = 1e-4  # three tanks: smoothing of the signed square root (m)
    max_iter: int = 200  # IPOPT iterations per solve
    reset_every: int = 500  # clear do-mpc's growing history every so many steps

    def validate(self) -> None:
        if self.n_horizon < 1:
            raise ValueError(f"dompc.n_horizon: must be ≥ 1, got {self.n_horizon}")
        if self.collocation_deg < 1 or self.collocation_ni < 1:
            raise ValueError("dompc.collocation_deg and collocation_ni: must be ≥ 1")


def casadi_rhs(plant: Plant, x, u, p, flow_eps: float = 1e-4):
    """``dx/dt`` of ``plant`` as a CasADi expression: the plant's own ``casadi_rhs`` (a line-by-line
    transcription of its ``f``). ``x, u, p``: CasADi vectors of length n_x, n_u, n_p (physical units,
    the plant's order); ``flow_eps``: the three tanks' smoothing of the signed root (IPOPT needs
    finite derivatives), passed to plants that take it."""
    rhs = getattr(plant, "casadi_rhs", None)
    if rhs is None:
        raise ValueError(
            f"dompc: plant {plant.name!r} has no CasADi model; give its class a method "
            "casadi_rhs(self, x, u, p, ca) returning f as a CasADi expression (see ThreeTank.casadi_rhs)"
        )
    if hasattr(plant, "flow_eps"):
        return rhs(x, u, p, ca, flow_eps=flow_eps)
    return rhs(x, u, p, ca)


def output_index(plant: Plant) -> list[int]:
    """The states that are the outputs (``plant.output_states``: do-mpc's objective is on states)."""
    if plant.output_states is None:
        raise ValueError(f"dompc: plant {plant.name!r} has no output_states (y must select states)")
    return list(plant.output_states)


def make_model(plant: Plant, flow_eps: float = 1e-4):
    """The do-mpc continuous model: states, inputs, time-varying ``p`` (n_p) and ``r`` (n_y)."""
    model = do_mpc.model.Model("continuous")
    x = ca.vertcat(*[model.set_variable("_x", f"x{i}") for i in range(plant.n_x)])
    u = ca.vertcat(*[model.set_variable("_u", f"u{j}") for j in range(plant.n_u)])
    p = ca.vertcat(*[model.set_variable("_tvp", f"p{i}") for i in range(plant.n_p)])
    for q in range(plant.n_y):
        model.set_variable("_tvp", f"r{q}")
    rhs = casadi_rhs(plant, x, u, p, flow_eps)
    for i in range(plant.n_x):
        model.set_rhs(f"x{i}", rhs[i])
    model.setup()
    return model


class DoMPCController(ControllerBase):
    """The perfect-model do-mpc NMPC (see the module docstring). Reads the true state
    (``needs_state``) and knows the true parameters.

    Args:
        plant: the plant; config: ``controller.lam`` and ``controller.preview`` are used.
        settings: :class:`DoMPCConfig`.
        true_params: the true parameters, ``(B, n_p)`` or a law ``t -> (B, n_p)``; default nominal.
        batch, x0, u0, dtype, device: as :class:`~rknn_torch.control.base.ControllerBase`.
    """

    name = "dompc"
    not_compilable_because = "its law solves with CasADi, outside torch"
    needs_state = True

    def __init__(
        self,
        plant: str | Plant,
        config: RKNNConfig | None = None,
        settings: DoMPCConfig | None = None,
        *,
        true_params: torch.Tensor | Callable[[float], torch.Tensor] | None = None,
        batch: int = 1,
        x0: torch.Tensor | Sequence[float] | None = None,
        u0: torch.Tensor | Sequence[float] | None = None,
        dtype: str | torch.dtype = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(plant, config, batch=batch, x0=x0, u0=u0, observe=False, dtype=dtype, device=device)
        self.settings = s = settings or DoMPCConfig()
        s.validate()
        pl = self.plant
        self._true = true_params if true_params is not None else pl.nominal_params(self.batch, torch.float64)
        self._lam = self.config.controller.lam_values(pl.n_u)
        self._tvp_now: list[np.ndarray] = []  # per environment: (N+1, n_p + n_y) for the horizon
        self._env = 0
        self.mpcs = [self._build() for _ in range(self.batch)]
        self.reset()

    @property
    def lookahead(self) -> int:
        return self.settings.n_horizon

    def _reset_law(self) -> None:
        self.solver_failures = torch.zeros(self.batch, dtype=torch.long)

    def counters(self) -> dict[str, torch.Tensor]:
        """:meth:`ControllerBase.counters` + ``solver_failures`` (IPOPT solves not reporting success)."""
        out = super().counters()
        out["solver_failures"] = self.solver_failures.clone()
        return out

    # ------------------------------------------------------------------------------------------
    def _build(self):
        pl, s = self.plant, self.settings
        model = make_model(pl, s.flow_eps)
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = s.n_horizon
        mpc.settings.t_step = pl.T_s
        mpc.settings.collocation_deg = s.collocation_deg
        mpc.settings.collocation_ni = s.collocation_ni
        mpc.settings.store_full_solution = False
        mpc.settings.store_lagr_multiplier = False
        mpc.settings.store_solver_stats = []
        mpc.settings.nlpsol_opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": 0,
            "ipopt.max_iter": s.max_iter,
            # warm start from the previous solution (do-mpc passes it, with the multipliers):
            # measured 213 → 83 ms per step on the Van de Vusse, the same trajectory to 1e-7
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-5,
            "ipopt.warm_start_bound_push": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
        }
        yi = output_index(pl)
        cost = 0
        for q, i in enumerate(yi):
            cost = cost + ((model.x[f"x{i}"] - model.tvp[f"r{q}"]) / pl.y_scale[q]) ** 2
        mpc.set_objective(lterm=cost, mterm=cost)
        span = [hi - lo for lo, hi in zip(pl.u_min, pl.u_max, strict=True)]
        # do-mpc's default Δu penalty acts on the *scaled* optimisation variable u/scaling; with
        # the scaling = span it is λ_j ((u_j[k] − u_j[k−1])/span_j)², the RK-NN's √λ rows squared.
        mpc.set_rterm(**{f"u{j}": self._lam[j] for j in range(pl.n_u)})
        for j in range(pl.n_u):
            mpc.bounds["lower", "_u", f"u{j}"] = pl.u_min[j]
            mpc.bounds["upper", "_u", f"u{j}"] = pl.u_max[j]
            mpc.scaling["_u", f"u{j}"] = span[j]
        for i, lo in enumerate(pl.x_min):
            if lo is not None:
                mpc.bounds["lower", "_x", f"x{i}"] = lo
            mpc.scaling["_x", f"x{i}"] = max(abs(pl.x0[i]), 1e-3)
        template = mpc.get_tvp_template()

        def tvp_fun(t_now):
            if not self._tvp_now:  # do-mpc probes the function once at set-up
                return template
            vals = self._tvp_now[self._env]
            for k in range(s.n_horizon + 1):
                template["_tvp", k] = ca.DM(vals[k])
            return template

        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        mpc.x0 = self.x_ref[0].to(torch.float64).cpu().numpy()
        mpc.u0 = self.u_ref[0].to(torch.float64).cpu().numpy()
        mpc.set_initial_guess()
        return mpc

    def _params_at(self, t: float) -> torch.Tensor:
        return (self._true(t) if callable(self._true) else self._true).to(torch.float64)

    def _law(self, ctx: StepContext) -> LawOutput:
        t0 = time.perf_counter()
        pl, s = self.plant, self.settings
        N = s.n_horizon
        t_now = self.n * pl.T_s
        # the true parameters over the horizon (perfect model) and the reference
        ps = [self._params_at(t_now + k * pl.T_s) for k in range(N + 1)]
        rg = reference_window(ctx.r, self.n, pl.T_s, self.batch, pl.n_y, N + 1, self.x_ref)
        rg = rg.to(torch.float64).cpu()
        preview = self.config.controller.preview
        self._tvp_now = []
        for b in range(self.batch):
            rows = []
            for k in range(N + 1):
                r = rg[b, k] if preview else rg[b, 0]
                rows.append(np.concatenate([ps[k][b].numpy(), r.numpy()]))
            self._tvp_now.append(np.stack(rows))
        us = []
        x = ctx.x_hat.to(torch.float64).cpu().numpy()
        for b, mpc in enumerate(self.mpcs):
            self._env = b
            if s.reset_every and self.n > 0 and self.n % s.reset_every == 0:
                mpc.reset_history()
            u = mpc.make_step(x[b].reshape(-1, 1)).reshape(-1)
            us.append(u)
            if not bool(mpc.solver_stats.get("success", False)):
                self.solver_failures[b] += 1
        u_phys = torch.tensor(np.stack(us), dtype=self.dtype, device=self.device)
        u_s = torch.clamp(pl.scale_u(u_phys), 0.0, 1.0)
        ms = (time.perf_counter() - t0) * 1e3
        return LawOutput(u=u_s, u_nn=u_s, du=u_s - self.u_prev, times={"prediction": ms})


def simulate(plant: Plant, x0, u_seq, params=None, flow_eps: float = 1e-4, t0: float = 0.0) -> np.ndarray:
    """Open loop of the do-mpc model (do-mpc's CVODES simulator, tolerances 1e-10).

    ``x0 (n_x,)``, ``u_seq (T, n_u)`` physical, held over each T_s; ``params``: ``(n_p,)`` or a
    callable ``t -> (n_p,)`` (default nominal). Returns the states ``(T + 1, n_x)`` from x0 on —
    what the tests compare with :class:`rknn_torch.sim.simulator.PlantSimulator`.
    """
    model = make_model(plant, flow_eps)
    sim = do_mpc.simulator.Simulator(model)
    sim.settings.t_step = plant.T_s
    template = sim.get_tvp_template()
    nominal = plant.nominal_params(1, torch.float64)[0].numpy()
    state = {"r": np.zeros(plant.n_y)}

    def tvp_fun(t_now):
        p = params(t_now) if callable(params) else (nominal if params is None else params)
        for i in range(plant.n_p):
            template[f"p{i}"] = float(np.asarray(p)[i])
        for q in range(plant.n_y):
            template[f"r{q}"] = float(state["r"][q])
        return template

    sim.set_tvp_fun(tvp_fun)
    sim.setup()
    sim.t0 = t0
    sim.x0 = np.asarray(x0, dtype=float).reshape(-1, 1)
    xs = [np.asarray(x0, dtype=float).reshape(-1)]
    for u in np.asarray(u_seq, dtype=float):
        xs.append(np.asarray(sim.make_step(u.reshape(-1, 1))).reshape(-1))
    return np.stack(xs)

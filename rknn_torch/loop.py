"""The closed loop over B environments (paper section 4.3, pseudocode steps 1–12).

One sampling step n, at t = n T_s (the numbers are the pseudocode's steps):

    measure    y[n] = g(x[n]) + v[n]           (the case's noise; counter-based, B-independent)
    3  EKF     predict with u*[n−1], correct with y[n]                → x̃[n]      (27–36)
    10 estim.  θ̂ from (x̃[n−1], u*[n−1], x̃[n])                        → θ̂[n]      (37–44)
    2  law     C[n] = [u*[n−1]; Ω[n]],  u⁻[n] = f_NN(Θ⁻, C[n])                      (61–63)
    5  predict ŷ[n+1..n+K] from x̃[n], θ̂[n] with u⁻ held; ê, F, J_m           (45–55, 71)
               against r[n+1..n+K] (``preview=True``, eq. 2 read literally: the future reference
               is known) or r[n] held over the horizon (``preview=False``, the default: the
               controller is told only the current set-point; with preview an MPC starts moving
               K steps before a set-point change, which is an anticipation, not tracking)
    5.2        environments with F ≤ ε keep Θ and get δu = 0
    5.4 δu     δu = −(J_mᵀJ_m)⁻¹J_mᵀê at u⁻                                      (10–13)
    6–7 LM     Θ⁻ → Θ⁺                                                          (69–70)
    8  law     u⁺[n] = f_NN(Θ⁺, C[n])
    9  apply   u*[n] = clip(u⁺[n] + δu[n]) to the true plant over T_s

u[n−1] in C[n] and in the Δu penalty is, by default, the network's own last output u⁺[n−1]
clamped to the input bounds (``u_prev_source="network"``): the paper says C[n] holds entries
"previously approximated by network", and only then does δu measure what the network has not
learnt (with the applied u*[n−1] as the base, u_NN ≈ u* by construction and the duty share says
nothing). The clamp keeps the network's own integrator from winding up. ``"applied"`` uses u*[n−1].

Decisions (the paper's step 10 runs after step 9; running it at the start of the next step
uses the same data — x̃[n−1], u*[n−1], x̃[n] — and makes θ̂[n] available to step 5 of the same
step). Faults never propagate: an environment whose u* is non-finite holds u*[n−1] and keeps
its previous weights; the event is counted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields

import torch

from .config import LoopConfig
from .control.features import PAPER_FEATURES, FeatureSpec
from .control.lm import LMState, lm_update
from .control.objective import PredictionProblem, correction, objective
from .control.rknn import RKNNController
from .estimation import RKEKF, RKParameterEstimator
from .faults import Fault, FaultSchedule
from .model import RKModel
from .noise import counter_normal
from .ops import finite_rows
from .plants import Plant, make_plant
from .scenarios.cases import Case
from .simulator import PlantSimulator

GRID_KEYS = ("lam", "T_c", "sigma0", "center_scale", "weight_scale", "mu0", "bound_penalty")
"""Controller hyperparameters that may differ per environment (the vectorised sweep): each a
``(B,)`` tensor in ``ClosedLoop(per_env=…)``; ``lam`` applies to every input."""

OPERATIONS = ("ekf", "estimator", "prediction", "lm", "control_law", "misc")
"""Table 3's operations, timed every step (ms): EKF state estimation, parameter estimator,
K-step prediction (ŷ, ê, J_m, δu), LM training, control law (u⁻ and u⁺), miscellaneous."""

_DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass
class Trajectory:
    """What a run records, batch first. Physical units unless noted.

    t (T,); y (B,T,Q) true outputs; y_meas (B,T,Q); r (B,T,Q); u (B,T,R) applied u*;
    u_nn (B,T,R) network's u⁺; du (B,T,R) δu; theta_hat (B,T,n_θ) and theta_true (B,T,n_θ) for the
    estimated parameters; F (B,T); mu (B,T); theta (B,T,Z) weights after the step;
    times_ms {op: (T,)}; x_hat (B,T,n_x) estimates; x (B,T,n_x) true states; counters {name: (B,)}.
    """

    t: torch.Tensor
    y: torch.Tensor
    y_meas: torch.Tensor
    r: torch.Tensor
    u: torch.Tensor
    u_nn: torch.Tensor
    du: torch.Tensor
    theta_hat: torch.Tensor
    theta_true: torch.Tensor
    F: torch.Tensor
    mu: torch.Tensor
    theta: torch.Tensor
    x: torch.Tensor
    x_hat: torch.Tensor
    times_ms: dict[str, torch.Tensor]
    counters: dict[str, torch.Tensor] = field(default_factory=dict)
    estimated: tuple[str, ...] = ()


@dataclass
class StepData:
    """What :meth:`ClosedLoop.observe` hands a control law at step n (physical units unless noted).

    Attributes:
        n: the step; t: n·T_s; x_true: the true state x[n] ``(B, n_x)`` (only a perfect-model
        reference may use it); y_true: g(x[n]) ``(B, Q)``; y_meas: the reading y[n] ``(B, Q)``;
        x_hat: x̃[n] ``(B, n_x)`` (the true state when the loop runs no EKF); u_prev: u*[n−1]
        ``(B, R)``; reading_ok: ``(B,)`` bool, y[n] is finite (not missing); meas_used: ``(B,)``
        bool, whether the EKF used y[n] (False: missing, non-finite or gated); r_s: r[n..n+K]
        scaled ``(B, K+1, Q)`` (held at r[n] unless ``controller.preview``); r_grid: the whole physical reference grid ``(B, T, Q)``;
        times: ms of ``ekf``, ``estimator`` and ``misc`` spent in :meth:`ClosedLoop.observe`.
    """

    n: int
    t: float
    x_true: torch.Tensor
    y_true: torch.Tensor
    y_meas: torch.Tensor
    x_hat: torch.Tensor
    u_prev: torch.Tensor
    reading_ok: torch.Tensor
    meas_used: torch.Tensor
    r_s: torch.Tensor
    r_grid: torch.Tensor
    times: dict[str, float] = field(default_factory=dict)


@dataclass
class ControlOutput:
    """What a control law (:meth:`ClosedLoop.control`) returns for one step (scaled, u ∈ [0, 1]).

    Attributes:
        u: the control to apply, before the clip to [0, 1] ``(B, R)`` (RK-NN: u⁺ + δu).
        u_nn: the controller's own output ``(B, R)`` (RK-NN: u⁺; recorded as ``u_nn``; its clamp
            is the next step's u[n−1] with ``u_prev_source="network"``).
        du: the correction ``(B, R)`` (recorded as ``du``, physical).
        F: the objective (eq. 2) ``(B,)``, or None when the law has none (recorded as NaN).
        theta: the new weights ``(B, Z)``, or None when the law has none.
        mu: the LM damping ``(B,)`` to record, or None.
        caught: ``(B,)`` bool, non-finite values the law caught itself (counted), or None.
        times: ms of ``control_law``, ``prediction``, ``lm`` spent inside the law.
    """

    u: torch.Tensor
    u_nn: torch.Tensor
    du: torch.Tensor
    F: torch.Tensor | None = None
    theta: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    caught: torch.Tensor | None = None
    times: dict[str, float] = field(default_factory=dict)


def slice_trajectory(traj: Trajectory, i: int) -> Trajectory:
    """Environment ``i`` of a batched trajectory, as a B = 1 trajectory."""
    out = {}
    for f in fields(Trajectory):
        v = getattr(traj, f.name)
        if f.name in ("t", "times_ms", "estimated"):
            out[f.name] = v
        elif f.name == "counters":
            out[f.name] = {k: c[i : i + 1] for k, c in v.items()}
        else:
            out[f.name] = v[i : i + 1]
    return Trajectory(**out)


class ClosedLoop:
    """The RK-NN closed loop for one plant, case and reference, over ``cfg.batch`` environments.

    A step is :meth:`observe` (measurement, EKF, estimator), :meth:`control` (the RK-NN law) and
    :meth:`apply` (guard, actuator faults, true plant); a baseline overrides only :meth:`control`
    (and sets ``uses_ekf = False`` for a perfect-information reference).

    Args:
        plant: plant name or instance (the model's plant).
        case: the case (noise, true-parameter laws, estimated parameters).
        reference: callable ``t (T,) -> r (T, Q)`` (physical), or a tensor ``(T', Q)``/``(B, T', Q)``
            already sampled on the grid n = 0, 1, … (must cover steps + K).
        cfg: every other setting.
        theta0: initial weights ``(B, Z)`` (warm start); None → ``controller.init_weights``.
        env_ids: ids of the environments (for the noise streams); default ``arange(B)``.
        per_env: per-environment values ``(B,)`` of the hyperparameters in :data:`GRID_KEYS`,
            overriding ``cfg.controller`` (and ``cfg.controller.lm.mu0``) environment by environment.
    """

    uses_ekf: bool = True
    """Run the RK-EKF and the estimator; False: x̃[n] is the true state (perfect information)."""

    def __init__(
        self,
        plant: str | Plant,
        case: Case,
        reference,
        cfg: LoopConfig,
        theta0: torch.Tensor | None = None,
        env_ids: torch.Tensor | None = None,
        per_env: dict[str, torch.Tensor] | None = None,
    ) -> None:
        self.cfg = cfg
        cc = cfg.controller
        if cfg.dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {cfg.dtype!r}")
        self.dtype = _DTYPES[cfg.dtype]
        self.device = torch.device(cfg.device)
        self.plant = make_plant(plant) if isinstance(plant, str) else plant
        pl = self.plant
        case.validate(pl)
        self.case = case
        self.reference = reference
        B = self.batch = int(cfg.batch)
        if B < 1:
            raise ValueError(f"batch must be ≥ 1, got {B}")
        dt, dev = self.dtype, self.device
        self.env_ids = torch.arange(B, device=dev) if env_ids is None else env_ids.to(dev)
        per_env = dict(per_env or {})
        for k, v in per_env.items():
            if k not in GRID_KEYS:
                raise ValueError(f"per_env: {k!r} cannot vary per environment; allowed: {list(GRID_KEYS)}")
            if tuple(v.shape) != (B,):
                raise ValueError(f"per_env[{k!r}]: expected shape ({B},), got {tuple(v.shape)}")
        hp = {k: per_env[k].to(dtype=dt, device=dev) for k in per_env}

        def value(key: str, default: float) -> float | torch.Tensor:
            return hp[key] if key in hp else default

        # the model and the truth ------------------------------------------------------------
        self.model = RKModel(pl, tableau=cfg.model.tableau, substeps=cfg.model.substeps)
        truth_plant = pl
        if cfg.sim.exact_flows and hasattr(pl, "flow_eps"):
            truth_plant = type(pl)(flow_eps=0.0)
        self.sim = PlantSimulator(truth_plant, case.true_params(pl, B, dt, dev), substeps=cfg.sim.substeps)

        # controller -------------------------------------------------------------------------
        names = cc.features if cc.features is not None else PAPER_FEATURES.get(pl.name)
        if names is None:
            raise ValueError(f"controller.features: no default feature list for plant {pl.name!r}")
        self.features = FeatureSpec(tuple(names), pl.n_y, pl.n_u)
        if cc.feature_source not in ("filtered", "measured"):
            raise ValueError(
                f"controller.feature_source must be 'filtered' or 'measured', got {cc.feature_source!r}"
            )
        if cc.u_prev_source not in ("network", "applied"):
            raise ValueError(
                f"controller.u_prev_source must be 'network' or 'applied', got {cc.u_prev_source!r}"
            )
        if cc.correction_order not in ("paper", "post"):
            raise ValueError(
                f"controller.correction_order must be 'paper' or 'post', got {cc.correction_order!r}"
            )
        if cc.horizon < 1:
            raise ValueError(f"controller.horizon must be ≥ 1, got {cc.horizon}")
        t_c = hp["T_c"].reshape(B, 1) if "T_c" in hp else cc.T_c
        self.controller = RKNNController(pl.n_u, self.features.n_features, cc.neurons, t_c)
        lam = cc.lam if cc.lam is not None else [1e-2] * pl.n_u
        if len(lam) != pl.n_u or any(v < 0 for v in lam):
            raise ValueError(f"controller.lam: expected {pl.n_u} values ≥ 0, got {list(lam)}")
        if "lam" in hp:
            self.sqrt_lam = hp["lam"].reshape(B, 1).expand(B, pl.n_u).sqrt()
        else:
            self.sqrt_lam = torch.tensor(lam, dtype=dt, device=dev).sqrt()
        kappa = value("bound_penalty", cc.bound_penalty)
        self.sqrt_bound = kappa.reshape(B, 1).sqrt() if isinstance(kappa, torch.Tensor) else kappa**0.5

        x0, u0 = pl.steady_state(B, dt, dev)
        self.x = x0
        self.u_prev = pl.scale_u(u0)  # u*[n−1] applied, scaled
        self.u_net = self.u_prev.clone()  # u⁺[n−1], the network's own last output (clamped), scaled
        if theta0 is None:
            lay = self.controller.layout
            normals = counter_normal(
                cfg.seed, self.env_ids, 0, lay.R * lay.S + lay.S * lay.N, stream=2, dtype=dt
            )
            offset = torch.zeros(self.features.n_features, dtype=dt, device=dev)
            offset[: pl.n_u] = self.u_prev[0]
            theta0 = self.controller.init_weights(
                normals,
                value("sigma0", cc.sigma0),
                value("center_scale", cc.center_scale),
                value("weight_scale", cc.weight_scale),
                center_offset=offset,
            )
        if tuple(theta0.shape) != (B, self.controller.Z):
            raise ValueError(f"theta0: expected shape ({B}, {self.controller.Z}), got {tuple(theta0.shape)}")
        self.theta = theta0.to(dtype=dt, device=dev).clone()
        self.theta_init = self.theta.clone()  # the pattern a stalled network restarts from
        self.lm_state = LMState.new(B, cc.lm, dt, dev)
        self.mu0 = hp["mu0"].clone() if "mu0" in hp else torch.full((B,), cc.lm.mu0, dtype=dt, device=dev)
        self.lm_state.mu = self.mu0.clone()

        # estimation -------------------------------------------------------------------------
        ec = cfg.ekf
        xs = x0[0].abs() + 1e-2
        q_std = torch.tensor(ec.q_std, dtype=dt) if ec.q_std is not None else 1e-4 * xs.cpu()
        p0_std = torch.tensor(ec.p0_std, dtype=dt) if ec.p0_std is not None else 1e-2 * xs.cpu()
        y_scale = torch.tensor(pl.y_scale, dtype=dt)
        if ec.r_std is not None:
            r_std = torch.tensor(ec.r_std, dtype=dt)
        else:
            noise = torch.tensor(list(case.noise_std) or [0.0] * pl.n_y, dtype=dt)
            r_std = torch.maximum(noise, ec.r_floor * y_scale)
        x_err = torch.tensor(ec.x0_error, dtype=dt, device=dev) if ec.x0_error is not None else 0.0
        self.ekf = RKEKF(
            self.model,
            Q=torch.diag(q_std**2).to(dev),
            R=torch.diag(r_std**2).to(dev),
            x0=x0 + x_err,
            P0=torch.diag(p0_std**2).to(dev),
            clip_state=True,
            gate=ec.gate,
            gate_patience=ec.gate_patience,
            derivatives=cfg.model.derivatives,
        )
        self.p_hat = pl.nominal_params(B, dt, dev)
        est_names = cfg.estimator.params if cfg.estimator.params is not None else list(case.estimate)
        self.estimator = None
        if est_names:
            self.estimator = RKParameterEstimator(
                self.model,
                est_names,
                self.p_hat,
                gain=cfg.estimator.gain,
                min_curvature=cfg.estimator.min_curvature,
                derivatives=cfg.model.derivatives,
            )
        self.estimated = tuple(est_names)
        self._est_idx = pl.param_index(list(est_names)) if est_names else []
        self.noise_std = torch.tensor(list(case.noise_std) or [0.0] * pl.n_y, dtype=dt, device=dev)
        self.has_noise = any(s > 0 for s in case.noise_std)  # decided once: no host sync per step

        self.faults = FaultSchedule([f if isinstance(f, Fault) else Fault(**f) for f in cfg.faults])
        self.last_reading: torch.Tensor | None = None
        self.meas_faults = torch.zeros(B, dtype=torch.long, device=dev)  # unusable readings (NaN/Inf)
        self.n = 0
        self.e_hist = torch.zeros(B, 3, pl.n_y, dtype=dt, device=dev)
        self.x_hat_prev = self.ekf.x.clone()
        self.nonfinite = torch.zeros(B, dtype=torch.long, device=dev)
        self.skipped_lm = torch.zeros(B, dtype=torch.long, device=dev)
        self._span = pl.as_tensor(pl.u_max, x0) - pl.as_tensor(pl.u_min, x0)  # physical per scaled u

    # -------------------------------------------------------------------------------------------
    def reference_grid(self, steps: int) -> torch.Tensor:
        """r[n] for n = 0 … steps + K (physical): ``(B, steps + K + 1, Q)``."""
        K = self.cfg.controller.horizon
        T = steps + K + 1
        ref = self.reference
        if isinstance(ref, torch.Tensor):
            r = ref.to(dtype=self.dtype, device=self.device)
        else:
            t = torch.arange(T, dtype=self.dtype, device=self.device) * self.plant.T_s
            r = ref(t)
        if r.dim() == 2:
            r = r.unsqueeze(0).expand(self.batch, -1, -1)
        if r.shape[0] != self.batch or r.shape[1] < T or r.shape[2] != self.plant.n_y:
            raise ValueError(
                f"reference: expected shape ({self.batch}, ≥{T}, {self.plant.n_y}), got {tuple(r.shape)}"
            )
        return r

    def measure(self) -> tuple[torch.Tensor, torch.Tensor]:
        """True outputs and measurements at the current step ``(B, Q)`` each."""
        y = self.sim.measure(self.x, self.plant.unscale_u(self.u_prev))
        meas = y
        if self.has_noise:
            z = counter_normal(
                self.cfg.seed, self.env_ids, self.n, self.plant.n_y, stream=1, dtype=self.dtype
            )
            meas = y + self.noise_std * z
        if self.faults:
            meas = self.faults.measurement(meas, self.n, self.env_ids, self.last_reading)
        self.last_reading = meas
        return y, meas

    # ---- one sampling step: observe → control → apply ------------------------------------------
    def observe(self, r_grid: torch.Tensor) -> StepData:
        """Measure y[n], run the EKF (step 3) and the parameter estimator (step 10).

        Returns the :class:`StepData` a control law works from; times ``ekf``/``estimator`` in
        ``StepData.times``. With ``uses_ekf = False`` (a perfect-information baseline) x̃[n] is the
        true state and neither filter runs.
        """
        pl, cc = self.plant, self.cfg.controller
        K, n = cc.horizon, self.n
        clock = time.perf_counter
        t0 = clock()
        x_true_now = self.x
        y_true, y_meas = self.measure()
        u_prev_phys = pl.unscale_u(self.u_prev)
        r_s = pl.scale_y(r_grid[:, n : n + K + 1])  # r[n..n+K], scaled
        if not cc.preview:  # the controller knows only the current set-point
            r_s = r_s[:, :1].expand(-1, K + 1, -1)
        reading_ok = finite_rows(y_meas)
        self.meas_faults += (~reading_ok).long()
        t1 = clock()
        if self.uses_ekf:
            # 3: EKF (predict with u*[n−1], correct with y[n])
            if n > 0:
                self.ekf.predict(u_prev_phys, self.p_hat)
            x_hat = self.ekf.update(y_meas, u_prev_phys)
            meas_used = self.ekf.updated  # missing, non-finite or gated readings are not used
        else:
            x_hat = x_true_now.clone()
            meas_used = torch.ones(self.batch, dtype=torch.bool, device=self.device)
        t2 = clock()
        # 10: parameter estimator from (x̃[n−1], u*[n−1], x̃[n])
        if self.uses_ekf and self.estimator is not None and n > 0:
            self.p_hat = self.estimator.update(self.x_hat_prev, u_prev_phys, x_hat)
        t3 = clock()
        times = {"ekf": (t2 - t1) * 1e3, "estimator": (t3 - t2) * 1e3, "misc": (t1 - t0) * 1e3}
        return StepData(
            n=n,
            t=n * pl.T_s,
            x_true=x_true_now,
            y_true=y_true,
            y_meas=y_meas,
            x_hat=x_hat,
            u_prev=u_prev_phys,
            reading_ok=reading_ok,
            meas_used=meas_used,
            r_s=r_s,
            r_grid=r_grid,
            times=times,
        )

    def control(self, d: StepData) -> ControlOutput:
        """The RK-NN law — pseudocode steps 2 and 5–8 (features, u⁻, prediction, δu, LM, u⁺).

        A baseline controller overrides only this method (:mod:`rknn_torch.baselines`).
        """
        pl, cc = self.plant, self.cfg.controller
        clock = time.perf_counter
        t3 = clock()
        # 2: features and u⁻
        x_hat, r_s = d.x_hat, d.r_s
        y_feat = pl.g(x_hat, d.u_prev) if cc.feature_source == "filtered" else d.y_meas
        y_feat_s = pl.scale_y(y_feat)
        y_feat_s = torch.where(torch.isfinite(y_feat_s), y_feat_s, pl.scale_y(pl.g(x_hat, d.u_prev)))
        e_now = r_s[:, 0] - y_feat_s
        self.e_hist = torch.cat([e_now.unsqueeze(1), self.e_hist[:, :2]], dim=1)
        if d.n == 0:  # no history yet: differences start at 0
            self.e_hist = e_now.unsqueeze(1).expand(-1, 3, -1).clone()
        u_base = self.u_net if cc.u_prev_source == "network" else self.u_prev
        c = self.features.build(u_base, y_feat_s, r_s[:, 0], self.e_hist)
        g = None
        if cc.lm.jacobian == "structured":  # u⁻ and G = ∂u⁻/∂Θ in one pass (the LM's first step needs G)
            u_minus, g = self.controller.control_jacobian(self.theta, c, self.cfg.model.derivatives)
        else:
            u_minus = self.controller.control(self.theta, c)
        t4 = clock()
        # 5: prediction, objective, J_m, δu
        problem = PredictionProblem(
            self.model,
            x_hat,
            self.p_hat,
            r_s[:, 1:],
            u_base,
            self.sqrt_lam,
            self.sqrt_bound,
            self.cfg.model.derivatives,
        )
        e, jm = problem.residual_and_jacobian(u_minus)
        F = objective(e)
        active = (F > cc.lm.epsilon) & d.meas_used  # 5.2; δu only where the EKF used y[n]
        # no LM step on a residual built from a predict-only estimate of a missing or non-finite
        # reading; a gated (outlier) reading still adapts Θ, on the prior estimate (measured: the
        # gate fires in the first steps of a Van de Vusse set-point change, and freezing the LM
        # there destabilised the loop)
        reading_ok = d.reading_ok
        du = correction(e, jm, cc.correction_reg) if cc.correction else torch.zeros_like(u_minus)
        t5 = clock()
        # 6–8: LM and u⁺
        res = lm_update(
            self.controller,
            problem,
            self.theta,
            c,
            self.lm_state,
            cc.lm,
            u=u_minus,
            e=e,
            jm=jm,
            mask=reading_ok,
            g=g,
        )
        t6 = clock()
        if cc.correction and cc.correction_order == "post":
            e2, jm2 = problem.residual_and_jacobian(res.u)
            du = correction(e2, jm2, cc.correction_reg)
        du = torch.where(active.unsqueeze(-1), du, torch.zeros_like(du))
        self.skipped_lm += (~active).long()
        theta = self._restart_stalled(res.theta, c, (F > cc.lm.epsilon) & reading_ok)
        times = {"control_law": (t4 - t3) * 1e3, "prediction": (t5 - t4) * 1e3, "lm": (t6 - t5) * 1e3}
        return ControlOutput(
            u=res.u + du,
            u_nn=res.u,
            du=du,
            F=F,
            theta=theta,
            mu=self.lm_state.mu.clone(),
            caught=~torch.isfinite(F),
            times=times,
        )

    def _restart_stalled(self, theta: torch.Tensor, c: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Re-initialise the networks whose LM has stalled; returns the weights to keep.

        A decision (the paper is silent; found by the 100 000-step soak, README "Long runs"):
        an environment's network can end where the LM cannot move it — its features far from
        every centre (ψ ≈ 0, so ∂u/∂Θ ≈ 0) or its weights wrecked by one huge near-Gauss–Newton
        step — and then every LM step is rejected and μ sits at ``mu_max`` for good: the network
        holds u[n−1] and δu alone controls. After ``lm.stall_patience`` consecutive steps at
        ``mu_max`` the environment restarts from its initial weights Θ0 with the centres moved so
        that their mean is today's features C[n] (w = Θ0's, 0 by default: the restarted network
        holds u[n−1], so the control stays continuous), μ = μ0 and ν = 2. Counted as ``lm_resets``.
        Only steps on which the LM ran (``active``) count; others leave the count as it is. No host
        sync: the restart is a ``where`` over the batch, also on the CPU, where an early return
        when nothing restarts would save ~1 % at B = 16384 but make the step's sync-freedom
        untestable there (``tests/test_loop.py`` checks that a step reads no value back).
        """
        lm, st = self.cfg.controller.lm, self.lm_state
        if lm.stall_patience <= 0:
            return theta
        run = torch.where(st.mu >= lm.mu_max, st.stall_run + 1, torch.zeros_like(st.stall_run))
        st.stall_run = torch.where(active, run, st.stall_run)
        restart = st.stall_run >= lm.stall_patience
        lay = self.controller.layout
        w0, rho0, raw0 = lay.blocks(self.theta_init)
        rho0 = rho0.reshape(-1, lay.S, lay.N)
        rho = rho0 - rho0.mean(1, keepdim=True) + c.unsqueeze(1)
        fresh = torch.cat([w0, rho.reshape(-1, lay.S * lay.N), raw0], 1)
        st.mu = torch.where(restart, self.mu0, st.mu)
        st.nu = torch.where(restart, torch.full_like(st.nu, 2.0), st.nu)
        st.stall_run = torch.where(restart, torch.zeros_like(st.stall_run), st.stall_run)
        st.resets += restart.long()
        return torch.where(restart.unsqueeze(-1), fresh, theta)

    def apply(self, d: StepData, out: ControlOutput) -> tuple[torch.Tensor, dict[str, float]]:
        """Step 9: u*[n] = clip(u) to the true plant over T_s, guarded against non-finite values.

        An environment whose u* or new Θ is non-finite holds u*[n−1] and keeps its previous
        weights; the event is counted (``nonfinite_steps``, together with ``out.caught``). Actuator
        faults change what the plant really gets (and what u*[n−1] records). Returns u* (scaled)
        and the times ``misc``/``plant`` (ms).
        """
        pl = self.plant
        clock = time.perf_counter
        t6 = clock()
        u_star = torch.clamp(out.u, 0.0, 1.0)
        ok = finite_rows(u_star)
        if out.theta is not None:
            ok = ok & finite_rows(out.theta)
            self.theta = torch.where(ok.unsqueeze(-1), out.theta, self.theta)
        bad = ~ok if out.caught is None else ~ok | out.caught
        self.nonfinite += bad.long()
        u_star = torch.where(ok.unsqueeze(-1), u_star, self.u_prev)
        if self.faults:
            lo, hi = pl.u_bounds(u_star)
            u_star = pl.scale_u(self.faults.actuator(pl.unscale_u(u_star), d.n, self.env_ids, lo, hi))
        self.u_net = torch.where(ok.unsqueeze(-1), torch.clamp(out.u_nn, 0.0, 1.0), self.u_net)
        t7 = clock()
        self.x = self.sim.step(self.x, pl.unscale_u(u_star), d.t)
        t8 = clock()
        return u_star, {"misc": (t7 - t6) * 1e3, "plant": (t8 - t7) * 1e3}

    def step(self, r_grid: torch.Tensor, times: dict[str, float]) -> dict[str, torch.Tensor]:
        """One sampling step (see the module docstring): :meth:`observe`, :meth:`control`,
        :meth:`apply`. Fills ``times`` (ms per operation) and returns what the trajectory records."""
        pl = self.plant
        d = self.observe(r_grid)
        t_c0 = time.perf_counter()
        out = self.control(d)
        t_c = (time.perf_counter() - t_c0) * 1e3
        u_star, t_apply = self.apply(d, out)
        inner = {k: float(out.times.get(k, 0.0)) for k in ("control_law", "prediction", "lm")}
        times.update(ekf=d.times["ekf"], estimator=d.times["estimator"], **inner)
        # misc: the bookkeeping before the EKF, around the control law and before the plant
        times["misc"] = d.times["misc"] + t_apply["misc"] + max(0.0, t_c - sum(inner.values()))
        times["plant"] = t_apply["plant"]

        nan = torch.full((self.batch,), math.nan, dtype=self.dtype, device=self.device)
        rec = {
            "y": d.y_true,
            "y_meas": d.y_meas,
            "r": r_grid[:, d.n],
            "u": pl.unscale_u(u_star),
            "u_nn": pl.unscale_u(out.u_nn),
            "du": out.du * self._span,
            "theta_hat": self.p_hat[:, self._est_idx],
            "theta_true": self.sim.params_at(d.t)[:, self._est_idx],
            "F": out.F if out.F is not None else nan,
            "mu": out.mu if out.mu is not None else nan,
            "theta": self.theta,
            "x": d.x_true,
            "x_hat": d.x_hat,
        }
        self.x_hat_prev = d.x_hat.clone()
        self.u_prev = u_star
        self.n += 1
        return rec

    def run(
        self,
        steps: int,
        progress=None,
        prior: Trajectory | None = None,
        checkpoint_every: int = 0,
        on_checkpoint=None,
    ) -> Trajectory:
        """Run ``steps`` sampling steps and return the recorded :class:`Trajectory`.

        Args:
            progress: called with the step counter after every step.
            prior: the trajectory recorded before this call (a resumed run); the result covers
                ``prior`` and the new steps.
            checkpoint_every: call ``on_checkpoint(loop, trajectory_so_far)`` every that many steps
                (counted by the global step counter ``n``); 0 = never.
        """
        r_grid = self.reference_grid(self.n + steps)
        recs: dict[str, list[torch.Tensor]] = {}
        times: dict[str, list[float]] = {k: [] for k in (*OPERATIONS, "plant")}
        t_start = self.n
        for _ in range(steps):
            tm: dict[str, float] = {}
            rec = self.step(r_grid, tm)
            for k, v in rec.items():
                recs.setdefault(k, []).append(v)
            for k, v in tm.items():
                times[k].append(v)
            if progress is not None:
                progress(self.n)
            if checkpoint_every and on_checkpoint is not None and self.n % checkpoint_every == 0:
                on_checkpoint(self, self._trajectory(prior, recs, times, t_start))
        return self._trajectory(prior, recs, times, t_start)

    def _trajectory(self, prior, recs, times, t_start) -> Trajectory:
        stacked = {k: torch.stack(v, dim=1) for k, v in recs.items()}
        t = torch.arange(t_start, self.n, dtype=self.dtype) * self.plant.T_s
        tms = {k: torch.tensor(v, dtype=torch.float64) for k, v in times.items()}
        if prior is not None:
            t = torch.cat([prior.t, t])
            tms = {k: torch.cat([prior.times_ms[k], v]) for k, v in tms.items()}
            stacked = {k: torch.cat([getattr(prior, k), v], dim=1) for k, v in stacked.items()}
        return Trajectory(t=t, times_ms=tms, counters=self.counters(), estimated=self.estimated, **stacked)

    # ---- checkpoint / resume ---------------------------------------------------------------------
    _STATE = {
        "loop": (
            "x",
            "u_prev",
            "u_net",
            "theta",
            "p_hat",
            "e_hist",
            "x_hat_prev",
            "theta_init",
            "nonfinite",
            "skipped_lm",
            "last_reading",
            "meas_faults",
        ),
        "ekf": (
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
        ),
        "estimator": ("p", "skipped_updates"),
        "lm_state": ("mu", "nu", "rejected", "nonfinite", "stall_run", "resets"),
    }

    def _owners(self) -> dict[str, object]:
        return {"loop": self, "ekf": self.ekf, "estimator": self.estimator, "lm_state": self.lm_state}

    def state_dict(self) -> dict:
        """Everything the next step depends on: plant, EKF, estimator, controller, μ, step counter.

        The noise needs no RNG state (it is a function of seed, environment and step) and the true
        parameter law is a function of time, so this and the configuration reproduce the run.
        """
        out: dict = {"n": self.n}
        for name, obj in self._owners().items():
            if obj is None:
                continue
            out[name] = {a: getattr(obj, a) for a in self._STATE[name]}
        return {
            k: (
                {a: (v.clone() if isinstance(v, torch.Tensor) else v) for a, v in d.items()}
                if isinstance(d, dict)
                else d
            )
            for k, d in out.items()
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; raises ``ValueError`` naming a missing part or a shape mismatch."""
        for name, obj in self._owners().items():
            if obj is None:
                continue
            if name not in state:
                raise ValueError(f"loop state: no {name!r} section")
            for a in self._STATE[name]:
                cur, new = getattr(obj, a), state[name][a]
                if isinstance(cur, torch.Tensor) and (
                    not isinstance(new, torch.Tensor) or new.shape != cur.shape
                ):
                    got = tuple(new.shape) if isinstance(new, torch.Tensor) else type(new).__name__
                    raise ValueError(f"loop state: {name}.{a} expected shape {tuple(cur.shape)}, got {got}")
                setattr(
                    obj,
                    a,
                    new.to(cur.device)
                    if isinstance(new, torch.Tensor) and isinstance(cur, torch.Tensor)
                    else new,
                )
        self.n = int(state["n"])

    def counters(self) -> dict[str, torch.Tensor]:
        """Per-environment fault and event counters ``(B,)``."""
        out = {
            "nonfinite_steps": self.nonfinite.clone(),
            "lm_rejected": self.lm_state.rejected.clone(),
            "lm_nonfinite": self.lm_state.nonfinite.clone(),
            "lm_resets": self.lm_state.resets.clone(),
            "lm_skipped": self.skipped_lm.clone(),
            "ekf_skipped_updates": self.ekf.skipped_updates.clone(),
            "ekf_gated_updates": self.ekf.gated_updates.clone(),
            "measurement_faults": self.meas_faults.clone(),
        }
        if self.estimator is not None:
            out["estimator_skipped"] = self.estimator.skipped_updates.clone()
        return out

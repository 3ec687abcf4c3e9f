"""The RK-NN controller as a step interface: ``u[n] = controller.step(y[n], r)`` (paper section 4.3).

One sampling step n, at t = n T_s (the numbers are the pseudocode's steps):

    3, 10  observe  x̃[n], θ̂[n] from y[n] and u*[n−1] (:class:`~rknn_torch.estimation.Observer`)
    2      law      C[n] = [u[n−1]; Ω[n]],  u⁻[n] = f_NN(Θ⁻, C[n])                       (61–63)
    5      predict  ŷ[n+1..n+K] from x̃[n], θ̂[n] with u⁻ held; ê, F, J_m              (45–55, 71)
                    against r[n+1..n+K] (``preview=True``, the default, eq. 2 as written: the
                    future reference is known) or r[n] held over the horizon (``preview=False``:
                    the controller is told only the current set-point)
    5.2             environments with F ≤ ε keep Θ and get δu = 0
    5.4    δu       δu = −(J_mᵀJ_m)⁻¹J_mᵀê at u⁻                                          (10–13)
    6–7    LM       Θ⁻ → Θ⁺                                                              (69–70)
    8      law      u⁺[n] = f_NN(Θ⁺, C[n])
    9      apply    u*[n] = clip(u⁺[n] + δu[n]) is returned (physical units)

u[n−1] in C[n] and in the Δu penalty is, by default, the network's own last output u⁺[n−1]
clamped to the input bounds (``u_prev_source="network"``): the paper says C[n] holds entries
"previously approximated by network", and only then does δu measure what the network has not
learnt (with the applied u*[n−1] as the base, u_NN ≈ u* by construction and the duty share says
nothing). The clamp keeps the network's own integrator from winding up. ``"applied"`` uses u*[n−1].

Faults never propagate: an environment whose u* or new Θ is non-finite gets u*[n−1] again and
keeps its previous weights (counted in ``nonfinite_steps``); a missing or non-finite reading makes
the EKF predict only and freezes the LM for that step (counted in ``measurement_faults`` and
``lm_skipped``); a network the LM cannot move any more restarts (:meth:`_restart_stalled`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import torch

from .._checks import check_shape
from ..clock import clock
from ..config import RKNNConfig, prediction_margin, warm_stall_rest_du
from ..estimation.observer import load_attrs
from ..noise import counter_normal
from ..plants import Plant
from .base import ControllerBase, LawOutput, StepContext
from .features import FeatureSpec, relative_params
from .lm import LMState, lm_update
from .network import RKNNNetwork
from .objective import PredictionProblem, bounded_correction, correction, objective
from .prior import PriorLaw, Shifted
from .retarget import Retarget

GRID_KEYS = ("lam", "T_c", "sigma0", "center_scale", "weight_scale", "mu0", "bound_penalty")
"""Controller hyperparameters that may differ per environment (the vectorised sweep): each a
``(B,)`` tensor in ``RKNNController(per_env=…)``; ``lam`` applies to every input."""

_LM_STATE = ("mu", "nu", "rejected", "nonfinite", "stall_run", "resets")


def _cold_rest_rule(config: RKNNConfig) -> RKNNConfig:
    """``config`` with a null ``lm.stall_rest_du`` set to 0, every stall restarting the network:
    the rule of a cold start (a fitted checkpoint's null is resolved before, by
    :meth:`RKNNController.from_checkpoint` and ``controller.init``)."""
    cc = config.controller
    if cc.lm.stall_rest_du is not None:
        return config
    lm = dataclasses.replace(cc.lm, stall_rest_du=0.0)
    return dataclasses.replace(config, controller=dataclasses.replace(cc, lm=lm))


class RKNNController(ControllerBase):
    """The RK-NN controller with its RK-EKF and RK parameter estimator (see the module docstring).

    Args:
        plant: plant name or instance (the model's plant; its ``T_s``, bounds and scales).
        config: every setting (defaults: the paper's K = 5, S = 2 and the project's choices).
        batch: B, the number of environments, each with its own estimate, weights and μ.
        x0, u0: the operating point ``(n_x,)``/``(B, n_x)`` and ``(n_u,)``/``(B, n_u)`` (physical):
            where :meth:`reset` starts by default, what the relative EKF covariances scale with and
            where the initial RBF centres sit; default the plant's documented steady state.
        noise_std: the expected measurement noise σ per output (physical), if known (sets the EKF's
            R where ``config.ekf.r_std`` is None).
        estimate: the parameters to estimate online where ``config.estimator.params`` is None.
        theta0: initial weights ``(1, Z)``/``(B, Z)`` (a warm start); None → the cold start
            (``controller.weight_scale``, ``center_scale``, ``sigma0``).
        seed, env_ids: the cold start's counter-based draws (environment i's Θ0 is the same
            whatever B is); env_ids default ``arange(B)``.
        per_env: per-environment ``(B,)`` values of the hyperparameters in :data:`GRID_KEYS`.
        dtype, device: ``"float64"`` (default) or ``"float32"``; ``"cpu"`` or ``"cuda"``.

    After :meth:`step`, :attr:`info` holds the step's :class:`~.protocol.StepInfo`.
    """

    name = "rknn"

    def __init__(
        self,
        plant: str | Plant,
        config: RKNNConfig | None = None,
        *,
        batch: int = 1,
        x0: torch.Tensor | Sequence[float] | None = None,
        u0: torch.Tensor | Sequence[float] | None = None,
        noise_std: Sequence[float] | None = None,
        estimate: Sequence[str] = (),
        theta0: torch.Tensor | None = None,
        prior: PriorLaw | None = None,
        seed: int = 0,
        env_ids: torch.Tensor | None = None,
        per_env: dict[str, torch.Tensor] | None = None,
        dtype: str | torch.dtype = "float64",
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(
            plant,
            _cold_rest_rule(config if config is not None else RKNNConfig()),
            batch=batch,
            x0=x0,
            u0=u0,
            noise_std=noise_std,
            estimate=estimate,
            dtype=dtype,
            device=device,
        )
        pl, cc, B, dt, dev = self.plant, self.config.controller, self.batch, self.dtype, self.device
        self.env_ids = torch.arange(B, device=dev) if env_ids is None else env_ids.to(dev)
        check_shape("env_ids", self.env_ids, (B,))
        hp = {}
        for k, v in (per_env or {}).items():
            if k not in GRID_KEYS:
                raise ValueError(f"per_env: {k!r} cannot vary per environment; allowed: {list(GRID_KEYS)}")
            if tuple(v.shape) != (B,):
                raise ValueError(f"per_env[{k!r}]: expected shape ({B},), got {tuple(v.shape)}")
            hp[k] = v.to(dtype=dt, device=dev)

        def value(key: str, default: float) -> float | torch.Tensor:
            return hp[key] if key in hp else default

        # the network and the objective's weights
        names = cc.features if cc.features is not None else pl.controller_features()
        self.features = FeatureSpec(tuple(names), pl.n_y, pl.n_u, tuple(pl.param_names))
        t_c = hp["T_c"].reshape(B, 1) if "T_c" in hp else cc.T_c
        self.network = RKNNNetwork(pl.n_u, self.features.n_features, cc.neurons, t_c)
        if "lam" in hp:
            self.sqrt_lam = hp["lam"].reshape(B, 1).expand(B, pl.n_u).sqrt()
        else:
            self.sqrt_lam = torch.tensor(cc.lam_values(pl.n_u), dtype=dt, device=dev).sqrt()
        kappa = value("bound_penalty", cc.bound_penalty)
        self.sqrt_bound = kappa.reshape(B, 1).sqrt() if isinstance(kappa, torch.Tensor) else kappa**0.5
        self.mu0 = hp["mu0"].clone() if "mu0" in hp else torch.full((B,), cc.lm.mu0, dtype=dt, device=dev)

        # initial weights
        lay = self.network.layout
        if theta0 is None:
            normals = counter_normal(seed, self.env_ids, 0, lay.R * lay.S + lay.S * lay.N, stream=2, dtype=dt)
            # centres around [u0; 0]: every environment's own operating input (the same in each row
            # unless the operating points differ per environment)
            offset = torch.zeros(B, self.features.n_features, dtype=dt, device=dev)
            offset[:, : pl.n_u] = pl.scale_u(self.u_ref)
            theta0 = self.network.init_weights(
                normals,
                value("sigma0", cc.sigma0),
                value("center_scale", cc.center_scale),
                value("weight_scale", cc.weight_scale),
                center_offset=offset,
            )
        theta0 = theta0.to(dtype=dt, device=dev)
        if theta0.dim() == 2 and theta0.shape[0] == 1 and B > 1:
            theta0 = theta0.expand(B, -1)
        check_shape("theta0", theta0, (B, self.network.Z))
        self.theta0 = theta0.clone()
        # a frozen offset-free prior law added to the network's step (.prior): given, or the
        # checkpoint of controller.prior
        if prior is None and cc.prior:
            prior = PriorLaw.from_checkpoint(cc.prior, pl, B, dt, dev)
        if prior is not None:
            prior.check_horizon(cc.horizon)
            prior = prior.to(B, dt, dev)
        self.prior = prior
        self.reset()

    _STATE = (
        *ControllerBase._STATE,
        "u_net",
        "theta",
        "theta_init",
        "e_hist",
        "skipped_lm",
        "u_good",
        "nonfinite_run",
        "recoveries",
        "x_ss",  # the terminal rows' Newton starts from it (controller.terminal_weight > 0; else None)
    )
    _FINITE = (*ControllerBase._FINITE, "u_net", "theta", "theta_init", "u_good")

    def _state_defaults(self) -> dict[str, Callable[[], object]]:
        # x_ss, absent from a state saved before it was kept: None, from which the Newton starts at x̂
        return {**super()._state_defaults(), "x_ss": lambda: None}

    def _state_templates(self) -> dict[str, torch.Tensor]:
        x_ss = torch.empty(self.batch, self.model.plant.n_x, dtype=self.theta.dtype, device=self.device)
        return {**super()._state_templates(), "x_ss": x_ss}

    # ---- weights: warm start and checkpoint ---------------------------------------------------
    def load_weights(self, path) -> None:
        """Warm start: Θ0 from a checkpoint (:func:`rknn_torch.checkpoint.save_controller`, e.g. a
        pretraining's ``controller.pt`` or a run's), checked against this controller's plant,
        features and neurons (``ValueError`` naming what differs); then :meth:`reset`."""
        from ..checkpoint import load_controller

        ck = load_controller(path, self.plant.name, self.features.names, self.network.layout.S, self.batch)
        if ck.get("with_prior") is not None and self.prior is None:
            raise ValueError(
                f"controller.init: checkpoint {path} holds weights adapted with a prior law added "
                f"({ck['with_prior'] or 'given in Python'}); without it they are another law: build "
                "the controller with the prior (controller.prior, or RKNNController.from_checkpoint)"
            )
        self.theta0 = ck["theta"].to(dtype=self.dtype, device=self.device).clone()
        self.reset()

    @classmethod
    def from_checkpoint(
        cls, path, plant: str | Plant | None = None, config: RKNNConfig | None = None, **kwargs
    ) -> RKNNController:
        """A controller with the checkpoint's network — its neurons S and features Ω, which a
        pretraining may have chosen (docs/pretraining.md) — and its weights as Θ0. ``plant``
        defaults to the checkpoint's (by name); every other setting comes from ``config`` (default
        :class:`RKNNConfig`) and ``kwargs`` (``batch``, ``x0``, …, as for the constructor). A plant
        other than the checkpoint's is refused (``ValueError``). Where ``lm.stall_rest_du`` is
        None and the checkpoint holds fitted weights (not a pretraining's "warm start = cold
        start"), a stall at rest keeps them (:func:`~rknn_torch.config.warm_stall_rest_du`). A
        checkpoint of a prior law (:mod:`.prior`) gives the configured network's cold start with the
        prior added (``controller.prior``); weights that were adapted with a prior (``with_prior``)
        get it back unless ``config`` names one."""
        from ..checkpoint import is_prior, read_controller, warm_equals_cold

        ck = read_controller(path)
        config = config if config is not None else RKNNConfig()
        cc = config.controller
        if is_prior(ck):  # a frozen prior law: the configured network starts cold, the prior is added
            config = dataclasses.replace(config, controller=dataclasses.replace(cc, prior=str(path)))
            return cls(plant if plant is not None else ck["plant"], config, **kwargs)
        network = {"neurons": int(ck["neurons"]), "features": list(ck["features"])}
        if ck.get("with_prior") and not cc.prior:  # weights adapted with a prior law: it comes along
            network["prior"] = ck["with_prior"]
        if not warm_equals_cold(ck):  # fitted weights: kept through a stall at rest
            rule = warm_stall_rest_du(cc.lm.stall_rest_du, cc.lm.stall_patience, cc.correction)
            network["lm"] = dataclasses.replace(cc.lm, stall_rest_du=rule)
        config = dataclasses.replace(config, controller=dataclasses.replace(cc, **network))
        ctrl = cls(plant if plant is not None else ck["plant"], config, **kwargs)
        ctrl.load_weights(path)
        return ctrl

    def save_weights(self, path, config: dict | None = None):
        """Write the current Θ as a checkpoint that :meth:`load_weights` and ``controller.init``
        read; returns the path. With a prior law, the checkpoint records it (``with_prior``: its
        path, "" for one given in Python), so that loading adds it again."""
        from ..checkpoint import save_controller

        cc = self.config.controller
        return save_controller(
            path,
            self.theta,
            self.plant.name,
            self.features.names,
            self.plant.n_u,
            cc.neurons,
            cc.T_c,
            config,
            with_prior=self.with_prior,
        )

    @property
    def with_prior(self) -> str | None:
        """The prior law's checkpoint path ("" for one given in Python), None without a prior."""
        if self.prior is None:
            return None
        return str(self.config.controller.prior or "")

    def _reset_law(self) -> None:
        """Θ = Θ0, u⁺[n−1] = u[n−1], μ = μ0, an empty error history."""
        B, dt, dev = self.batch, self.dtype, self.device
        self.u_net = self.u_prev.clone()  # u⁺[n−1], the network's own last output (clamped), scaled
        self.theta = self.theta0.clone()
        self.theta_init = self.theta.clone()  # the pattern a stalled network restarts from
        self.lm_state = LMState.new(B, self.config.controller.lm, dt, dev)
        self.lm_state.mu = self.mu0.clone()
        self.e_hist = torch.zeros(B, 3, self.plant.n_y, dtype=dt, device=dev)
        self.skipped_lm = torch.zeros(B, dtype=torch.long, device=dev)
        self.u_good = self.u_prev.clone()  # the last applied u* whose prediction was finite
        self.nonfinite_run = torch.zeros(B, dtype=torch.long, device=dev)  # consecutive non-finite F
        self.recoveries = torch.zeros(B, dtype=torch.long, device=dev)
        self.x_ss = None  # the terminal rows' steady state under the last input (warm start)
        cc = self.config.controller
        self.retarget = None  # leaving a parked set-point (.retarget), square plants only
        if Retarget.available(self.plant, cc.retarget):
            x0 = self.x_hat if self.x_hat is not None else self.x_ref
            self.retarget = Retarget(self.plant, cc.retarget, x0, self.plant.unscale_u(self.u_prev))

    def _accept(self, ok: torch.Tensor, out: LawOutput) -> None:
        self.theta = torch.where(ok.unsqueeze(-1), out.theta, self.theta)
        self.u_net = torch.where(ok.unsqueeze(-1), torch.clamp(out.u_nn, 0.0, 1.0), self.u_net)
        good = ok & torch.isfinite(out.F)
        self.u_good = torch.where(good.unsqueeze(-1), out.u, self.u_good)

    def prediction_problem(
        self,
        x_hat: torch.Tensor,
        r_ahead: torch.Tensor,
        u_prev: torch.Tensor,
        u_target: torch.Tensor | None = None,
        sqrt_target: float | torch.Tensor = 0.0,
    ) -> PredictionProblem:
        """The K-step objective of a step (eqs. 2–5) as the loop builds it: x̃[n] ``x_hat (B, n_x)``
        (physical), r[n+1..n+K] ``r_ahead (B, K, Q)`` and u[n−1] ``u_prev (B, R)`` (scaled), the
        estimator's θ̂, λ, the input-bound and terminal rows, and the retarget's rows
        (``u_target``, ``sqrt_target``) where it has them."""
        cc = self.config.controller
        return PredictionProblem(
            self.model,
            x_hat,
            self.observer.p_hat,
            r_ahead,
            u_prev,
            self.sqrt_lam,
            self.sqrt_bound,
            self.config.model.derivatives,
            input_margin=prediction_margin(cc, self.plant),
            sqrt_terminal=cc.terminal_weight**0.5,
            x_ss=self.x_ss,
            u_target=u_target,
            sqrt_target=sqrt_target,
        )

    def _law(self, ctx: StepContext) -> LawOutput:
        """The RK-NN law — pseudocode steps 2 and 5–8: features, u⁻, prediction, δu, LM, u⁺;
        u* = clip(u⁺ + δu)."""
        pl, cc = self.plant, self.config.controller
        t3 = clock()
        x_hat, r_s = ctx.x_hat, ctx.r_s
        # 2: features and u⁻
        g_out = self.model.plant.g  # the model's output map (with the disturbance estimate, if any)
        y_feat = g_out(x_hat, ctx.u_prev_phys) if cc.feature_source == "filtered" else ctx.y
        y_feat_s = pl.scale_y(y_feat)
        y_feat_s = torch.where(torch.isfinite(y_feat_s), y_feat_s, pl.scale_y(g_out(x_hat, ctx.u_prev_phys)))
        e_now = r_s[:, 0] - y_feat_s
        self.e_hist = torch.cat([e_now.unsqueeze(1), self.e_hist[:, :2]], dim=1)
        if ctx.first:  # no history yet: differences start at 0
            self.e_hist = e_now.unsqueeze(1).expand(-1, 3, -1).clone()
        u_base = self.u_net if cc.u_prev_source == "network" else self.u_prev
        p_rel = None
        prior = self.prior
        if self.features.reads_params or (prior is not None and prior.features.reads_params):
            p_rel = relative_params(pl, self.observer.p_hat)  # th_<name>: θ̂ relative to the nominal value
        c = self.features.build(u_base, y_feat_s, r_s[:, 0], self.e_hist, r_s[:, 1:], p_rel)
        g = None
        if cc.lm.jacobian == "structured":  # u⁻ and G = ∂u⁻/∂Θ in one pass (the LM's first step needs G)
            u_minus, g = self.network.control_jacobian(self.theta, c, self.config.model.derivatives)
        else:
            u_minus = self.network.control(self.theta, c)
        network = self.network
        if prior is not None:  # u⁻ = f_NN(Θ, C) + Δ_p, Δ_p frozen: the LM sees the shifted network
            d_p = prior.step(u_base, y_feat_s, r_s[:, 0], self.e_hist, r_s[:, 1:], p_rel)
            u_minus = u_minus + d_p
            network = Shifted(self.network, d_p)
        t4 = clock()
        rt, u_target, sqrt_target = self.retarget, None, 0.0
        if rt is not None:  # u_ss(r[n]): one Newton step (with an output disturbance: of r − d̂)
            r_now = pl.unscale_y(r_s[:, 0])
            d_hat = self.d_hat
            u_target = rt.track(r_now if d_hat is None else r_now - d_hat, self.observer.p_hat)
            sqrt_target = rt.row_weight(u_target)
        # 5: prediction, objective, J_m, δu
        problem = self.prediction_problem(x_hat, r_s[:, 1:], u_base, u_target, sqrt_target)
        e, jm = problem.residual_and_jacobian(u_minus)
        F = objective(e)
        active = (F > cc.lm.epsilon) & ctx.meas_used  # 5.2; δu only where the EKF used y[n]
        # no LM step on a residual built from a predict-only estimate of a missing or non-finite
        # reading; a gated (outlier) reading still adapts Θ, on the prior estimate (measured: the
        # gate fires in the first steps of a Van de Vusse set-point change, and freezing the LM
        # there destabilised the loop)
        reading_ok = ctx.reading_ok
        du = self._correction(e, jm, u_minus) if cc.correction else torch.zeros_like(u_minus)
        t5 = clock()
        # 6–8: LM and u⁺
        res = lm_update(
            network,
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
        if problem.has_terminal_rows:  # the next step's Newton starts where this one's ended
            x_ss, ok = problem.steady(res.u)
            self.x_ss = torch.where(ok.unsqueeze(-1), x_ss, x_hat if self.x_ss is None else self.x_ss)
        if cc.correction and cc.correction_order == "post":
            e2, jm2 = problem.residual_and_jacobian(res.u)
            du = self._correction(e2, jm2, res.u)
        du = torch.where(active.unsqueeze(-1), du, torch.zeros_like(du))
        self.skipped_lm += (~active).long()
        theta, recover = self._restart_stalled(
            res.theta, c, (F > cc.lm.epsilon) & reading_ok, torch.isfinite(F), du
        )
        u_star, u_nn = torch.clamp(res.u + du, 0.0, 1.0), res.u
        if recover is not None:  # back to the last input with a finite prediction (module docstring)
            back = recover.unsqueeze(-1)
            u_star, u_nn = torch.where(back, self.u_good, u_star), torch.where(back, self.u_good, u_nn)
            du = torch.where(back, torch.zeros_like(du), du)
        if rt is not None:  # parked: jump to u_ss, the network restarted there (.retarget)
            y_model = y_feat if cc.feature_source == "filtered" else g_out(x_hat, ctx.u_prev_phys)
            jump = rt.decide(pl.unscale_y(r_s[:, 0]), y_model, u_star)
            theta = self._restart_where(jump, theta, torch.cat([u_target, c[:, pl.n_u :]], dim=1))
            j = jump.unsqueeze(-1)
            u_star, u_nn = torch.where(j, u_target, u_star), torch.where(j, u_target, u_nn)
            du = torch.where(j, torch.zeros_like(du), du)
        return LawOutput(
            u=u_star,
            u_nn=u_nn,
            du=du,
            F=F,
            theta=theta,
            caught=~torch.isfinite(F),
            mu=self.lm_state.mu.clone(),
            times={"control_law": (t4 - t3) * 1e3, "prediction": (t5 - t4) * 1e3, "lm": (t6 - t5) * 1e3},
        )

    def _correction(self, e: torch.Tensor, jm: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """δu at ``u (B, R)``: inside the input box (``correction_bounds="project"``, see
        :func:`~.objective.bounded_correction`) or the paper's unconstrained step (``"clip"``)."""
        cc = self.config.controller
        if cc.correction_bounds == "project":
            return bounded_correction(e, jm, u, cc.correction_reg)
        return correction(e, jm, cc.correction_reg)

    def _restart_stalled(
        self,
        theta: torch.Tensor,
        c: torch.Tensor,
        active: torch.Tensor,
        finite: torch.Tensor,
        du: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Re-initialise the networks that cannot go on; returns the weights to keep and the
        environments recovering from a non-finite objective (None when recovery is off). ``du (B, R)``
        is this step's applied correction δu.

        Three decisions (the paper is silent; docs/reliability.md):

        - **Stall** (found by a 100 000-step soak): an environment's network can end where the LM
          cannot move it — its features far from every centre (ψ ≈ 0, so ∂u/∂Θ ≈ 0) or its weights
          wrecked by one huge near-Gauss–Newton step — and then every LM step is rejected and μ sits
          at ``mu_max`` for good: the network holds u[n−1] and δu alone controls. After
          ``lm.stall_patience`` consecutive steps at ``mu_max`` (counting only steps on which the LM
          ran, ``active``) the environment restarts with Θ0's widths and centre pattern, the centres
          moved so that their mean is today's features C[n], and W = 0 (:meth:`_restart_where`: the
          restarted network holds u[n−1], so the control stays continuous), μ = μ0, ν = 2; counted as
          ``lm_resets``.
        - **Stall at rest** (``lm.stall_rest_du`` > 0: by default for a warm start from fitted
          weights, not for a cold start): a loop at rest stalls too —
          with nothing left to improve every LM step is rejected — and there the network is not
          broken: it is what holds the input. Where max |δu| over the whole stall run stayed
          ≤ ``lm.stall_rest_du`` (δu did no control, so the network did), Θ is kept and only μ = μ0,
          ν = 2 restart; counted as ``lm_rest_stalls``. A network that cannot move and is held up by
          δu has |δu| of the input's offset (u⁺ holds its own last output), so it still restarts;
          one at rest by chance stalls again once the set-point moves, and restarts then (so does
          one stuck while its input sits at a bound, where the projected δu is 0). μ = μ0 as after
          any stall: at rest it climbs back to ``mu_max`` within a few rejected steps, so the reset
          matters only where the set-point moves soon after, and there the LM can adapt at once.
          Measured: stall runs at rest have |δu| of 4e-12 to 2e-9 on the reactor
          (docs/pretraining.md) and 1e-17 to 2e-14 on the three tanks; a stuck three-tank network
          in its transient 5e-5 (``tests/test_faults.py``). A retarget jump on the step of a stall
          at rest restarts the network all the same (it is counted in both).
        - **Non-finite objective**: where the K-step prediction itself is non-finite the LM cannot
          run (no step, μ unchanged), so a stall never shows; an input that made the prediction
          diverge would be held for good. After ``lm.nonfinite_patience`` consecutive non-finite
          objectives the environment goes back to the last input it applied with a finite
          prediction (``u_good``), and its network restarts there as above; counted as
          ``recoveries`` (and each step as ``nonfinite_steps``).

        No host sync: all are ``where`` over the batch, so the step stays sync-free
        (``tests/test_controller.py`` checks that it reads no value back).
        """
        lm, st = self.config.controller.lm, self.lm_state
        if lm.stall_patience <= 0 and lm.nonfinite_patience <= 0:
            return theta, None
        restart = torch.zeros_like(active)
        if lm.stall_patience > 0:
            pinned = st.mu >= lm.mu_max
            run = torch.where(pinned, st.stall_run + 1, torch.zeros_like(st.stall_run))
            st.stall_run = torch.where(active, run, st.stall_run)
            stall = st.stall_run >= lm.stall_patience
            st.stall_run = torch.where(stall, torch.zeros_like(st.stall_run), st.stall_run)
            if self._rest_stalls_on:
                du_max = torch.where(pinned, torch.maximum(st.stall_du, du.abs().amax(-1)), 0.0)
                st.stall_du = torch.where(active, du_max, st.stall_du)
                rest = stall & (st.stall_du <= lm.stall_rest_du)
                st.stall_du = torch.where(stall, torch.zeros_like(st.stall_du), st.stall_du)
                self._reset_damping(rest)
                st.rest_stalls += rest.long()
                stall = stall & ~rest
            st.resets += stall.long()
            restart = stall
        recover = None
        if lm.nonfinite_patience > 0:
            self.nonfinite_run = torch.where(
                finite, torch.zeros_like(self.nonfinite_run), self.nonfinite_run + 1
            )
            recover = self.nonfinite_run >= lm.nonfinite_patience
            self.nonfinite_run = torch.where(
                recover, torch.zeros_like(self.nonfinite_run), self.nonfinite_run
            )
            self.recoveries += recover.long()
            R = self.plant.n_u
            c = torch.where(recover.unsqueeze(-1), torch.cat([self.u_good, c[:, R:]], dim=1), c)
            restart = restart | recover
        return self._restart_where(restart, theta, c), recover

    def _restart_where(self, restart: torch.Tensor, theta: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Θ with the environments ``restart (B,)`` re-initialised: Θ0's widths, the centres moved
        so that their mean is the features ``c (B, N)``, and W = 0, so the network then holds the u
        in ``c`` and the control stays continuous; μ = μ0, ν = 2 there.

        Decision: W = 0 even where Θ0's is not (a warm start, ``controller.init``, or
        ``controller.weight_scale`` > 0). Θ0's output weights belong to Θ0's centres: with the
        centres moved they are another law, whose step at rest is not 0, and a stall is what a loop
        at rest ends in (every LM step is rejected when there is nothing to improve, so μ climbs to
        ``mu_max``). Measured on the three tanks: a warm-started network restarted with its own W
        knocked a level that had rested for over 200 steps off by 5.8e-3 m (docs/decisions.md)."""
        lay = self.network.layout
        w0, rho0, raw0 = lay.blocks(self.theta_init)
        rho0 = rho0.reshape(-1, lay.S, lay.N)
        rho = rho0 - rho0.mean(1, keepdim=True) + c.unsqueeze(1)
        fresh = torch.cat([torch.zeros_like(w0), rho.reshape(-1, lay.S * lay.N), raw0], 1)
        self._reset_damping(restart)
        return torch.where(restart.unsqueeze(-1), fresh, theta)

    def _reset_damping(self, where: torch.Tensor) -> None:
        """μ = μ0 and ν = 2 in the environments ``where (B,)`` (a restart, or a stall at rest)."""
        st = self.lm_state
        st.mu = torch.where(where, self.mu0, st.mu)
        st.nu = torch.where(where, torch.full_like(st.nu, 2.0), st.nu)

    # ---- bookkeeping -------------------------------------------------------------------------
    @property
    def _rest_stalls_on(self) -> bool:
        """``lm.stall_rest_du`` on (validation refuses it without the stall restart)."""
        return self.config.controller.lm.stall_rest_du > 0

    @property
    def _lm_state_names(self) -> tuple[str, ...]:
        return (*_LM_STATE, "stall_du", "rest_stalls") if self._rest_stalls_on else _LM_STATE

    def counters(self) -> dict[str, torch.Tensor]:
        """Per-environment fault and event counters ``(B,)``."""
        return {
            **super().counters(),
            "lm_rejected": self.lm_state.rejected.clone(),
            "lm_nonfinite": self.lm_state.nonfinite.clone(),
            "lm_resets": self.lm_state.resets.clone(),
            **({"lm_rest_stalls": self.lm_state.rest_stalls.clone()} if self._rest_stalls_on else {}),
            "lm_skipped": self.skipped_lm.clone(),
            "recoveries": self.recoveries.clone(),
            **({"retargets": self.retarget.count.clone()} if self.retarget is not None else {}),
        }

    def state_dict(self) -> dict:
        """Everything the next step depends on: the observer, Θ, μ, u[n−1], the error history,
        the step counter and the counters (tensors cloned)."""
        out = super().state_dict()
        out["lm_state"] = {a: getattr(self.lm_state, a).clone() for a in self._lm_state_names}
        if self.retarget is not None:
            out["retarget"] = self.retarget.state_dict()
        return out

    def _load_state(self, state: dict) -> None:
        if "lm_state" not in state:
            raise ValueError("controller state: no 'lm_state' section")
        super()._load_state(state)
        load_attrs(self.lm_state, state["lm_state"], self._lm_state_names, "controller.lm_state")
        if self.retarget is not None:
            if "retarget" not in state:
                raise ValueError("controller state: no 'retarget' section")
            self.retarget.load_state_dict(state["retarget"])

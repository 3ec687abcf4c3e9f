"""Plain dataclasses for every setting of the controller and the simulation: the one source of defaults.

The controller (:class:`~rknn_torch.control.RKNNController`), the baselines and the simulation
harness take these; the Hydra layer (:mod:`rknn_torch.app`) registers the same classes as its
structured schema, so ``conf/`` holds only what differs from the values here. ``None`` for a
per-plant value means "the plant's default" (documented per field).

Each class checks itself (:meth:`validate`), against a plant where a value depends on it, and
raises :class:`ConfigError` naming the full key, the constraint and the value — one place for
every range check, whether the object came from Python or from a YAML file.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .plants.base import Plant


class ConfigError(ValueError):
    """A configuration value out of range; the message names the key and the constraint."""


def require(ok: bool, key: str, constraint: str, value: Any) -> None:
    """Raise :class:`ConfigError` ``"<key>: must be <constraint>, got <value>"`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{key}: must be {constraint}, got {value!r}")


def _one_of(value: Any, key: str, choices: Sequence[str]) -> None:
    require(value in choices, key, " or ".join(repr(c) for c in choices), value)


def per_input(value: float | Sequence[float] | None, n: int, key: str, default: float) -> list[float]:
    """A per-input setting as ``n`` floats: a scalar applies to every input, ``None`` → ``default``."""
    if value is None:
        return [default] * n
    if isinstance(value, int | float):
        return [float(value)] * n
    scalar = isinstance(value, str) or not isinstance(value, Iterable)  # '1e-2' is a number too
    try:
        vals = [float(v) for v in ([value] if scalar else value)]
    except (TypeError, ValueError):
        raise ConfigError(
            f"{key}: must be a number or a list of {n} numbers (one per input), got {value!r}"
        ) from None
    if scalar:
        return [vals[0]] * n
    require(len(vals) == n, key, f"a number or a list of {n} values (one per input)", list(value))
    return vals


WARM_STALL_REST_DU = 1e-6
"""``lm.stall_rest_du`` of a warm start when the setting is null: between the largest max |δu|
(scaled) measured over a stall run at rest (2e-9, the reactor) and the smallest over a stall of a
network the LM cannot move (4.9e-6, the three tanks; docs/pretraining.md, "A restart at rest")."""


def warm_stall_rest_du(stall_rest_du: float | None, stall_patience: int, correction: bool) -> float:
    """``lm.stall_rest_du`` in force for a controller that starts from a fitted checkpoint: the
    setting where given, else :data:`WARM_STALL_REST_DU` — or 0 where the rule cannot apply (δu
    off, or no stall restart: ``stall_patience`` 0)."""
    if stall_rest_du is not None:
        return stall_rest_du
    return WARM_STALL_REST_DU if correction and stall_patience > 0 else 0.0


@dataclass
class LMConfig:
    """Levenberg–Marquardt adaptation of Θ (eqs. 69–70; :mod:`rknn_torch.control.lm` says why each
    default is what it is)."""

    mu0: float = 1e-2
    mu_min: float = 1e-8
    mu_max: float = 1e8
    iterations: int = 1  # LM iterations per sampling step (the paper: one adaptation per step)
    accept_ratio: float = 1e-4  # gain ratio above which a step is accepted
    epsilon: float = 0.0  # ε of step 5.2: no adaptation where F ≤ ε
    jacobian: str = "structured"  # "structured" (J = J_m G, R × R solve) or "full" (torch.func, Z × Z)
    damping: str = "relative"  # μ·trace(JᵀJ)/Z ("relative") or μ ("absolute")
    damping_floor: float = 1e-6  # relative damping: μ·(trace(JᵀJ)/Z + damping_floor)
    max_step: float = 1.0  # cap on ‖ΔΘ‖, scaled units (0 = none)
    # re-initialise an environment's network after μ has sat at mu_max for this many steps (0 = never)
    stall_patience: int = 200
    # a stall over which max |δu| (scaled) stayed ≤ this is a loop at rest: Θ is kept and only μ, ν
    # restart (counted in lm_rest_stalls); 0 = every stall restarts the network (rknn_controller).
    # None: WARM_STALL_REST_DU for a controller that starts from a fitted checkpoint
    # (controller.init, RKNNController.from_checkpoint; with δu and the stall restart on), else 0
    stall_rest_du: float | None = None
    # recover an environment whose objective has been non-finite this many steps in a row: back to its
    # last input with a finite prediction, the network restarted there (0 = never)
    nonfinite_patience: int = 3

    def validate(self, prefix: str = "controller.lm") -> None:
        require(self.mu_min > 0, f"{prefix}.mu_min", "> 0", self.mu_min)
        require(
            self.mu_min <= self.mu_max,
            f"{prefix}.mu_min",
            f"≤ {prefix}.mu_max = {self.mu_max} (lower bound above upper)",
            self.mu_min,
        )
        require(
            self.mu_min <= self.mu0 <= self.mu_max,
            f"{prefix}.mu0",
            f"within [mu_min, mu_max] = [{self.mu_min}, {self.mu_max}]",
            self.mu0,
        )
        require(self.iterations >= 1, f"{prefix}.iterations", "≥ 1", self.iterations)
        require(self.epsilon >= 0, f"{prefix}.epsilon", "≥ 0", self.epsilon)
        require(self.max_step >= 0, f"{prefix}.max_step", "≥ 0 (0 = no cap)", self.max_step)
        require(self.damping_floor >= 0, f"{prefix}.damping_floor", "≥ 0", self.damping_floor)
        require(0 <= self.accept_ratio < 1, f"{prefix}.accept_ratio", "in [0, 1)", self.accept_ratio)
        require(self.stall_patience >= 0, f"{prefix}.stall_patience", "≥ 0 (0 = never)", self.stall_patience)
        require(
            self.stall_rest_du is None or self.stall_rest_du >= 0,
            f"{prefix}.stall_rest_du",
            "≥ 0 (0 = off) or null",
            self.stall_rest_du,
        )
        require(
            self.stall_patience > 0 or not self.stall_rest_du,
            f"{prefix}.stall_rest_du",
            f"0 when {prefix}.stall_patience = 0 (no stall is ever found)",
            self.stall_rest_du,
        )
        require(
            self.nonfinite_patience >= 0,
            f"{prefix}.nonfinite_patience",
            "≥ 0 (0 = never)",
            self.nonfinite_patience,
        )
        _one_of(self.jacobian, f"{prefix}.jacobian", ("structured", "full"))
        _one_of(self.damping, f"{prefix}.damping", ("relative", "absolute"))


@dataclass
class RetargetConfig:
    """Leaving a parked set-point (:mod:`rknn_torch.control.retarget`; docs/robustness.md).

    The K-step objective is local: on a plant whose steady-state map folds (the Van de Vusse
    reactor: two dilution rates give one C_B) or whose short-horizon response is inverse, it has
    minima with an output off its set-point, often with an input at a bound, where δu and the LM
    stop. An environment is *parked* there when, with its reference unchanged, an output stays more
    than ``tol`` off it and the error has not fallen by a tenth over ``patience`` steps while the
    applied input is more than ``distance`` (scaled) from the model's steady-state input for the
    reference. It then jumps to that input (the network restarted there) and adds the rows
    √weight·(u − u_ss) to its objective until every output is within ``tol``."""

    # steps of a window without progress before the jump (0 = never); null → the plant's
    # retarget_patience (Van de Vusse 3, the others 0: rknn_torch/control/retarget.py says why)
    patience: int | None = None
    tol: float = 0.01  # an output further than this fraction of its reference off it is "off"
    distance: float = 0.05  # the applied input this far (scaled, max over inputs) from u_ss
    weight: float = 1000.0  # w of the rows √w·(u − u_ss) while recovering (scaled units)

    def validate(self, prefix: str = "controller.retarget") -> None:
        require(
            self.patience is None or self.patience >= 0,
            f"{prefix}.patience",
            "≥ 0 (0 = never) or null",
            self.patience,
        )
        require(self.tol > 0, f"{prefix}.tol", "> 0", self.tol)
        require(self.distance >= 0, f"{prefix}.distance", "≥ 0", self.distance)
        require(self.weight >= 0, f"{prefix}.weight", "≥ 0", self.weight)


@dataclass
class ControllerConfig:
    """The RK-NN controller, its LM adaptation and the δu correction (paper sections 2.2, 4)."""

    horizon: int = 5  # K, prediction horizon (paper: 5)
    neurons: int = 2  # S, RBF neurons (paper: 2)
    T_c: float = 1.0  # controller RK step (u scaled to [0, 1])
    # λ_r on scaled u: one value for every input or one per input; None → 0.01 for every input
    lam: Any = None
    bound_penalty: float = 100.0  # κ: penalty on scaled inputs outside [0, 1] (0 = eq. 2 exactly)
    features: list[str] | None = None  # Ω[n] names; None → the plant's list (Plant.features)
    preview: bool = (
        True  # True: r[n+1..n+K] known ahead (eq. 2 as written); False: r[n] held over the horizon
    )
    u_prev_source: str = "network"  # u[n−1] in C[n] and Δu: "network" u⁺[n−1] or "applied" u*[n−1]
    feature_source: str = "filtered"  # y in Ω: "filtered" g(x̃[n]) or "measured" y[n]
    sigma0: float = 4.0  # initial RBF width (scaled units); chosen by a sweep (docs/defaults.md)
    center_scale: float = 0.5  # initial centres: offset + center_scale · N(0, 1)
    weight_scale: float = 0.0  # initial output weights: weight_scale · N(0, 1)
    correction: bool = True  # add δu (eqs. 10–13)
    correction_reg: float = 1e-8  # relative regularisation of J_mᵀJ_m
    correction_order: str = "paper"  # "paper": δu at u⁻ added to u⁺; "post": δu at u⁺
    # "project": δu minimises the linearised objective inside the input box (saturated inputs held at
    # their bounds, the others re-optimised); "clip": the paper's unconstrained δu, clipped with u*
    correction_bounds: str = "project"
    # m ≥ 0: the model predicts with u clamped to [−m, 1 + m] (scaled; 0: with what the plant gets),
    # the bound rows still seeing the unclamped u; inf: the paper's unclamped prediction; null: the
    # plant's prediction_margin (Van de Vusse 0.05, the others unclamped). Measured on the stress study
    # (docs/robustness.md): 0.05 removes the reactor's non-finite predictions; 0 costs the CSTR 26.5 points
    prediction_margin: float | None = None
    # w of the terminal rows √w·(r − y_ss(u)): the error of the steady state the held input leads to
    # (the model's; Newton, warm-started), which the K-step horizon alone does not see (0 = the paper's eq. 2)
    terminal_weight: float = 0.0
    init: str | None = None  # checkpoint to warm-start Θ from (None = cold start)
    # checkpoint of a frozen offset-free prior law added to the network's step, the network itself
    # starting cold (rknn_torch/control/prior.py; a pretraining with pretrain.prior=true writes one,
    # and controller.init of it sets this). None: no prior
    prior: str | None = None
    lm: LMConfig = field(default_factory=LMConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)

    def lam_values(self, n_u: int, prefix: str = "controller") -> list[float]:
        """λ per input (``n_u`` floats)."""
        return per_input(self.lam, n_u, f"{prefix}.lam", 1e-2)

    def validate(self, plant: Plant | None = None, prefix: str = "controller") -> None:
        # K = 1: the one-step prediction ŷ[n+1] hardly depends on u[n] (on a non-minimum-phase plant
        # it even answers the wrong way): δu and the LM step are then huge (measured on the Van de
        # Vusse reactor: a first δu of +100 1/h, and a 3 % offset on its staircase)
        require(
            self.horizon >= 2, f"{prefix}.horizon", "≥ 2 (K: a one-step horizon cannot steer)", self.horizon
        )
        require(self.neurons >= 1, f"{prefix}.neurons", "≥ 1 (S)", self.neurons)
        require(self.sigma0 > 1e-3, f"{prefix}.sigma0", "> σ_min = 1e-3 (σ₀ > 0)", self.sigma0)
        require(self.T_c > 0, f"{prefix}.T_c", "> 0", self.T_c)
        require(self.center_scale >= 0, f"{prefix}.center_scale", "≥ 0", self.center_scale)
        require(self.weight_scale >= 0, f"{prefix}.weight_scale", "≥ 0", self.weight_scale)
        require(self.bound_penalty >= 0, f"{prefix}.bound_penalty", "≥ 0", self.bound_penalty)
        require(self.correction_reg >= 0, f"{prefix}.correction_reg", "≥ 0", self.correction_reg)
        require(self.terminal_weight >= 0, f"{prefix}.terminal_weight", "≥ 0", self.terminal_weight)
        require(
            self.prediction_margin is None or self.prediction_margin >= 0,
            f"{prefix}.prediction_margin",
            "≥ 0 or null",
            self.prediction_margin,
        )
        _one_of(self.feature_source, f"{prefix}.feature_source", ("filtered", "measured"))
        _one_of(self.u_prev_source, f"{prefix}.u_prev_source", ("network", "applied"))
        _one_of(self.correction_order, f"{prefix}.correction_order", ("paper", "post"))
        _one_of(self.correction_bounds, f"{prefix}.correction_bounds", ("project", "clip"))
        self.lm.validate(f"{prefix}.lm")
        require(
            self.correction or not self.lm.stall_rest_du,
            f"{prefix}.lm.stall_rest_du",
            f"0 when {prefix}.correction is off (without δu a loop at rest cannot be told from a "
            "network the LM cannot move)",
            self.lm.stall_rest_du,
        )
        self.retarget.validate(f"{prefix}.retarget")
        if plant is None:
            return
        lam = self.lam_values(plant.n_u, prefix)
        require(all(v >= 0 for v in lam), f"{prefix}.lam", "≥ 0", self.lam)
        from .control.features import FeatureSpec

        names = self.features if self.features is not None else plant.controller_features()
        try:
            spec = FeatureSpec(tuple(names), plant.n_y, plant.n_u, tuple(plant.param_names))
        except ValueError as err:
            raise ConfigError(f"{prefix}.features: {err}") from None
        if spec.preview_steps > self.horizon:  # pe<q>_<k> reads r[n+k] of the horizon
            raise ConfigError(
                f"{prefix}.features: {list(names)} preview {spec.preview_steps} steps, "
                f"beyond the horizon {prefix}.horizon = {self.horizon}"
            )


@dataclass
class EKFConfig:
    """RK-EKF settings (physical units). None → defaults relative to the plant's operating point."""

    q_std: list[float] | None = None  # process noise σ per state, per sampling period
    r_std: list[float] | None = None  # measurement noise σ per output; None → the case's noise (floored)
    r_floor: float = 1e-3  # measurement σ floor, as a fraction of the plant's y_scale
    p0_std: list[float] | None = None  # initial σ per state
    x0_error: list[float] | None = None  # initial estimate − true state
    gate: float | None = 30.0  # innovation gate on the NIS (outlier rejection); None = off
    gate_patience: int = 5  # accept anyway after this many consecutive gated samples
    # offset-free estimation: "output" adds a constant disturbance per output to the model
    # (y = g(x) + d, estimated with x: rknn_torch/estimation/disturbance.py); "none" = the paper's model
    disturbance: str = "none"
    # the disturbance's random walk σ per sampling period, as a fraction of each output's y_scale.
    # Measured (docs/robustness.md): 1e-2 lets d absorb the noise of the three-tank noise case
    # (worst steady-state error 26.6 %); 1e-4 is too slow to cancel a 10 % drift in 600 steps
    disturbance_std: float = 1e-3

    def validate(self, plant: Plant | None = None, prefix: str = "ekf") -> None:
        require(self.r_floor >= 0, f"{prefix}.r_floor", "≥ 0", self.r_floor)
        require(
            self.gate is None or self.gate > 0, f"{prefix}.gate", "> 0 (a NIS threshold) or null", self.gate
        )
        require(self.gate_patience >= 1, f"{prefix}.gate_patience", "≥ 1", self.gate_patience)
        _one_of(self.disturbance, f"{prefix}.disturbance", ("none", "output"))
        require(self.disturbance_std > 0, f"{prefix}.disturbance_std", "> 0", self.disturbance_std)
        if plant is None:
            return
        for key in ("q_std", "r_std", "p0_std", "x0_error"):
            v = getattr(self, key)
            if v is None:
                continue
            n = plant.n_y if key == "r_std" else plant.n_x
            require(len(v) == n, f"{prefix}.{key}", f"{n} values", v)
            if key == "r_std":  # R must be positive definite: a noiseless sensor has no σ of 0
                require(all(s > 0 for s in v), f"{prefix}.{key}", "> 0 (R must be positive definite)", v)
            elif key != "x0_error":
                require(all(s >= 0 for s in v), f"{prefix}.{key}", "≥ 0", v)


@dataclass
class EstimatorConfig:
    """RK parameter estimator (eqs. 37–44)."""

    params: list[str] | None = None  # names; None → the case's list
    gain: float = 1.0  # step gain γ, 0 < γ ≤ 1
    min_curvature: float = 1e-10  # floor on the eigenvalues of J_sᵀJ_s (normalised units)

    def validate(self, plant: Plant | None = None, prefix: str = "estimator") -> None:
        require(0 < self.gain <= 1, f"{prefix}.gain", "in (0, 1]", self.gain)
        require(self.min_curvature > 0, f"{prefix}.min_curvature", "> 0", self.min_curvature)
        if plant is not None and self.params is not None:
            for name in self.params:
                require(
                    name in plant.estimable,
                    f"{prefix}.params",
                    f"estimable parameters of {plant.name} {list(plant.estimable)} (unknown parameter name)",
                    name,
                )


@dataclass
class ModelConfig:
    """The RK model used for prediction, the EKF and the estimator (the paper: one RK4 step per T_s)."""

    # RK steps per sampling period; None → the plant's ``model_substeps``: the fewest that keep
    # one model step stable over the whole input box and the plant's reachable states
    substeps: int | None = None
    tableau: str = "rk4"
    # Jacobians A, ∂x̂/∂θ, J_m and G = ∂u/∂Θ: "analytic" (the paper's RK sensitivity recursions,
    # hand-derived partials) or "autograd" (torch.func: the tests' reference, slower)
    derivatives: str = "analytic"

    def validate(self, plant: Plant | None = None, prefix: str = "model") -> None:
        from .autodiff import METHODS
        from .integrators import TABLEAUX

        require(
            self.substeps is None or self.substeps >= 1, f"{prefix}.substeps", "≥ 1 or null", self.substeps
        )
        require(self.tableau in TABLEAUX, f"{prefix}.tableau", f"one of {sorted(TABLEAUX)}", self.tableau)
        _one_of(self.derivatives, f"{prefix}.derivatives", METHODS)


def prediction_margin(controller: ControllerConfig, plant: Plant) -> float | None:
    """The margin m the K-step prediction clamps the scaled input to, [−m, 1 + m], or None for
    the unclamped prediction: ``controller.prediction_margin``, or the plant's own choice when that
    is null; ``inf`` asks for the unclamped prediction on any plant."""
    m = controller.prediction_margin if controller.prediction_margin is not None else plant.prediction_margin
    return None if m is None or math.isinf(m) else float(m)


def model_substeps(model: ModelConfig, plant: Plant) -> int:
    """The model's RK steps per sampling period: ``model.substeps`` or the plant's own choice."""
    return int(model.substeps if model.substeps is not None else plant.model_substeps)


@dataclass
class RKNNConfig:
    """Everything the RK-NN controller needs: the network and its adaptation, the RK-EKF, the
    parameter estimator and the RK model they share."""

    controller: ControllerConfig = field(default_factory=ControllerConfig)
    ekf: EKFConfig = field(default_factory=EKFConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    model: ModelConfig = field(default_factory=ModelConfig)

    def validate(self, plant: Plant | None = None) -> None:
        self.controller.validate(plant)
        self.ekf.validate(plant)
        self.estimator.validate(plant)
        self.model.validate(plant)


@dataclass
class SimConfig:
    """The simulated true plant."""

    substeps: int = 10  # RK4 steps per sampling period (within 3e-7 of solve_ivp at rtol 1e-10)
    exact_flows: bool = True  # three tanks: the paper's exact sqrt in the truth

    def validate(self, prefix: str = "sim") -> None:
        require(self.substeps >= 1, f"{prefix}.substeps", "≥ 1", self.substeps)


DTYPES = ("float64", "float32")
"""The floating-point types every module supports (float64 is the default)."""


def resolve_dtype(dtype: Any, key: str = "dtype"):
    """``"float64"``/``"float32"`` or a torch dtype → the torch dtype; :class:`ConfigError` otherwise."""
    import torch

    table = {"float64": torch.float64, "float32": torch.float32}
    if isinstance(dtype, torch.dtype) and dtype in table.values():
        return dtype
    require(dtype in table, key, "'float64' or 'float32'", dtype)
    return table[dtype]

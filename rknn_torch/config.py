"""Plain dataclasses for every setting of a run.

They are the single schema: the closed loop takes them, and the Hydra layer registers them in a
ConfigStore so that a typo or a wrong type in ``conf/`` fails with the full key. ``None`` for a
per-plant value means "the plant's default" (documented per field).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .control.lm import LMConfig


@dataclass
class ControllerConfig:
    """The RK-NN controller, its LM adaptation and the δu correction (paper sections 2.2, 4)."""

    horizon: int = 5  # K, prediction horizon (paper: 5)
    neurons: int = 2  # S, RBF neurons (paper: 2)
    T_c: float = 1.0  # controller RK step (u scaled to [0, 1])
    lam: list[float] | None = None  # λ_r per input (scaled u); None → 0.01 for every input
    bound_penalty: float = 100.0  # κ: penalty on scaled inputs outside [0, 1] (0 = eq. 2 exactly)
    features: list[str] | None = None  # Ω[n] names; None → the paper's list for the plant
    preview: bool = False  # True: r[n+1..n+K] known ahead (eq. 2 literally); False: r[n] held
    u_prev_source: str = "network"  # u[n−1] in C[n] and Δu: "network" u⁺[n−1] or "applied" u*[n−1]
    feature_source: str = "filtered"  # y in Ω: "filtered" g(x̃[n]) or "measured" y[n]
    sigma0: float = 4.0  # initial RBF width (scaled units); chosen by the sweep in the README
    center_scale: float = 0.5  # initial centres: offset + center_scale · N(0, 1)
    weight_scale: float = 0.0  # initial output weights: weight_scale · N(0, 1)
    correction: bool = True  # add δu (eqs. 10–13)
    correction_reg: float = 1e-8  # relative regularisation of J_mᵀJ_m
    correction_order: str = "paper"  # "paper": δu at u⁻ added to u⁺; "post": δu at u⁺
    init: str | None = None  # checkpoint to warm-start Θ from (None = cold start)
    lm: LMConfig = field(default_factory=LMConfig)


@dataclass
class EKFConfig:
    """RK-EKF settings (physical units). None → plant-relative defaults (see ``loop.py``)."""

    q_std: list[float] | None = None  # process noise σ per state, per sampling period
    r_std: list[float] | None = None  # measurement noise σ per output; None → case noise (floored)
    r_floor: float = 1e-3  # measurement σ floor, as a fraction of the plant's y_scale
    p0_std: list[float] | None = None  # initial σ per state
    x0_error: list[float] | None = None  # initial estimate − true state
    gate: float | None = 30.0  # innovation gate on the NIS (outlier rejection); None = off
    gate_patience: int = 5  # accept anyway after this many consecutive gated samples


@dataclass
class EstimatorConfig:
    """RK parameter estimator (eqs. 37–44)."""

    params: list[str] | None = None  # names; None → the case's list
    gain: float = 1.0  # step gain γ, 0 < γ ≤ 1
    min_curvature: float = 1e-10  # floor on the eigenvalues of J_sᵀJ_s (normalised units)


@dataclass
class ModelConfig:
    """The RK model used for prediction, the EKF and the estimator (paper: one RK4 step per T_s)."""

    substeps: int = 1  # RK steps per sampling period
    tableau: str = "rk4"
    # Jacobians A, ∂x̂/∂θ, J_m and G = ∂u/∂Θ: "analytic" (the paper's RK sensitivity recursions,
    # hand-derived partials) or "autograd" (torch.func: the tests' reference, slower)
    derivatives: str = "analytic"


@dataclass
class SimConfig:
    """The simulated true plant."""

    substeps: int = 10
    exact_flows: bool = True  # three tanks: the paper's exact sqrt in the truth


@dataclass
class LoopConfig:
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    ekf: EKFConfig = field(default_factory=EKFConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    faults: list = field(default_factory=list)  # rknn_torch.faults.Fault (or dicts of its fields)
    seed: int = 0
    batch: int = 1
    dtype: str = "float64"
    device: str = "cpu"

"""RK parameter estimator (rknn_torch.estimation.param_estimator, paper eqs. 37–44).

Two kinds of evidence:
* exact references on a linear plant whose RK4 step x⁺ = Φ x + Γ (k ∘ u) is written out in numpy:
  one Gauss–Newton step of eq. (37) recovers the true k exactly, the floor, gain, clipping and
  weighting follow their documented formulas;
* tracking of the paper's time-varying parameters (sections 5.1.3 and 5.2.3) in a loop with the
  RK-EKF, against the truth simulated by PlantSimulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import factorial

import numpy as np
import pytest
import torch

from rknn_torch.estimation import RKEKF, RKParameterEstimator
from rknn_torch.model import RKModel
from rknn_torch.plants import ThreeTank, VanDeVusse
from rknn_torch.plants.base import Plant, Signal
from rknn_torch.sim.simulator import PlantSimulator

DT = torch.float64

# ---- a linear test plant: dx/dt = M x + N (k ∘ u), y = C x (not registered in PLANTS) ------------
M_LIN = np.array([[-0.5, 0.2, 0.0], [0.1, -0.3, 0.1], [0.0, 0.2, -0.4]])
N_LIN = np.array([[1.0, 0.0], [0.0, 0.5], [0.2, 0.1]])


@dataclass(frozen=True)
class GainParams:
    k1: float = 1.0  # –, gain of input 1
    k2: float = 1.0  # –, gain of input 2
    c: float = 0.0  # –, not estimable


class GainPlant(Plant):
    name = "gain_test"
    states = (Signal("x1", "-"), Signal("x2", "-"), Signal("x3", "-"))
    inputs = (Signal("u1", "-"), Signal("u2", "-"))
    outputs = (Signal("y1", "-"), Signal("y2", "-"))
    params = (Signal("k1", "-"), Signal("k2", "-"), Signal("c", "-"))
    nominal = GainParams()
    estimable = ("k1", "k2")
    param_bounds = {"k1": (0.1, 10.0), "k2": (0.1, 10.0)}
    u_min = (-10.0, -10.0)
    u_max = (10.0, 10.0)
    x_min = (None, None, None)
    x_max = (None, None, None)
    T_s = 0.5
    time_unit = "s"
    y_offset = (0.0, 0.0)
    y_scale = (1.0, 1.0)
    x0 = (0.0, 0.0, 0.0)
    u0 = (0.0, 0.0)

    def f(self, x, u, p):
        m = torch.as_tensor(M_LIN, dtype=x.dtype)
        n = torch.as_tensor(N_LIN, dtype=x.dtype)
        return x @ m.T + (p[:, 0:2] * u) @ n.T

    def g(self, x, u):
        return x[:, 0:2]


H_LIN = GainPlant.T_s
PHI = sum(np.linalg.matrix_power(H_LIN * M_LIN, j) / factorial(j) for j in range(5))
GAM = H_LIN * sum(np.linalg.matrix_power(H_LIN * M_LIN, j) / factorial(j + 1) for j in range(4)) @ N_LIN


def lin_step(x: np.ndarray, u: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Exact RK4 step of the linear plant, batched: (B, 3), (B, 2), (B, 2) -> (B, 3)."""
    return x @ PHI.T + (k * u) @ GAM.T


def make(names, k0, **kw):
    plant = GainPlant()
    p0 = plant.nominal_params(len(k0))
    p0[:, 0:2] = torch.tensor(k0, dtype=DT)
    return RKParameterEstimator(RKModel(plant), names, p0, **kw)


RNG = np.random.default_rng(7)
X = RNG.normal(size=(3, 3))
U = RNG.normal(size=(3, 2))


# ---- eq. (37) exactly ----------------------------------------------------------------------------
def test_one_parameter_step_is_eq37_and_recovers_the_truth_in_one_step():
    k_true = np.array([[2.5, 1.0], [0.4, 1.0], [7.0, 1.0]])
    est = make("k1", [[1.0, 1.0]] * 3, min_curvature=1e-300)
    x_next = lin_step(X, U, k_true)
    est.update(torch.tensor(X), torch.tensor(U), torch.tensor(x_next))
    np.testing.assert_allclose(est.theta[:, 0].numpy(), k_true[:, 0], rtol=1e-12)
    # The same step from the formula of eq. (37), J_θ = −∂x̂/∂θ = −Γ[:, 0] u1:
    J = -GAM[None, :, 0] * U[:, 0:1]  # (B, 3)
    e = x_next - lin_step(X, U, np.ones((3, 2)))
    step = -(J * e).sum(1) / (J * J).sum(1)
    np.testing.assert_allclose(est.delta[:, 0].numpy(), step, rtol=1e-12)
    np.testing.assert_allclose(est.J_theta[:, :, 0].numpy(), J, rtol=1e-12)
    np.testing.assert_allclose(est.error.numpy(), e, rtol=1e-12, atol=1e-14)
    assert est.p[:, 1:].eq(torch.tensor([1.0, 0.0], dtype=DT)).all()  # the rest of p untouched


def test_step_gain_scales_the_step():
    k_true = np.array([[2.5, 1.0]] * 3)
    est = make("k1", [[1.0, 1.0]] * 3, gain=0.25)
    est.update(torch.tensor(X), torch.tensor(U), torch.tensor(lin_step(X, U, k_true)))
    np.testing.assert_allclose(est.theta[:, 0].numpy(), 1.0 + 0.25 * 1.5, rtol=1e-12)
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="gain: expected 0 < gain ≤ 1"):
            make("k1", [[1.0, 1.0]], gain=bad)


def test_several_parameters_recover_the_truth_in_one_step():
    k_true = np.array([[2.5, 0.3], [0.4, 4.0], [7.0, 1.2]])
    est = make(["k1", "k2"], [[1.0, 1.0]] * 3, min_curvature=1e-300)
    est.update(torch.tensor(X), torch.tensor(U), torch.tensor(lin_step(X, U, k_true)))
    np.testing.assert_allclose(est.theta.numpy(), k_true, rtol=1e-10)


def test_unexcited_parameter_is_left_alone():
    """u2 = 0: k2 has zero sensitivity, so it keeps its value; k1 is still recovered."""
    U0 = U.copy()
    U0[:, 1] = 0.0
    k_true = np.array([[2.5, 3.0]] * 3)
    est = make(["k1", "k2"], [[1.0, 1.0]] * 3)
    est.update(torch.tensor(X), torch.tensor(U0), torch.tensor(lin_step(X, U0, k_true)))
    np.testing.assert_allclose(est.theta[:, 0].numpy(), 2.5, rtol=1e-10)
    assert est.theta[:, 1].eq(1.0).all() and est.skipped_updates.eq(0).all()


# ---- floor, clipping, weighting ------------------------------------------------------------------
def test_zero_sensitivity_gives_no_change_and_no_nan():
    # linear plant with u = 0: ∂x̂/∂k = 0 exactly, while the error is not zero
    est = make(["k1", "k2"], [[1.0, 1.0]] * 3)
    est.update(torch.tensor(X), torch.zeros(3, 2, dtype=DT), torch.tensor(X + 1.0))
    assert est.theta.eq(1.0).all() and est.skipped_updates.eq(0).all()
    est1 = make("k1", [[1.0, 1.0]] * 3)
    est1.update(torch.tensor(X), torch.zeros(3, 2, dtype=DT), torch.tensor(X + 1.0))
    assert est1.theta.eq(1.0).all()
    # three tanks, all empty, no inflow: every outflow and its sensitivity to az13 vanish
    tt = ThreeTank()
    est_tt = RKParameterEstimator(RKModel(tt), "az13", tt.nominal_params(1))
    z = torch.zeros(1, 3, dtype=DT)
    est_tt.update(z, torch.zeros(1, 2, dtype=DT), torch.full((1, 3), 0.01, dtype=DT))
    assert est_tt.theta.item() == 0.52 and torch.isfinite(est_tt.p).all()


def test_floor_limits_the_step_as_documented():
    """Δk = γ·r·(J_sᵀe)/max(J_sᵀJ_s, floor) with J_s = r·∂x̂/∂k, r = hi − lo = 9.9."""
    u = np.array([[1e-4, 0.0]] * 3)  # J_sᵀJ_s ≈ (9.9·|Γ_1|·1e-4)² ≈ 2e-7
    x_next = X + 1e-3
    r = 9.9
    s = GAM[:, 0][None, :] * u[:, 0:1]
    e = x_next - lin_step(X, u, np.ones((3, 2)))
    for floor in (1e-12, 1e-3):
        est = make("k1", [[1.0, 1.0]] * 3, min_curvature=floor, clip=False)
        est.update(torch.tensor(X), torch.tensor(u), torch.tensor(x_next))
        ref = r * (r * (s * e).sum(1)) / np.maximum(r * r * (s * s).sum(1), floor)
        np.testing.assert_allclose(est.delta[:, 0].numpy(), ref, rtol=1e-10)
    assert abs(est.delta).max() < 1.0  # the large floor keeps the step small
    with pytest.raises(ValueError, match="min_curvature"):
        make("k1", [[1.0, 1.0]], min_curvature=0.0)


def test_floor_on_several_parameters_acts_per_eigen_direction():
    u = np.array([[1.0, 1e-5]] * 3)  # k2 barely excited
    x_next = X + 0.01
    floor = 1e-6
    est = make(["k1", "k2"], [[1.0, 1.0]] * 3, min_curvature=floor, clip=False)
    est.update(torch.tensor(X), torch.tensor(u), torch.tensor(x_next))
    e = x_next - lin_step(X, u, np.ones((3, 2)))
    for b in range(3):
        Js = 9.9 * GAM * u[b][None, :]  # (3, 2)
        lam, V = np.linalg.eigh(Js.T @ Js)
        assert lam[0] < floor < lam[1]
        ref = 9.9 * (V @ ((V.T @ (Js.T @ e[b])) / np.maximum(lam, floor)))
        np.testing.assert_allclose(est.delta[b].numpy(), ref, rtol=1e-8)


def test_estimates_are_clipped_to_physical_bounds():
    est = make("k1", [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]])
    k_true = np.array([[50.0, 1.0], [-3.0, 1.0], [5.0, 1.0]])
    est.update(torch.tensor(X), torch.tensor(U), torch.tensor(lin_step(X, U, k_true)))
    np.testing.assert_allclose(est.theta[:, 0].numpy(), [10.0, 0.1, 5.0], rtol=1e-12)
    tt = ThreeTank()
    p0 = tt.nominal_params(1)
    p0[0, 0] = 1.5
    with pytest.raises(ValueError, match=r"initial 'az13' outside its bounds \[0.01, 1.0\]"):
        RKParameterEstimator(RKModel(tt), "az13", p0)


def test_state_scale_weights_the_error():
    """Weighted rule: Δk = (sᵀD⁻²e)/(sᵀD⁻²s); here the weighting moves the answer."""
    d = np.array([1.0, 10.0, 0.1])
    x_next = X + np.array([0.1, -0.2, 0.05])
    est = make("k1", [[1.0, 1.0]] * 3, state_scale=torch.tensor(d), clip=False)
    est.update(torch.tensor(X), torch.tensor(U), torch.tensor(x_next))
    s = GAM[:, 0][None, :] * U[:, 0:1]
    e = x_next - lin_step(X, U, np.ones((3, 2)))
    ref = (s * e / d**2).sum(1) / (s * s / d**2).sum(1)
    np.testing.assert_allclose(est.delta[:, 0].numpy(), ref, rtol=1e-10)
    with pytest.raises(ValueError, match="state_scale"):
        make("k1", [[1.0, 1.0]], state_scale=[1.0, 0.0, 1.0])


def test_non_finite_inputs_skip_only_that_environment():
    k_true = np.array([[2.5, 1.0]] * 3)
    x_next = torch.tensor(lin_step(X, U, k_true))
    x_next[1, 2] = float("nan")
    u = torch.tensor(U)
    u[2, 0] = float("inf")
    est = make("k1", [[1.0, 1.0]] * 3)
    est.update(torch.tensor(X), u, x_next)
    assert est.skipped_updates.tolist() == [0, 1, 1]
    np.testing.assert_allclose(est.theta[:, 0].numpy(), [2.5, 1.0, 1.0], rtol=1e-12)
    assert torch.isfinite(est.p).all()


# ---- names ---------------------------------------------------------------------------------------
def test_unknown_or_non_estimable_names_are_rejected_by_name():
    tt = ThreeTank()
    model, p0 = RKModel(tt), tt.nominal_params(1)
    with pytest.raises(ValueError, match=r"no parameter 'az99'"):
        RKParameterEstimator(model, ["az13", "az99"], p0)
    with pytest.raises(ValueError, match=r"parameter 'Sn' of plant 'three_tank' is not estimable"):
        RKParameterEstimator(model, "Sn", p0)
    with pytest.raises(ValueError, match="duplicate"):
        RKParameterEstimator(model, ["az13", "az13"], p0)
    with pytest.raises(ValueError, match="at least one"):
        RKParameterEstimator(model, [], p0)
    with pytest.raises(ValueError, match=r"p0: expected shape \(B, 8\)"):
        RKParameterEstimator(model, "az13", p0[:, :5])
    est = RKParameterEstimator(model, ["az30", "az13"], p0)
    assert est.index == [4, 0] and est.theta.tolist() == [[0.45, 0.52]]


# ---- tracking the paper's time-varying parameters ------------------------------------------------
def exciting_input(plant: Plant, t: float, period: float, amp: torch.Tensor) -> torch.Tensor:
    """u0 + amp ∘ (sum of two sinusoids per input), clipped to the bounds: (1, n_u)."""
    _, u0 = plant.steady_state(1)
    w = torch.tensor(
        [
            math.sin(2 * math.pi * t * 7.3 / period) + 0.5 * math.sin(2 * math.pi * t * 2.9 / period),
            math.cos(2 * math.pi * t * 5.1 / period) + 0.5 * math.sin(2 * math.pi * t * 13.7 / period),
        ],
        dtype=DT,
    )
    return plant.clip_u(u0 + amp * w)


def track(truth, model_plant, name, law, period, amp, Q, R, sigma, n_periods, B=1, seed=0, substeps=10):
    """EKF + estimator loop on the true plant; returns (estimate, truth at mid-interval), (T, B)."""
    gen = torch.Generator().manual_seed(seed)
    i = truth.param_index(name)[0]
    nominal = truth.nominal_params(B)

    def params(t: float) -> torch.Tensor:
        p = nominal.clone()
        p[:, i] = law(t)
        return p

    sim = PlantSimulator(truth, params, substeps=substeps)
    model = RKModel(model_plant)
    x, _ = truth.steady_state(B)
    ekf = RKEKF(model, Q, R, x.clone(), 10.0 * Q)
    est = RKParameterEstimator(model, name, model_plant.nominal_params(B))
    T_s = truth.T_s
    theta, ref = [], []
    for n in range(int(round(n_periods * period / T_s))):
        t = n * T_s
        u = exciting_input(truth, t, period, amp).expand(B, -1)
        x = sim.step(x, u, t)
        y = truth.g(x, u) + sigma * torch.randn(B, truth.n_y, generator=gen, dtype=DT)
        x_prev = ekf.x
        ekf.step(y, u, est.p)
        est.update(x_prev, u, ekf.x)
        theta.append(est.theta[:, 0])
        # θ̂[n+1] is estimated from the interval [t_n, t_n+1]: compare with the truth at its middle.
        ref.append(torch.full((B,), law(t + 0.5 * T_s), dtype=DT))
    assert est.skipped_updates.eq(0).all() and ekf.skipped_updates.eq(0).all()
    return torch.stack(theta), torch.stack(ref)


def test_tracks_time_varying_az13_of_the_three_tanks():
    """Section 5.1.3: az13(t) = 0.52 + 0.28 sin(2πt/150), t in s; noise-free levels.

    Truth ThreeTank(flow_eps=0) with 10 RK4 substeps, model the smoothed plant with one step;
    input u0 ± 1.5e-5 m³/s (sum of sinusoids), EKF Q = 1e-6·I, R = 1e-6·I, γ = 1 (the paper).
    Measured over the second period: RMS error 0.0104 = 3.7 % of the amplitude 0.28 (against the
    truth at the sample instant, 0.0142 = 5.1 %: the estimate lags by ~1.7 s, of which 0.5 s is
    the mid-interval). The lag comes from h3 being unmeasured: the EKF corrects it gradually,
    and e = x̃[n+1] − x̂[n+1] is exactly the EKF's correction. A larger process noise on h3 than
    on h1, h2 (e.g. 1e-4 vs 1e-6) lets the EKF explain the mismatch by h3 instead, and the
    estimate fails (RMS > 80 %): keep Q isotropic.
    """
    truth = ThreeTank(flow_eps=0.0)
    amp = torch.tensor([1.5e-5, 1.5e-5], dtype=DT)

    def law(t):
        return 0.52 + 0.28 * math.sin(2 * math.pi * t / 150.0)

    Q, R = torch.eye(3, dtype=DT) * 1e-6, torch.eye(2, dtype=DT) * 1e-6
    theta, ref = track(truth, ThreeTank(), "az13", law, 150.0, amp, Q, R, 0.0, n_periods=2)
    rms = (theta[150:] - ref[150:]).pow(2).mean().sqrt().item()
    assert rms < 0.05 * 0.28, f"RMS tracking error {rms:.4g} ≥ 5 % of the amplitude"


@pytest.mark.slow  # ~11 s, the default run's longest test; CI runs it with the slow closed-loop tests
def test_tracks_time_varying_C_A0_of_van_de_vusse():
    """Section 5.2.3: C_A0(t) = 5 + 0.5 sin(2πt/10), t in h.

    Environment 0 noise-free, environment 1 with the paper's measurement noise (σ = 0.01 mol/l
    on C_B, 0.001 K on T, section 5.2.2). Input u0 ± 30 % (sum of sinusoids), EKF Q = 1e-6·I,
    R = diag(0.01², 0.001²), γ = 1, unweighted states (state_scale=None). Truth with 4 RK4
    substeps of 9 s (the fastest time constant is ~70 s; 10 substeps change the RMS below by
    < 2e-4 and cost 50 % more time).
    Measured over samples 1000–1500 (the half period after the first): RMS 0.00053 (0.11 % of
    the amplitude 0.5) noise-free, 0.0087 (1.7 %) with noise. (Against the truth at the sample
    instant instead of mid-interval: 0.12 % and 1.7 %.)
    """
    truth = VanDeVusse()
    _, u0 = truth.steady_state(1)
    amp = 0.2 * u0.abs()[0]

    def law(t):
        return 5.0 + 0.5 * math.sin(2 * math.pi * t / 10.0)

    Q = torch.eye(3, dtype=DT) * 1e-6
    R = torch.diag(torch.tensor([0.01, 0.001], dtype=DT) ** 2)
    sigma = torch.tensor([[0.0, 0.0], [0.01, 0.001]], dtype=DT)
    theta, ref = track(truth, VanDeVusse(), "C_A0", law, 10.0, amp, Q, R, sigma, 1.5, B=2, substeps=4)
    rms = (theta[1000:] - ref[1000:]).pow(2).mean(0).sqrt()
    assert rms[0] < 0.005 * 0.5, f"noise-free RMS {rms[0]:.4g} ≥ 0.5 % of the amplitude"
    assert rms[1] < 0.05 * 0.5, f"noisy RMS {rms[1]:.4g} ≥ 5 % of the amplitude"

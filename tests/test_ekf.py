"""RK-EKF (rknn_torch.estimation.ekf, paper eqs. 26–36): references, consistency, robustness.

References are independent of the code under test: filterpy's ExtendedKalmanFilter on a linear
plant whose RK4 transition matrix is written out in numpy, χ² bands from scipy, and truths
simulated outside the filter.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from rknn_torch.estimation import RKEKF, RKParameterEstimator
from rknn_torch.model import RKModel
from rknn_torch.plants import ThreeTank
from rknn_torch.plants.base import Plant, Signal
from rknn_torch.sim.simulator import PlantSimulator

DT = torch.float64

# ---- a linear test plant: dx/dt = M x + k N u, y = C x (not registered in PLANTS) ----------------
M_LIN = np.array([[-0.5, 0.2, 0.0], [0.1, -0.3, 0.1], [0.0, 0.2, -0.4]])
N_LIN = np.array([[1.0, 0.0], [0.0, 0.5], [0.2, 0.1]])
C_LIN = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])


@dataclass(frozen=True)
class LinearParams:
    k: float = 1.0  # –, input gain


class LinearPlant(Plant):
    name = "linear_test"
    states = (Signal("x1", "-"), Signal("x2", "-"), Signal("x3", "-"))
    inputs = (Signal("u1", "-"), Signal("u2", "-"))
    outputs = (Signal("y1", "-"), Signal("y2", "-"))
    params = (Signal("k", "-", "input gain"),)
    nominal = LinearParams()
    estimable = ("k",)
    param_bounds = {"k": (0.1, 10.0)}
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
        return x @ m.T + p[:, 0:1] * (u @ n.T)

    def g(self, x, u):
        return x @ torch.as_tensor(C_LIN, dtype=x.dtype).T


def rk4_linear(h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact RK4 step of dx/dt = M x + N u (u held): x⁺ = Φ x + Γ u, truncated Taylor series of expm."""
    hm = h * M_LIN
    phi = sum(np.linalg.matrix_power(hm, j) / factorial(j) for j in range(5))
    gam = h * sum(np.linalg.matrix_power(hm, j) / factorial(j + 1) for j in range(4)) @ N_LIN
    return phi, gam


def spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + n * np.eye(n)) / n


# ---- exactness: filterpy on the linear plant ---------------------------------------------------
def test_matches_filterpy_on_linear_plant_step_by_step():
    rng = np.random.default_rng(1)
    B, T, h = 3, 25, LinearPlant.T_s
    plant = LinearPlant()
    model = RKModel(plant)
    phi, gam = rk4_linear(h)
    Q = np.stack([spd(rng, 3, 0.01 * (b + 1)) for b in range(B)])
    R = np.stack([spd(rng, 2, 0.05 * (b + 1)) for b in range(B)])
    P0 = np.stack([spd(rng, 3, 1.0) for _ in range(B)])
    x0 = rng.normal(size=(B, 3))
    k = np.array([1.0, 0.7, 1.8])
    u = rng.normal(size=(T, B, 2))
    y = rng.normal(size=(T, B, 2))
    y[5, 1] = np.nan  # a missing measurement in environment 1
    y[6, 1, 0] = np.inf  # a partly invalid one
    y[7:10, 2] = np.nan  # a dropout in environment 2

    ekf = RKEKF(model, torch.tensor(Q), torch.tensor(R), torch.tensor(x0), torch.tensor(P0))
    refs = []
    for b in range(B):
        f = ExtendedKalmanFilter(dim_x=3, dim_z=2, dim_u=2)
        f.x, f.P, f.Q, f.R = x0[b][:, None].copy(), P0[b].copy(), Q[b].copy(), R[b].copy()
        f.F, f.B = phi, k[b] * gam
        refs.append(f)
    p = torch.tensor(k)[:, None]
    for n in range(T):
        ekf.predict(torch.tensor(u[n]), p)
        for b, f in enumerate(refs):
            f.predict(u[n, b][:, None])
            np.testing.assert_allclose(ekf.x_prior[b].numpy(), f.x_prior[:, 0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(ekf.P_prior[b].numpy(), f.P_prior, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(ekf.A[b].numpy(), phi, rtol=1e-9, atol=1e-12)
        ekf.update(torch.tensor(y[n]))
        for b, f in enumerate(refs):
            valid = bool(np.isfinite(y[n, b]).all())
            f.update(y[n, b][:, None] if valid else None, lambda x: C_LIN, lambda x: C_LIN @ x)
            np.testing.assert_allclose(ekf.x_post[b].numpy(), f.x_post[:, 0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(ekf.P_post[b].numpy(), f.P_post, rtol=1e-9, atol=1e-12)
            assert bool(ekf.updated[b]) == valid
            if valid:
                np.testing.assert_allclose(ekf.innovation[b].numpy(), f.y[:, 0], rtol=1e-9, atol=1e-12)
                np.testing.assert_allclose(ekf.S[b].numpy(), f.S, rtol=1e-9, atol=1e-12)
                np.testing.assert_allclose(ekf.K[b].numpy(), f.K, rtol=1e-9, atol=1e-12)
                nis = f.y[:, 0] @ np.linalg.solve(f.S, f.y[:, 0])
                np.testing.assert_allclose(ekf.nis[b].item(), nis, rtol=1e-9)
            else:
                assert torch.isnan(ekf.nis[b]) and bool((ekf.K[b] == 0).all())
    assert ekf.skipped_updates.tolist() == [0, 2, 3]
    assert ekf.failed_updates.tolist() == [0, 0, 0]


# ---- batch independence ------------------------------------------------------------------------
def test_batched_run_equals_single_environment_runs():
    """Environment i of a batch of 4 (own Q, R, x0, P0, θ, inputs, measurements) = a B = 1 run."""
    gen = torch.Generator().manual_seed(3)
    plant, B, T = ThreeTank(), 4, 30
    model = RKModel(plant)
    xs, us = plant.steady_state(B)
    x0 = xs + 0.01 * torch.randn(B, 3, generator=gen, dtype=DT)
    Q = torch.stack([torch.eye(3, dtype=DT) * 10.0 ** (-8 + b) for b in range(B)])
    R = torch.stack([torch.eye(2, dtype=DT) * 10.0 ** (-6 + 0.5 * b) for b in range(B)])
    P0 = torch.eye(3, dtype=DT) * 1e-4
    p = plant.nominal_params(B)
    p[:, 0] = torch.tensor([0.4, 0.5, 0.6, 0.7])
    u = us + 1e-5 * torch.randn(T, B, 2, generator=gen, dtype=DT)
    y = xs[:, :2] + 1e-3 * torch.randn(T, B, 2, generator=gen, dtype=DT)
    y[4:7, 2] = float("nan")

    def run(sel):
        ekf = RKEKF(model, Q[sel], R[sel], x0[sel], P0)
        est = RKParameterEstimator(model, "az13", p[sel].clone(), gain=0.5)
        out = []
        for n in range(T):
            x_prev = ekf.x
            ekf.step(y[n, sel], u[n, sel], est.p)
            est.update(x_prev, u[n, sel], ekf.x)
            out.append((ekf.x, ekf.P, ekf.nis, est.p))
        return out, ekf.skipped_updates

    full, skipped_full = run(slice(None))
    for i in range(B):
        single, skipped_i = run(slice(i, i + 1))
        assert skipped_full[i] == skipped_i[0]
        for (xf, Pf, nf, pf), (x1, P1, n1, p1) in zip(full, single, strict=True):
            torch.testing.assert_close(xf[i : i + 1], x1, rtol=1e-12, atol=1e-15)
            torch.testing.assert_close(Pf[i : i + 1], P1, rtol=1e-12, atol=1e-18)
            torch.testing.assert_close(nf[i : i + 1], n1, rtol=1e-10, atol=1e-12, equal_nan=True)
            torch.testing.assert_close(pf[i : i + 1], p1, rtol=1e-12, atol=1e-15)
    assert skipped_full.tolist() == [0, 0, 3, 0]


# ---- consistency (NEES / NIS) ------------------------------------------------------------------
def test_nees_and_nis_inside_chi2_bands_monte_carlo():
    """500 environments of the three tanks near steady state with noise exactly as modelled.

    Truth: x[n+1] = f̂(x[n], u0) + w, y = g(x) + v, w ~ N(0, Q), v ~ N(0, R), x[0] ~ N(x̂0, P0).
    Measured (seeds 0, 1, 2): average NEES 3.006, 2.957, 3.032 (n_x = 3; band [2.789, 3.218]);
    average NIS 2.010, 2.001, 1.979 (n_y = 2; band [1.827, 2.180]); per-sample ensemble NIS
    inside its band at 94 %, 94 %, 96 % of the 100 samples. The test runs seed 0.
    """
    gen = torch.Generator().manual_seed(0)
    plant, B, T = ThreeTank(), 500, 100
    model = RKModel(plant)
    xs, u = plant.steady_state(B)
    p = plant.nominal_params(B)
    Q = torch.diag(torch.tensor([1e-4, 1e-4, 1e-4], dtype=DT) ** 2)  # σ_w = 0.1 mm per second
    R = torch.diag(torch.tensor([1e-3, 1e-3], dtype=DT) ** 2)  # σ_v = 1 mm
    P0 = torch.diag(torch.tensor([1e-3, 1e-3, 1e-3], dtype=DT) ** 2)
    Lq, Lr, Lp = (torch.linalg.cholesky(m) for m in (Q, R, P0))
    x = xs + torch.randn(B, 3, generator=gen, dtype=DT) @ Lp.T
    ekf = RKEKF(model, Q, R, xs.clone(), P0)
    nees, nis = [], []
    for _ in range(T):
        with torch.no_grad():
            x = model.step(x, u, p) + torch.randn(B, 3, generator=gen, dtype=DT) @ Lq.T
        y = plant.g(x, u) + torch.randn(B, 2, generator=gen, dtype=DT) @ Lr.T
        ekf.step(y, u, p)
        err = (x - ekf.x).numpy()
        # NEES computed here in numpy, independently of RKEKF.nees (which is checked against it)
        e_np = np.einsum("bi,bij,bj->b", err, np.linalg.inv(ekf.P.numpy()), err)
        np.testing.assert_allclose(ekf.nees(x).numpy(), e_np, rtol=1e-8)
        nees.append(e_np)
        nis.append(ekf.nis.numpy())
    nees, nis = np.array(nees), np.array(nis)  # (T, B)

    def band(dof_per_env):
        return chi2.ppf([0.025, 0.975], B * dof_per_env) / B

    lo_x, hi_x = band(3)
    lo_y, hi_y = band(2)
    # Average over the whole run: inside the band of a single sample's ensemble average (the
    # conservative choice, since consecutive NEES samples are correlated).
    assert lo_x < nees.mean() < hi_x, f"average NEES {nees.mean():.3f} outside [{lo_x:.3f}, {hi_x:.3f}]"
    assert lo_y < nis.mean() < hi_y, f"average NIS {nis.mean():.3f} outside [{lo_y:.3f}, {hi_y:.3f}]"
    # Per sample, NIS only: the innovations of a consistent filter are white, so the per-sample
    # ensemble averages are independent and ~95 % of them lie inside the band. (Consecutive NEES
    # samples are strongly correlated; their in-band fraction varied 0.75–0.93 over seeds 0–2.)
    in_y = np.mean((nis.mean(1) > lo_y) & (nis.mean(1) < hi_y))
    assert in_y >= 0.88, f"fraction of samples with the ensemble NIS inside its 95 % band: {in_y}"


# ---- convergence from a wrong initial state ----------------------------------------------------
def test_converges_from_wrong_unmeasured_level():
    """True three tanks (exact flows) at steady state; the filter starts with h3 off by 0.1 m.

    Measured: |h3 error| < 1 mm from sample 8 on (and < 5e-6 m after 50 samples; the floor of
    ~5e-7 m is the model mismatch: smoothed flows, one RK4 step vs 10 substeps of the truth).
    """
    truth = ThreeTank(flow_eps=0.0)
    model = RKModel(ThreeTank())
    sim = PlantSimulator(truth, truth.nominal_params(1))
    x, u = truth.steady_state(1)
    x0 = x.clone()
    x0[0, 2] += 0.1
    ekf = RKEKF(
        model,
        torch.eye(3, dtype=DT) * 1e-8,
        torch.eye(2, dtype=DT) * 1e-6,
        x0,
        torch.diag(torch.tensor([1e-6, 1e-6, 1e-2], dtype=DT)),
    )
    errs = []
    for n in range(100):
        x = sim.step(x, u, float(n))
        ekf.step(truth.g(x, u), u, model.plant.nominal_params(1))
        errs.append(abs(ekf.x[0, 2].item() - x[0, 2].item()))
    errs = np.array(errs)
    first_good = int(np.nonzero(errs >= 1e-3)[0].max()) + 2 if (errs >= 1e-3).any() else 1
    assert first_good <= 15, f"h3 error below 1 mm only from sample {first_good}"
    assert errs[50:].max() < 2e-5, f"h3 error after 50 samples {errs[50:].max():.3g}"


# ---- missing measurements ----------------------------------------------------------------------
def test_nan_measurements_and_dropout_are_predict_only_and_recover():
    truth = ThreeTank(flow_eps=0.0)
    model = RKModel(ThreeTank())
    B = 3
    sim = PlantSimulator(truth, truth.nominal_params(B))
    x, u = truth.steady_state(B)
    x0 = x.clone()
    x0[:, 2] += 0.05
    P0 = torch.diag(torch.tensor([1e-6, 1e-6, 1e-2], dtype=DT))
    ekf = RKEKF(model, torch.eye(3, dtype=DT) * 1e-8, torch.eye(2, dtype=DT) * 1e-6, x0, P0)
    p = model.plant.nominal_params(B)
    for n in range(80):
        x = sim.step(x, u, float(n))
        y = truth.g(x, u).clone()  # g returns a view of x: never write NaN into the truth
        if n == 3:
            y[0, 1] = float("nan")  # a single missing entry in environment 0
        if 10 <= n < 30:
            y[1] = float("nan")  # a 20-sample dropout in environment 1
        if n == 12:
            y[2, 0] = float("-inf")
        x_prior = ekf.predict(u, p).clone()
        P_prior = ekf.P.clone()
        ekf.update(y)
        if n == 20:  # mid-dropout: posterior = prior, and the uncertainty of h3 grows
            assert torch.equal(ekf.x[1], x_prior[1]) and torch.equal(ekf.P[1], P_prior[1])
            assert not ekf.updated[1] and torch.isnan(ekf.nis[1]) and ekf.updated[0]
        assert torch.isfinite(ekf.x).all() and torch.isfinite(ekf.P).all()
    assert ekf.skipped_updates.tolist() == [1, 20, 1]
    assert ekf.failed_updates.tolist() == [0, 0, 0]
    assert (ekf.x - x).abs().max() < 1e-4  # recovered after the dropout


def test_non_positive_definite_S_skips_the_update_and_counts_it():
    plant = LinearPlant()
    model = RKModel(plant)
    ekf = RKEKF(
        model, torch.eye(3, dtype=DT), torch.eye(2, dtype=DT), torch.zeros(2, 3, dtype=DT), torch.eye(3)
    )
    ekf.predict(torch.zeros(2, 2, dtype=DT), plant.nominal_params(2))
    ekf.P = ekf.P.clone()
    ekf.P[1] = -10.0 * torch.eye(3, dtype=DT)  # corrupt environment 1: S = H P Hᵀ + R < 0
    before = ekf.x.clone()
    ekf.update(torch.ones(2, 2, dtype=DT))
    assert ekf.updated.tolist() == [True, False]
    assert ekf.failed_updates.tolist() == [0, 1] and ekf.skipped_updates.tolist() == [0, 1]
    assert torch.equal(ekf.x[1], before[1]) and torch.isfinite(ekf.x).all()


def test_nan_input_holds_the_estimate():
    plant = LinearPlant()
    ekf = RKEKF(
        RKModel(plant),
        torch.eye(3, dtype=DT),
        torch.eye(2, dtype=DT),
        torch.ones(2, 3, dtype=DT),
        torch.eye(3),
    )
    u = torch.zeros(2, 2, dtype=DT)
    u[0, 0] = float("nan")
    ekf.predict(u, plant.nominal_params(2))
    assert ekf.failed_predicts.tolist() == [1, 0]
    assert torch.equal(ekf.x[0], torch.ones(3, dtype=DT))
    torch.testing.assert_close(ekf.P[0], 2.0 * torch.eye(3, dtype=DT))  # P + Q


def test_clip_state_keeps_levels_non_negative():
    model = RKModel(ThreeTank())
    x0 = torch.tensor([[0.001, 0.001, 0.001]], dtype=DT)
    ekf = RKEKF(
        model,
        torch.eye(3, dtype=DT) * 1e-6,
        torch.eye(2, dtype=DT) * 1e-8,
        x0,
        torch.eye(3) * 1e-4,
        clip_state=True,
    )
    ekf.step(
        torch.tensor([[-0.05, 0.0]], dtype=DT), torch.zeros(1, 2, dtype=DT), model.plant.nominal_params(1)
    )
    assert ekf.x[0, 0].item() == 0.0 and (ekf.x >= 0).all()


def test_a_reading_whose_nis_overflows_is_refused_even_without_a_gate():
    """y = 1e304 is finite, but νᵀS⁻¹ν overflows: no gate can judge it, and a filter without a
    gate (or past its patience) must not accept it either; counted as a failed update."""
    plant = LinearPlant()
    for gate in (None, 30.0):
        ekf = RKEKF(
            RKModel(plant),
            1e-6 * torch.eye(3, dtype=DT),
            1e-4 * torch.eye(2, dtype=DT),
            torch.zeros(2, 3, dtype=DT),
            torch.eye(3, dtype=DT),
            gate=gate,
            gate_patience=1,
        )
        ekf.gated_run[:] = 1  # past its patience: the next reading would be accepted whatever its NIS
        ekf.predict(torch.zeros(2, 2, dtype=DT), plant.nominal_params(2))
        prior = ekf.x.clone()
        y = torch.tensor([[1e304, -1e304], [0.0, 0.0]], dtype=DT)
        assert not torch.isfinite((y[0] @ y[0]) / torch.tensor(4.0, dtype=DT)), "the NIS overflows"
        ekf.update(y)
        assert ekf.updated.tolist() == [False, True], gate
        assert ekf.failed_updates.tolist() == [1, 0] and torch.equal(ekf.x[0], prior[0])
        assert ekf.gated_updates.tolist() == [0, 0]


def test_a_re_synchronisation_is_the_kalman_update_with_the_filters_own_covariance():
    """A jump of the state: five readings gated, the sixth accepted whatever its NIS — the
    textbook Kalman update with the filter's own covariance (numpy). With the small P of a
    converged filter it moves the estimate a fraction of the jump, and the next readings are
    gated again: re-synchronising takes several patience cycles (the class docstring says why P
    is not widened there)."""
    plant = LinearPlant()
    Q, R, P0 = 1e-8 * np.eye(3), 1e-6 * np.eye(2), 1e-2 * np.eye(3)
    ekf = RKEKF(
        RKModel(plant),
        torch.tensor(Q),
        torch.tensor(R),
        torch.zeros(1, 3, dtype=DT),
        torch.tensor(P0),
        gate=30.0,
        gate_patience=5,
    )
    u, p = torch.zeros(1, 2, dtype=DT), plant.nominal_params(1)
    F, _ = rk4_linear(plant.T_s)
    x_true = np.zeros(3)
    for _ in range(60):  # converge at rest: P shrinks far below P0
        x_true = F @ x_true
        ekf.step(torch.tensor(C_LIN @ x_true)[None], u, p)
    x_true = x_true + np.array([0.3, 0.2, 0.1])  # the jump
    for k in range(6):
        x_true = F @ x_true
        y = C_LIN @ x_true
        ekf.predict(u, p)
        x_pr, P_pr = ekf.x[0].numpy().copy(), ekf.P[0].numpy().copy()
        ekf.update(torch.tensor(y)[None], u)
        assert ekf.updated.item() == (k == 5), k
    S = C_LIN @ P_pr @ C_LIN.T + R
    K = P_pr @ C_LIN.T @ np.linalg.inv(S)
    np.testing.assert_allclose(ekf.x[0].numpy(), x_pr + K @ (y - C_LIN @ x_pr), rtol=1e-10, atol=1e-12)
    I_KH = np.eye(3) - K @ C_LIN
    np.testing.assert_allclose(ekf.P[0].numpy(), I_KH @ P_pr @ I_KH.T + K @ R @ K.T, rtol=1e-8, atol=1e-14)
    for _ in range(5):
        x_true = F @ x_true
        ekf.step(torch.tensor(C_LIN @ x_true)[None], u, p)
    assert ekf.gated_updates.item() > 5, "with a converged P the readings after it are gated again"


class NonNegativeLinearPlant(LinearPlant):
    name = "linear_test_non_negative"
    x_min = (0.0, 0.0, 0.0)


def test_clip_state_keeps_the_prior_inside_the_bounds_too():
    """The measurement equation is evaluated at the prior: a model step below x = 0 is clipped
    before it, and a prior inside the bounds is left bit for bit."""
    model = RKModel(NonNegativeLinearPlant())
    x0 = torch.tensor([[1e-3, 1e-3, 1e-3], [1.0, 1.0, 1.0]], dtype=DT)
    u = torch.tensor([[-1.0, -1.0], [0.0, 0.0]], dtype=DT)  # environment 0 is drained below 0
    p = model.plant.nominal_params(2)
    raw = model.step(x0, u, p)
    assert (raw[0] < 0).any() and (raw[1] > 0).all(), "the unclipped model step leaves the bounds"
    ekf = RKEKF(
        model,
        1e-6 * torch.eye(3, dtype=DT),
        1e-8 * torch.eye(2, dtype=DT),
        x0,
        1e-4 * torch.eye(3),
        clip_state=True,
    )
    ekf.predict(u, p)
    assert torch.equal(ekf.x_prior[0], raw[0].clamp(min=0.0)) and torch.equal(ekf.x_prior[1], raw[1])


# ---- validation of Q, R, P0 --------------------------------------------------------------------
@pytest.mark.parametrize(
    "which, value, message",
    [
        ("Q", torch.diag(torch.tensor([1e-6, -1e-6, 1e-6])), "Q: must be positive semi-definite"),
        ("Q", torch.eye(2), "Q: expected shape (3, 3) or (B=2, 3, 3), got (2, 2)"),
        ("Q", torch.eye(3).expand(5, 3, 3), "Q: expected shape (3, 3) or (B=2, 3, 3), got (5, 3, 3)"),
        ("Q", torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "Q: must be symmetric"),
        ("Q", torch.eye(3) * float("nan"), "Q: contains non-finite entries"),
        ("R", torch.diag(torch.tensor([1e-6, 0.0])), "R: must be positive definite"),
        ("R", torch.diag(torch.tensor([1.0, -1.0])).expand(2, 2, 2), "R: must be positive definite"),
        ("R", torch.eye(3), "R: expected shape (2, 2)"),
        ("R", torch.tensor([[1.0, float("inf")], [float("inf"), 1.0]]), "R: contains non-finite"),
        ("P0", -torch.eye(3), "P0: must be positive semi-definite"),
    ],
)
def test_bad_covariances_are_rejected_with_a_clear_message(which, value, message):
    args = {"Q": torch.eye(3) * 1e-6, "R": torch.eye(2) * 1e-6, "P0": torch.eye(3) * 1e-4}
    args[which] = value.to(DT)
    with pytest.raises(ValueError) as info:
        RKEKF(RKModel(ThreeTank()), args["Q"], args["R"], torch.zeros(2, 3, dtype=DT), args["P0"])
    assert message in str(info.value)


def test_per_environment_error_names_the_environment():
    Q = torch.eye(3, dtype=DT).repeat(4, 1, 1)
    Q[2, 1, 1] = -1.0
    with pytest.raises(ValueError, match=r"Q: must be positive semi-definite.*environment\(s\) \[2\]"):
        RKEKF(RKModel(ThreeTank()), Q, torch.eye(2), torch.zeros(4, 3, dtype=DT), torch.eye(3))


def test_wrong_measurement_shape_and_dtype_are_rejected():
    ekf = RKEKF(RKModel(ThreeTank()), torch.eye(3), torch.eye(2), torch.zeros(2, 3, dtype=DT), torch.eye(3))
    with pytest.raises(ValueError, match=r"y: expected shape \(2, 2\), got \(2, 3\)"):
        ekf.update(torch.zeros(2, 3, dtype=DT), torch.zeros(2, 2, dtype=DT))
    with pytest.raises(TypeError, match="u: expected dtype torch.float64"):
        ekf.predict(torch.zeros(2, 2, dtype=torch.float32), ThreeTank().nominal_params(2))
    with pytest.raises(TypeError, match="p: expected dtype torch.float64"):
        ekf.predict(torch.zeros(2, 2, dtype=DT), ThreeTank().nominal_params(2, dtype=torch.float32))
    with pytest.raises(ValueError, match="no input u given and no predict"):
        ekf.update(torch.zeros(2, 2, dtype=DT))


# ---- float32 -----------------------------------------------------------------------------------
def test_float32_runs_and_agrees_with_float64():
    plant = ThreeTank()
    model = RKModel(plant)
    out = {}
    for dt in (torch.float32, torch.float64):
        xs, u = plant.steady_state(2, dtype=dt)
        x0 = xs.clone()
        x0[:, 2] += 0.05
        P0 = torch.diag(torch.tensor([1e-6, 1e-6, 1e-2], dtype=dt))
        ekf = RKEKF(model, torch.eye(3, dtype=dt) * 1e-8, torch.eye(2, dtype=dt) * 1e-6, x0, P0)
        p0 = plant.nominal_params(2, dtype=dt)
        p0[:, 0] = 0.45
        est = RKParameterEstimator(model, "az13", p0, gain=0.3)
        for _ in range(40):
            x_prev = ekf.x
            ekf.step(xs[:, :2], u, est.p)
            est.update(x_prev, u, ekf.x)
        assert ekf.x.dtype == dt and ekf.P.dtype == dt and est.p.dtype == dt
        assert torch.isfinite(ekf.x).all() and torch.isfinite(ekf.P).all() and torch.isfinite(est.p).all()
        out[dt] = (ekf.x.double(), est.theta.double())
    # Measured: max |Δx| = 2.8e-8 m, max |Δaz13| = 7.2e-7 after 40 samples.
    torch.testing.assert_close(out[torch.float32][0], out[torch.float64][0], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[torch.float32][1], out[torch.float64][1], rtol=0, atol=1e-4)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_small_spd_solve_equals_a_general_solver(n):
    from rknn_torch.estimation.ekf import spd_solve

    g = torch.Generator().manual_seed(n)
    a = torch.randn(5, n, n, generator=g, dtype=torch.float64)
    S = a @ a.transpose(1, 2) + 0.1 * torch.eye(n, dtype=torch.float64)
    S[0] = S[0] * 1e-6  # badly scaled
    rhs = torch.randn(5, n, 4, generator=g, dtype=torch.float64)
    L = torch.linalg.cholesky(S)
    ref = torch.linalg.solve(S, rhs)
    torch.testing.assert_close(spd_solve(S, L, rhs), ref, rtol=1e-10, atol=0)

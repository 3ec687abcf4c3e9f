"""The generic decentralised PID rule (rknn_torch.baselines.pid_rule).

References independent of the code: the textbook 2 × 2 RGA formula, closed-form step responses
of first- and second-order systems (with the crossing times found by scipy's brentq), scipy's
zero-order-hold discretisation, Skogestad's half rule, and the SIMC formulas worked by hand.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from scipy.signal import cont2discrete

from rknn_torch.baselines.pid_rule import (
    FOPDT,
    choose_pairing,
    fopdt,
    fopdt_linear,
    niederlinski,
    rga,
    simc_gains,
    step_response,
    tune_pid,
)
from rknn_torch.plants import Plant, Signal, ThreeTank, VanDeVusse
from rknn_torch.plants.steady import linearise, steady_state_gain

F64 = torch.float64


def mat(v):
    return torch.tensor(v, dtype=F64)


# ---- RGA ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "G",
    [
        [[5.72, 2.79], [2.79, 4.42]],
        [[43.6, -2.97], [150.3, 16.2]],
        [[0.2, 1.0], [1.5, 0.3]],
        [[1.0, -2.0], [3.0, 0.5]],
    ],
)
def test_rga_2x2_equals_the_textbook_formula(G):
    (g11, g12), (g21, g22) = G
    lam11 = 1.0 / (1.0 - g12 * g21 / (g11 * g22))
    np.testing.assert_allclose(rga(G).numpy(), [[lam11, 1 - lam11], [1 - lam11, lam11]], rtol=1e-12)


def test_rga_of_the_built_in_plants_at_their_documented_steady_states():
    # RGA λ11 = 1.45 (three tanks) and 0.61 (Van de Vusse), from the models' exact G
    for plant, lam in ((ThreeTank(), 1.45), (VanDeVusse(), 0.61)):
        G = steady_state_gain(plant, *plant.steady_state())[0]
        assert round(float(rga(G)[0, 0]), 2) == lam


def test_rga_rows_and_columns_sum_to_one_and_it_is_scale_invariant_and_batched():
    gen = torch.Generator().manual_seed(3)
    G = torch.randn(3, 3, generator=gen, dtype=F64)
    lam = rga(G)
    torch.testing.assert_close(lam.sum(0), torch.ones(3, dtype=F64))
    torch.testing.assert_close(lam.sum(1), torch.ones(3, dtype=F64))
    d1, d2 = torch.diag(mat([2.0, 0.1, 7.0])), torch.diag(mat([0.3, 5.0, 1.5]))
    torch.testing.assert_close(rga(d1 @ G @ d2), lam)  # units of inputs and outputs do not matter
    batch = torch.randn(4, 3, 3, generator=gen, dtype=F64)
    lam_b = rga(batch)
    assert lam_b.shape == (4, 3, 3)
    torch.testing.assert_close(lam_b[2], rga(batch[2]))


def test_rga_of_a_singular_or_non_square_matrix_raises():
    with pytest.raises(ValueError, match="singular"):
        rga([[1.0, 2.0], [2.0, 4.0]])
    with pytest.raises(ValueError, match="square"):
        rga([[1.0, 2.0, 3.0], [2.0, 4.0, 1.0]])


# ---- pairing -----------------------------------------------------------------------------------
@pytest.mark.parametrize("plant", [ThreeTank(), VanDeVusse()], ids=["tt", "vdv"])
def test_both_built_in_plants_pair_diagonally_with_positive_signs(plant):
    G = steady_state_gain(plant, *plant.steady_state())
    assert choose_pairing(G) == ((0, 1), (1.0, 1.0))


def test_off_diagonal_dominance_pairs_the_anti_diagonal():
    # λ11 = 1/(1 − 1.5/0.06) < 0: the diagonal is excluded
    assert choose_pairing([[0.2, 1.0], [1.5, 0.3]]) == ((1, 0), (1.0, 1.0))
    # both pairings positive (λ11 = 1/26): the one with λ closest to 1 wins; signs follow G
    assert choose_pairing([[0.2, -1.0], [1.5, 0.3]]) == ((1, 0), (-1.0, 1.0))
    assert choose_pairing([[-3.0, 0.1], [0.2, 2.0]]) == ((0, 1), (-1.0, 1.0))


def test_every_2x2_has_an_all_positive_pairing():
    # λ12 = 1 − λ11: one of the two pairings always has positive relative gains, so the "no
    # pairing" error cannot happen for 2 × 2 (it is tested on a 3 × 3 below)
    gen = torch.Generator().manual_seed(0)
    for _ in range(200):
        G = torch.randn(2, 2, generator=gen, dtype=F64)
        pairing, signs = choose_pairing(G)
        lam = rga(G)
        assert all(float(lam[q, pairing[q]]) > 0 for q in range(2))
        assert signs == tuple(math.copysign(1.0, float(G[q, pairing[q]])) for q in range(2))


def _positive_pairings(G):
    lam = rga(G)
    return [
        p for p in itertools.permutations(range(G.shape[0])) if all(lam[q, p[q]] > 0 for q in range(len(p)))
    ]


def test_a_matrix_without_all_positive_pairing_raises():
    G = mat([[0.60, 0.07, 0.15], [0.49, 0.94, 0.22], [0.34, 1.39, 0.32]])
    assert _positive_pairings(G) == []  # by enumeration here, independently
    with pytest.raises(ValueError, match="no pairing has all paired relative gains positive"):
        choose_pairing(G)


def test_niederlinski_index_excludes_a_pairing_that_the_rga_sum_would_choose():
    G = mat([[-0.2, 0.14, 0.42], [3.26, -0.09, -0.57], [-0.4, 0.66, 1.7]])
    assert sorted(_positive_pairings(G)) == [(2, 0, 1), (2, 1, 0)]
    lam = rga(G)
    score = {p: sum(abs(float(lam[q, p[q]]) - 1) for q in range(3)) for p in _positive_pairings(G)}
    assert score[(2, 1, 0)] < score[(2, 0, 1)]  # the RGA sum alone would pick (2, 1, 0) ...
    # ... whose NI = det G̃ / Π paired g is negative, G̃ = G with its columns rearranged so that
    # the paired elements are on the diagonal: det G̃ = (−1)^inversions(p) det G (written out here)
    for p, sign in (((2, 1, 0), -1.0), ((2, 0, 1), 1.0)):
        parity = (-1.0) ** sum(p[i] > p[k] for i in range(3) for k in range(i + 1, 3))
        ni = parity * float(torch.linalg.det(G)) / math.prod(float(G[q, p[q]]) for q in range(3))
        assert math.copysign(1.0, ni) == sign
        assert niederlinski(G, p) == pytest.approx(ni, rel=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert choose_pairing(G)[0] == (2, 0, 1)


def test_only_negative_niederlinski_pairings_warn():
    G = mat([[0.0, -0.2, -1.3, -0.2], [-0.5, 1.2, 1.5, -0.5], [0.5, -0.5, 0.0, 0.9], [1.0, -1.3, 0.5, 1.7]])
    assert _positive_pairings(G) == [(3, 2, 1, 0)]
    with pytest.warns(RuntimeWarning, match="Niederlinski"):
        assert choose_pairing(G)[0] == (3, 2, 1, 0)


def test_pairing_size_limits():
    with pytest.raises(ValueError, match="at most 4"):
        choose_pairing(torch.eye(5, dtype=F64))
    with pytest.raises(ValueError, match="square"):
        choose_pairing([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


# ---- step responses and FOPDT fits ---------------------------------------------------------------
def first_order(K, tau):
    return mat([[-1.0 / tau]]), mat([[K / tau]]), mat([[1.0]]), mat([[0.0]])


def second_order(t1, t2, a=0.0, K=1.0):
    """K (1 − a s)/((t1 s + 1)(t2 s + 1)) in controllable canonical form."""
    a0, a1 = 1.0 / (t1 * t2), (t1 + t2) / (t1 * t2)
    return mat([[0.0, 1.0], [-a0, -a1]]), mat([[0.0], [1.0]]), mat([[K * a0, -K * a * a0]]), mat([[0.0]])


def second_order_step(t, t1, t2, a=0.0):
    """The closed-form unit-step response of :func:`second_order` (K = 1), partial fractions."""
    return 1.0 - (t1 + a) / (t1 - t2) * math.exp(-t / t1) + (t2 + a) / (t1 - t2) * math.exp(-t / t2)


def smith_reference(t1, t2, a, T_s):
    """Smith's method on the closed-form response: crossings by brentq after the undershoot."""
    t_min = 0.0
    if a > 0:  # the response is below 0 until it recrosses it
        t_min = brentq(lambda t: second_order_step(t, t1, t2, a), 1e-9 * t1, 20 * t1)
    t28 = brentq(lambda t: second_order_step(t, t1, t2, a) - (1 - math.exp(-1 / 3)), t_min, 20 * t1)
    t63 = brentq(lambda t: second_order_step(t, t1, t2, a) - (1 - math.exp(-1)), t_min, 20 * t1)
    tau = 1.5 * (t63 - t28)
    return tau, max(t63 - tau, 0.0) + T_s / 2


@pytest.mark.parametrize("K, tau, T_s", [(2.5, 20.0, 1.0), (-0.7, 3.0, 0.1), (4.0, 0.3, 1.0)])
def test_fopdt_is_exact_for_a_first_order_system(K, tau, T_s):
    (m,) = fopdt_linear(*first_order(K, tau), T_s, (0,))
    assert isinstance(m, FOPDT)
    assert m.K == pytest.approx(K, rel=1e-12)
    assert m.tau == pytest.approx(tau, rel=1e-6)  # the brief asks for 1 %; log-interpolation is exact
    assert m.theta == pytest.approx(T_s / 2, abs=1e-6 * tau)


def test_step_response_equals_the_closed_form_and_scipy_zoh_discretisation():
    A, B, C, D = second_order(10.0, 2.0, 1.0)
    Y = step_response(A, B, C, D, 0.5, 80)
    ref = [second_order_step(0.5 * k, 10.0, 2.0, 1.0) for k in range(81)]
    np.testing.assert_allclose(Y[:, 0, 0].numpy(), ref, atol=1e-12)
    # a real plant: the Van de Vusse linearisation, against scipy's ZOH recursion
    plant = VanDeVusse()
    A, B, C, D = (m[0] for m in linearise(plant, *plant.steady_state()))
    Ad, Bd, _, _, _ = cont2discrete((A.numpy(), B.numpy(), C.numpy(), D.numpy()), plant.T_s, method="zoh")
    x = np.zeros((3, 2))
    Y = step_response(A, B, C, D, plant.T_s, 30).numpy()
    for k in range(31):
        np.testing.assert_allclose(Y[k], C.numpy() @ x + D.numpy(), rtol=1e-9, atol=1e-12)
        x = Ad @ x + Bd


@pytest.mark.parametrize(
    "t1, t2, a", [(10.0, 2.0, 0.0), (10.0, 5.0, 0.0), (10.0, 1.0, 0.0), (10.0, 2.0, 1.0), (10.0, 2.0, 3.0)]
)
def test_fopdt_of_second_order_matches_smith_on_the_closed_form_and_the_half_rule(t1, t2, a):
    T_s = 0.1
    (m,) = fopdt_linear(*second_order(t1, t2, a), T_s, (0,))
    assert m.K == pytest.approx(1.0, rel=1e-12)
    tau_ref, theta_ref = smith_reference(t1, t2, a, T_s)
    assert m.tau == pytest.approx(tau_ref, rel=1e-3)  # the sampling grid's interpolation only
    assert m.theta == pytest.approx(theta_ref, rel=1e-3)
    # Skogestad's half rule: τ = t1 + t2/2, θ = a + t2/2 (+ T_s/2 for the hold). Smith's two
    # points put more of the lag into the dead time (measured: 0.26–0.5 t2 more), so the stated
    # tolerance: τ within 10 %, θ between the half rule and the half rule + 0.6 t2, and τ + θ
    # (the apparent time to 63 %) within 6 %
    tau_h, theta_h = t1 + t2 / 2, a + t2 / 2 + T_s / 2
    assert abs(m.tau - tau_h) <= 0.1 * tau_h
    assert theta_h <= m.theta <= theta_h + 0.6 * t2
    assert abs(m.tau + m.theta - (tau_h + theta_h)) <= 0.06 * (tau_h + theta_h)


def test_fopdt_refuses_an_unstable_model_and_a_short_horizon():
    with pytest.raises(ValueError, match="not stable"):
        fopdt_linear(mat([[0.1]]), mat([[1.0]]), mat([[1.0]]), mat([[0.0]]), 1.0, (0,))
    with pytest.raises(ValueError, match="horizon_steps"):
        fopdt_linear(*first_order(1.0, 100.0), 1.0, (0,), horizon_steps=50)


# ---- a tiny first-order plant: fopdt and tune_pid end to end ------------------------------------
@dataclass(frozen=True)
class LagParams:
    K: float = 2.0
    tau: float = 20.0


class Lag(Plant):
    """dx/dt = (K u − x)/τ, y = x: one loop, known answers."""

    name = "lag_test"
    states = (Signal("x", "m"),)
    inputs = (Signal("u", "m"),)
    outputs = (Signal("y", "m"),)
    params = (Signal("K", "-"), Signal("tau", "s"))
    nominal = LagParams()
    estimable = ()
    param_bounds = {}
    u_min, u_max = (0.0,), (0.5,)
    x_min, x_max = (None,), (None,)
    T_s = 1.0
    time_unit = "s"
    y_offset, y_scale = (0.0,), (0.25,)
    x0, u0 = (0.5,), (0.25,)
    output_states = (0,)

    def f(self, x, u, p):
        return (p[:, 0:1] * u - x) / p[:, 1:2]

    def g(self, x, u):
        return x.clone()


def test_fopdt_and_tune_pid_of_a_first_order_plant_give_the_hand_worked_numbers():
    plant = Lag()
    x0, u0 = plant.steady_state()
    (m,) = fopdt(plant, x0, u0, (0,))
    K_s = 2.0 * 0.5 / 0.25  # scaled: u by its span 0.5, y by y_scale 0.25
    assert (m.K, m.q, m.j) == (pytest.approx(K_s, rel=1e-12), 0, 0)
    assert m.tau == pytest.approx(20.0, rel=1e-6) and m.theta == pytest.approx(0.5, abs=1e-6)
    tun = tune_pid(plant)
    # τ_c = max(θ, T_s) = 1 s; K_c = 20/(4 · 1.5) = 3.333; τ_I = min(20, 4 · 1.5) = 6 s; k_i = K_c/6
    assert tun.pairing == (0,) and tun.signs == (1.0,) and tun.tau_c == (1.0,)
    assert tun.kp[0] == pytest.approx(10.0 / 3.0, rel=1e-6)
    assert tun.ki[0] == pytest.approx(10.0 / 18.0, rel=1e-6)
    assert tun.kd == (0.0,)
    # a negative plant gain: the sign goes to `signs`, the gains stay positive
    p = plant.nominal_params()
    p[0, 0] = -2.0
    neg = tune_pid(plant, x=-x0, u=u0, p=p)
    assert neg.signs == (-1.0,) and neg.kp[0] == pytest.approx(tun.kp[0], rel=1e-9)


def test_tune_pid_warns_away_from_a_steady_state():
    plant = Lag()
    with pytest.warns(RuntimeWarning, match="not a steady state"):
        tune_pid(plant, x=[0.7], u=[0.25])


# ---- SIMC ----------------------------------------------------------------------------------------
def test_simc_gains_worked_examples():
    # Skogestad (2003), eqs. 27–28 with τ_c = θ: K_c = 0.5 τ/(K θ), τ_I = min(τ, 8 θ)
    # K = 2, τ = 10, θ = 1: K_c = 2.5, τ_I = min(10, 8) = 8 (the 4(τ_c + θ) branch); T_s = 0.1
    assert simc_gains(2.0, 10.0, 1.0, 0.1) == pytest.approx((2.5, 2.5 * 0.1 / 8.0, 0.0))
    # K = 1, τ = 2, θ = 1: K_c = 1, τ_I = τ = 2
    assert simc_gains(1.0, 2.0, 1.0, 0.1) == pytest.approx((1.0, 0.05, 0.0))
    # an explicit τ_c = 3: K_c = 10/(2 · 4) = 1.25, τ_I = min(10, 16) = 10
    assert simc_gains(2.0, 10.0, 1.0, 0.1, tau_c=3.0) == pytest.approx((1.25, 1.25 * 0.1 / 10.0, 0.0))
    # the floor: θ = 0 would give an infinite gain; τ_c = T_s = 0.5 instead
    assert simc_gains(1.0, 10.0, 0.0, 0.5) == pytest.approx((20.0, 20.0 * 0.5 / 2.0, 0.0))
    # the sign of K is kept
    kp, ki, _ = simc_gains(-2.0, 10.0, 1.0, 0.1)
    assert kp == pytest.approx(-2.5) and ki < 0
    with pytest.raises(ValueError):
        simc_gains(1.0, 10.0, 0.0, 0.5, tau_c_min=0.0)
    with pytest.raises(ValueError):
        simc_gains(0.0, 10.0, 1.0, 0.1)


# ---- the built-in plants -------------------------------------------------------------------------
@pytest.mark.parametrize("plant", [ThreeTank(), VanDeVusse()], ids=["tt", "vdv"])
def test_tune_pid_on_the_built_in_plants_is_consistent_with_its_parts(plant):
    tun = tune_pid(plant)
    x0, u0 = plant.steady_state()
    G = steady_state_gain(plant, x0, u0)[0]
    torch.testing.assert_close(tun.G, G)
    torch.testing.assert_close(tun.rga, rga(G))
    assert tun.pairing == (0, 1) and tun.signs == (1.0, 1.0)
    assert tun.niederlinski == pytest.approx(float(torch.linalg.det(G) / (G[0, 0] * G[1, 1])))
    for q, m in enumerate(tun.models):
        assert (m.q, m.j) == (q, q) and m.K == pytest.approx(float(G[q, q]), rel=1e-12)
        assert m.tau > 0 and m.theta >= plant.T_s / 2
        tc = max(m.theta, plant.T_s)
        assert tun.tau_c[q] == pytest.approx(tc)
        assert (tun.kp[q], tun.ki[q], tun.kd[q]) == pytest.approx(
            simc_gains(m.K, m.tau, m.theta, plant.T_s, tc)
        )
        assert tun.kp[q] > 0 and tun.ki[q] > 0
    assert tun.gains() == {"kp": tun.kp, "ki": tun.ki, "kd": tun.kd}


def test_van_de_vusse_inverse_response_becomes_dead_time():
    # C_B answers F/V the wrong way over the first sampling period: the fit counts it as dead time
    plant = VanDeVusse()
    A, B, C, D = (m[0] for m in linearise(plant, *plant.steady_state()))
    Y = step_response(A, B, C, D, plant.T_s, 3)
    assert float(Y[1, 0, 0]) < 0 < float(Y[2, 0, 0])
    m = tune_pid(plant).models[0]
    assert m.theta > plant.T_s  # the undershoot (> 1 sample) plus the hold


def test_three_tank_step_response_settles_at_the_steady_state_gain():
    plant = ThreeTank()
    x0, u0 = plant.steady_state()
    A, B, C, D = (m[0] for m in linearise(plant, x0, u0))
    Y = step_response(A, B, C, D, plant.T_s, 4000)[-1]  # 4000 s ≫ the slowest time constant 170 s
    span = plant.u_max[0] - plant.u_min[0]
    torch.testing.assert_close(Y * span / 0.1, steady_state_gain(plant, x0, u0)[0], rtol=1e-8, atol=0.0)

"""The RBF subnet and the RK-NN control law (paper eqs. 61–68, 72–76), features C[n], σ > 0.

References never come from the code under test: gradients are checked by finite differences
(``torch.autograd.gradcheck``), and ∂u/∂Θ is compared with the paper's own recursions (72)–(76)
written out again in numpy (no autograd), with the one correction described below.

Finding (documented, see ``test_paper_eq73_diagonal_form_misses_cross_terms_when_two_inputs``):
eq. (73)–(75) propagate the slope derivatives through ``∂N_{u_r}/∂c_r · ∂c_r/∂K_{m−1,u_r}`` only.
The first R features of C_m are ``u[n−1] + a_m T_c K_{m−1}`` for *every* input, so the exact
chain rule is ``Σ_{r'} ∂N_{u_r}/∂c_{r'} · a_m T_c · ∂K_{m−1,u_{r'}}/∂Θ``; for R ≥ 2 the paper's
diagonal-only form is not the Jacobian of its own control law (62)–(63).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rknn_torch.control.features import FeatureSpec, preview_features
from rknn_torch.control.network import RKNNNetwork
from rknn_torch.control.objective import PredictionProblem
from rknn_torch.control.rbf import SIGMA_MIN, RBFLayout, rbf_forward, sigma_from_raw
from rknn_torch.jacobians import batched_jacobian
from rknn_torch.model import RKModel
from rknn_torch.plants import PLANTS, ThreeTank, VanDeVusse

DT = torch.float64


# ---- fixtures -----------------------------------------------------------------------------
def random_theta(layout: RBFLayout, batch: int, seed: int, w_scale: float = 0.5) -> torch.Tensor:
    """Θ ``(B, Z)`` with O(1) weights, centres near the features and widths σ ≈ 1–2."""
    g = torch.Generator().manual_seed(seed)
    S, R, N = layout.S, layout.R, layout.N
    w = w_scale * torch.randn(batch, R * S, generator=g, dtype=DT)
    rho = 0.5 * torch.randn(batch, S * N, generator=g, dtype=DT)
    s = 0.5 + 0.5 * torch.rand(batch, S, generator=g, dtype=DT)  # σ = 1e-3 + softplus(s) ≈ 1.0–1.2
    return torch.cat([w, rho, s], dim=1)


def random_features(batch: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 0.5 * torch.randn(batch, n, generator=g, dtype=DT)


# ---- the paper's recursions (72)–(76), numpy, no autograd -----------------------------------
RK4_A = (0.0, 0.5, 0.5, 1.0)  # c_m = u[n−1] + a_m T_c K_{m−1} (eq. 63)
DU_DK = (1 / 6, 1 / 3, 1 / 3, 1 / 6)  # ∂u/∂K_m = T_c · (1/6, 1/3, 1/3, 1/6) (eq. 72)


def paper_control_and_jacobian(
    theta: np.ndarray, c: np.ndarray, S: int, R: int, N: int, T_c: float, cross_terms: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """``u (R,)`` by eqs. (62)–(64) and ``∂u/∂Θ (R, Z)`` by eqs. (72)–(76) for one environment.

    Θ = [W (R×S row-major) | ρ (S×N row-major) | s (S)] with σ = σ_min + softplus(s), so the
    paper's ∂/∂σ_i (eq. 76) is composed with ∂σ/∂s = sigmoid(s).

    ``cross_terms=True`` is the exact chain rule: ∂K_{m,r}/∂Θ gets
    Σ_{r'} ∂N_r/∂c_{r'} · a_m T_c · ∂K_{m−1,r'}/∂Θ. This corrects an omission in eq. (73)–(75),
    which keep only r' = r; ``cross_terms=False`` reproduces the paper's diagonal-only form.
    """
    Z = S * (R + N + 1)
    W = theta[: R * S].reshape(R, S)
    rho = theta[R * S : R * S + S * N].reshape(S, N)
    s = theta[R * S + S * N :]
    sigma = SIGMA_MIN + np.log1p(np.exp(s))
    dsigma_ds = 1.0 / (1.0 + np.exp(-s))
    w_idx = np.arange(R * S).reshape(R, S)
    rho_idx = R * S + np.arange(S * N).reshape(S, N)
    s_idx = R * S + S * N + np.arange(S)

    u_prev = c[:R]
    u = u_prev.copy()
    du_dtheta = np.zeros((R, Z))
    k_prev = np.zeros(R)
    dk_prev = np.zeros((R, Z))
    for m in range(4):
        cm = c.copy()
        cm[:R] = u_prev + RK4_A[m] * T_c * k_prev  # eq. (63)
        diff = cm[None, :] - rho  # (S, N): c_j − ρ_ij
        d2 = (diff**2).sum(axis=1)  # ‖C_m − ρ_i‖²
        psi = np.exp(-d2 / sigma**2)  # eq. (64)
        k = W @ psi  # K_{m,u_r} = Σ_i w_ri ψ_i  (eqs. 64–65)

        # eq. (76): direct partials of N_{u_r} at C_m
        dn = np.zeros((R, Z))
        dn_dc = np.zeros((R, N))
        for r in range(R):
            for i in range(S):
                dn[r, w_idx[r, i]] = psi[i]  # ∂N_r/∂w_ri = ψ_i
                for j in range(N):
                    # ∂N_r/∂ρ_ij = 2 w_ri ψ_i (c_j − ρ_ij)/σ_i²
                    dn[r, rho_idx[i, j]] = 2.0 * W[r, i] * psi[i] * diff[i, j] / sigma[i] ** 2
                # ∂N_r/∂σ_i = 2 w_ri ψ_i ‖c − ρ_i‖²/σ_i³, then ∂σ_i/∂s_i = sigmoid(s_i)
                dn[r, s_idx[i]] = 2.0 * W[r, i] * psi[i] * d2[i] / sigma[i] ** 3 * dsigma_ds[i]
            for j in range(N):
                dn_dc[r, j] = -sum(dn[r, rho_idx[i, j]] for i in range(S))  # ∂N_r/∂c_j = −Σ_i ∂N_r/∂ρ_ij

        # eq. (73)–(75): ∂K_m/∂Θ = ∂N/∂Θ + (∂N/∂c_{1..R}) · (∂c_{1..R}/∂K_{m−1}) · ∂K_{m−1}/∂Θ
        dk = dn.copy()
        if m > 0:
            dc_dk = RK4_A[m] * T_c  # ∂c_{r'}/∂K_{m−1,r'} (diagonal)
            for r in range(R):
                others = range(R) if cross_terms else (r,)
                for rp in others:
                    dk[r] += dn_dc[r, rp] * dc_dk * dk_prev[rp]
        u += T_c * DU_DK[m] * k  # eq. (62)
        du_dtheta += T_c * DU_DK[m] * dk  # eq. (72)
        k_prev, dk_prev = k, dk
    return u, du_dtheta


# ---- gradcheck ------------------------------------------------------------------------------
def test_rbf_forward_passes_gradcheck_wrt_features_and_theta():
    layout = RBFLayout(S=3, R=2, N=5)
    theta = random_theta(layout, 2, seed=0).requires_grad_(True)
    c = random_features(2, 5, seed=1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda cc, th: rbf_forward(layout, cc, th), (c, theta)), (
        "expected the autograd gradient of eq. (64) w.r.t. C and Θ to match finite differences"
    )


def test_rknn_control_law_passes_gradcheck_wrt_theta_and_features():
    ctrl = RKNNNetwork(n_u=2, n_features=6, neurons=3, T_c=0.7)
    theta = random_theta(ctrl.layout, 2, seed=2).requires_grad_(True)
    c = random_features(2, 6, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(ctrl.control, (theta, c)), (
        "expected the gradient of the RK-NN law (62)–(63) w.r.t. Θ and C to match finite differences"
    )


def three_tank_problem(batch: int, horizon: int = 5, seed: int = 0) -> PredictionProblem:
    """A K-step prediction problem of the three tanks near the steady state, references off it."""
    plant = ThreeTank()
    g = torch.Generator().manual_seed(seed)
    x0, u0 = plant.steady_state(batch, DT)
    x = x0 + 0.01 * torch.rand(batch, 3, generator=g, dtype=DT)
    r = 0.5 * torch.ones(batch, horizon, 2, dtype=DT) + 0.1 * torch.rand(
        batch, horizon, 2, generator=g, dtype=DT
    )
    return PredictionProblem(
        RKModel(plant),
        x,
        plant.nominal_params(batch, DT),
        r,
        plant.scale_u(u0),
        torch.full((2,), 0.1, dtype=DT),
    )


def test_residual_composed_with_controller_passes_gradcheck_wrt_theta_three_tanks():
    problem = three_tank_problem(batch=2)
    ctrl = RKNNNetwork(n_u=2, n_features=10, neurons=2, T_c=1.0)
    c = torch.cat([problem.u_prev, random_features(2, 8, seed=4)], dim=1)
    theta = random_theta(ctrl.layout, 2, seed=5, w_scale=0.2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda th: problem.residual(ctrl.control(th, c)), (theta,)), (
        "expected ∂ê/∂Θ (eq. 70) of the three-tank residual through the controller to match finite differences"
    )


# ---- ∂u/∂Θ against the paper's recursions ---------------------------------------------------
def du_dtheta(ctrl: RKNNNetwork, theta: torch.Tensor, c: torch.Tensor, method: str):
    """``(G, u)`` by torch.func (``"autograd"``) or by the controller's own recursion (``"analytic"``)."""
    if method == "autograd":
        return batched_jacobian(lambda th: ctrl.control(th, c), theta)
    u, g = ctrl.control_jacobian(theta, c)
    return g, u


@pytest.mark.parametrize("method", ["autograd", "analytic"])
@pytest.mark.parametrize(("R", "N", "S", "T_c"), [(2, 10, 2, 1.0), (2, 8, 3, 0.5), (1, 4, 2, 1.3)])
def test_du_dtheta_equals_paper_recursions_72_to_76_with_cross_terms(R, N, S, T_c, method):
    B = 3
    ctrl = RKNNNetwork(n_u=R, n_features=N, neurons=S, T_c=T_c)
    theta = random_theta(ctrl.layout, B, seed=10 + N)
    c = random_features(B, N, seed=20 + N)
    g, u = du_dtheta(ctrl, theta, c, method)
    for b in range(B):
        u_ref, g_ref = paper_control_and_jacobian(theta[b].numpy(), c[b].numpy(), S, R, N, T_c)
        np.testing.assert_allclose(
            u[b].numpy(), u_ref, rtol=1e-13, atol=1e-14, err_msg=f"env {b}: u[n] should equal eqs. (62)–(64)"
        )
        np.testing.assert_allclose(
            g[b].numpy(),
            g_ref,
            rtol=1e-11,
            atol=1e-13,
            err_msg=f"env {b}: ∂u/∂Θ should equal the recursions (72)–(76) with the full sum over r'",
        )


@pytest.mark.parametrize("tableau", ["rk4", "rk38", "heun", "midpoint", "euler"])
def test_analytic_du_dtheta_equals_torch_func_for_every_scheme_and_per_environment_T_c(tableau):
    # per-environment T_c (the vectorised sweep) and every RK scheme: the R × R coefficient recursion
    # of control_jacobian against reverse-mode autograd of the plain control law
    B = 4
    t_c = torch.tensor([[0.3], [1.0], [1.7], [2.5]], dtype=DT)
    ctrl = RKNNNetwork(n_u=2, n_features=10, neurons=3, T_c=t_c, tableau=tableau)
    theta = random_theta(ctrl.layout, B, seed=60, w_scale=0.5)
    c = random_features(B, 10, seed=61)
    g_ref, u_ref = du_dtheta(ctrl, theta, c, "autograd")
    g, u = du_dtheta(ctrl, theta, c, "analytic")
    torch.testing.assert_close(u, u_ref, rtol=1e-14, atol=1e-15)
    scale = g_ref.abs().amax(dim=(1, 2), keepdim=True)
    err = float(((g - g_ref).abs() / scale).max())
    assert err < 1e-13, f"{tableau}: analytic ∂u/∂Θ vs torch.func, relative error {err:.2e}"


@pytest.mark.parametrize("tableau", ["rk4", "rk38", "heun", "midpoint", "euler"])
@pytest.mark.parametrize("per_env_tc", [False, True])
def test_u_from_the_g_pass_is_bit_identical_to_the_control_law(tableau, per_env_tc):
    """The loop takes u⁻ from control_jacobian and the LM's trial u⁺ from control(); the gain ratio
    compares F at both, so the two must be the same function to the last bit, not just close."""
    B = 4
    t_c = torch.tensor([[0.3], [1.0], [1.7], [2.5]], dtype=DT) if per_env_tc else 1.3
    for R, N, S in ((2, 10, 2), (1, 4, 3), (3, 4, 5)):
        ctrl = RKNNNetwork(n_u=R, n_features=N, neurons=S, T_c=t_c, tableau=tableau)
        theta = random_theta(ctrl.layout, B, seed=62, w_scale=0.5)
        c = random_features(B, N, seed=63)
        u_g, _ = ctrl.control_jacobian(theta, c)
        assert torch.equal(u_g, ctrl.control(theta, c)), f"{tableau} R={R} N={N} S={S}"


def test_rbf_forward_jac_matches_central_finite_differences():
    # ∂K/∂Θ and ∂K/∂C of one subnet (eq. 64–65) against central differences, no autograd anywhere
    from rknn_torch.control.rbf import rbf_forward, rbf_forward_jac

    layout = RBFLayout(S=3, R=2, N=6)
    theta = random_theta(layout, 2, seed=62, w_scale=1.0)
    c = random_features(2, 6, seed=63)
    k, d_theta, d_c = rbf_forward_jac(layout, c, theta, n_in=6)
    torch.testing.assert_close(k, rbf_forward(layout, c, theta), rtol=1e-14, atol=1e-15)
    h = 1e-6
    for j in range(layout.Z):
        e = torch.zeros_like(theta)
        e[:, j] = h
        fd = (rbf_forward(layout, c, theta + e) - rbf_forward(layout, c, theta - e)) / (2 * h)
        torch.testing.assert_close(d_theta[:, :, j], fd, rtol=1e-6, atol=1e-8, msg=f"∂K/∂Θ_{j}")
    for j in range(6):
        e = torch.zeros_like(c)
        e[:, j] = h
        fd = (rbf_forward(layout, c + e, theta) - rbf_forward(layout, c - e, theta)) / (2 * h)
        torch.testing.assert_close(d_c[:, :, j], fd, rtol=1e-6, atol=1e-8, msg=f"∂K/∂C_{j}")


def test_paper_eq73_diagonal_form_misses_cross_terms_when_two_inputs():
    """A documented finding: for R = 2 the paper's eq. (73)–(75) is not the exact Jacobian.

    The exact ∂u/∂Θ (torch.func) matches the recursion with the sum over r' to ~1e-12 but
    differs from the diagonal-only recursion by far more than rounding. For R = 1 the two forms
    coincide (there is no r' ≠ r).
    """
    ctrl = RKNNNetwork(n_u=2, n_features=10, neurons=2, T_c=1.0)
    theta = random_theta(ctrl.layout, 1, seed=30, w_scale=1.0)
    c = random_features(1, 10, seed=31)
    g, _ = batched_jacobian(lambda th: ctrl.control(th, c), theta)
    g = g[0].numpy()
    _, g_full = paper_control_and_jacobian(theta[0].numpy(), c[0].numpy(), 2, 2, 10, 1.0, cross_terms=True)
    _, g_diag = paper_control_and_jacobian(theta[0].numpy(), c[0].numpy(), 2, 2, 10, 1.0, cross_terms=False)
    err_full = np.abs(g - g_full).max() / np.abs(g).max()
    err_diag = np.abs(g - g_diag).max() / np.abs(g).max()
    assert err_full < 1e-12, f"expected the recursion with cross terms to be exact, rel. error {err_full:.2e}"
    assert err_diag > 1e-3, (
        f"expected the paper's diagonal-only eq. (73) to miss the r' ≠ r terms for R = 2, "
        f"but it matched to {err_diag:.2e}"
    )

    ctrl1 = RKNNNetwork(n_u=1, n_features=5, neurons=2, T_c=1.0)
    theta1 = random_theta(ctrl1.layout, 1, seed=32, w_scale=1.0)
    c1 = random_features(1, 5, seed=33)
    g1, _ = batched_jacobian(lambda th: ctrl1.control(th, c1), theta1)
    _, g1_diag = paper_control_and_jacobian(theta1[0].numpy(), c1[0].numpy(), 2, 1, 5, 1.0, cross_terms=False)
    np.testing.assert_allclose(
        g1[0].numpy(), g1_diag, rtol=1e-11, atol=1e-13, err_msg="for R = 1 eq. (73) as printed is exact"
    )


def test_theta_layout_is_w_row_major_then_rho_row_major_then_raw_widths():
    layout = RBFLayout(S=2, R=3, N=4)
    theta = torch.arange(layout.Z, dtype=DT).unsqueeze(0)
    w, rho, sigma = layout.split(theta)
    assert w[0, 1, 0].item() == 2.0, "expected w_{2,1} at flat index S·1 + 0 = 2 (W row-major R×S, eq. 68)"
    assert rho[0, 1, 2].item() == 6 + 4 + 2, "expected ρ_{2,3} at R·S + N·1 + 2 (ρ row-major S×N)"
    expected_sigma = SIGMA_MIN + np.log1p(np.exp(np.array([14.0, 15.0])))
    np.testing.assert_allclose(
        sigma[0].numpy(), expected_sigma, rtol=1e-14, err_msg="σ = σ_min + softplus(s)"
    )
    assert layout.Z == 2 * (3 + 4 + 1), "expected Z = S (R + N + 1)"


# ---- σ stays positive -----------------------------------------------------------------------
@pytest.mark.parametrize("s", [-1e3, -50.0, 0.0, 1e3])
def test_sigma_stays_positive_and_outputs_finite_for_any_raw_width(s):
    ctrl = RKNNNetwork(n_u=2, n_features=6, neurons=2, T_c=1.0)
    theta = random_theta(ctrl.layout, 2, seed=40)
    theta[:, -2:] = s
    sigma = sigma_from_raw(theta[:, -2:])
    assert bool((sigma >= SIGMA_MIN).all()), f"expected σ ≥ σ_min = {SIGMA_MIN} for s = {s}, got {sigma}"
    c = random_features(2, 6, seed=41)
    for method in ("autograd", "analytic"):
        g, u = du_dtheta(ctrl, theta, c, method)
        assert bool(torch.isfinite(u).all()), f"expected a finite u[n] for s = {s}"
        assert bool(torch.isfinite(g).all()), f"expected a finite ∂u/∂Θ ({method}) for s = {s}"


def test_join_then_split_recovers_weights_and_widths():
    layout = RBFLayout(S=3, R=2, N=4)
    g = torch.Generator().manual_seed(50)
    w = torch.randn(2, 2, 3, generator=g, dtype=DT)
    rho = torch.randn(2, 3, 4, generator=g, dtype=DT)
    sigma = 0.01 + torch.rand(2, 3, generator=g, dtype=DT) * 3
    w2, rho2, sigma2 = layout.split(layout.join(w, rho, sigma))
    torch.testing.assert_close(w2, w, rtol=0, atol=0, msg="W should survive join/split exactly")
    torch.testing.assert_close(rho2, rho, rtol=0, atol=0, msg="ρ should survive join/split exactly")
    torch.testing.assert_close(sigma2, sigma, rtol=1e-12, atol=0, msg="σ should survive softplus inversion")


# ---- features C[n] --------------------------------------------------------------------------
@pytest.mark.parametrize(("plant", "n_expected"), [("three_tank", 10), ("van_de_vusse", 8)])
def test_paper_feature_lists_give_n_features_of_section_5(plant, n_expected):
    spec = FeatureSpec(PLANTS[plant].features, n_y=2, n_u=2)
    assert spec.n_features == n_expected, f"expected N = {n_expected} for {plant} (section 5)"


def test_features_put_u_prev_first_and_match_hand_computed_errors():
    spec = FeatureSpec(ThreeTank.features, n_y=2, n_u=2)
    u_prev = torch.tensor([[0.3, 0.7]], dtype=DT)
    y = torch.tensor([[0.1, -0.2]], dtype=DT)
    r = torch.tensor([[0.5, 0.4]], dtype=DT)
    # e[n] = r − y = (0.4, 0.6); e[n−1] = (0.5, 0.9); e[n−2] = (0.8, 1.0)
    e_hist = torch.tensor([[[0.4, 0.6], [0.5, 0.9], [0.8, 1.0]]], dtype=DT)
    c = spec.build(u_prev, y, r, e_hist)
    # u1 u2 | y1 y2 de1 e1 d2e1 de2 e2 d2e2
    # de1 = 0.4 − 0.5 = −0.1; d2e1 = 0.4 − 1.0 + 0.8 = 0.2
    # de2 = 0.6 − 0.9 = −0.3; d2e2 = 0.6 − 1.8 + 1.0 = −0.2
    expected = [0.3, 0.7, 0.1, -0.2, -0.1, 0.4, 0.2, -0.3, 0.6, -0.2]
    np.testing.assert_allclose(
        c[0].numpy(), expected, rtol=0, atol=1e-15, err_msg="C[n] = [u[n−1]; y1 y2 de1 e1 d2e1 de2 e2 d2e2]"
    )

    spec_v = FeatureSpec(VanDeVusse.features, n_y=2, n_u=2)
    cv = spec_v.build(u_prev, y, r, e_hist)
    np.testing.assert_allclose(
        cv[0].numpy(),
        [0.3, 0.7, 0.1, -0.2, -0.1, 0.2, -0.3, -0.2],
        rtol=0,
        atol=1e-15,
        err_msg="C[n] = [u[n−1]; y1 y2 de1 d2e1 de2 d2e2] for Van de Vusse",
    )

    spec_r = FeatureSpec(("r2", "e2"), n_y=2, n_u=2)
    np.testing.assert_allclose(
        spec_r.build(u_prev, y, r, e_hist)[0].numpy(), [0.3, 0.7, 0.4, 0.6], atol=1e-15, err_msg="r2, e2"
    )


def test_preview_error_features_are_hand_computed_references_ahead_minus_the_output():
    spec = FeatureSpec(("e1", "pe1_1", "pe2_3", "pe1_3"), n_y=2, n_u=2)
    assert spec.preview_steps == 3 and spec.n_features == 6
    u_prev = torch.tensor([[0.3, 0.7]], dtype=DT)
    y = torch.tensor([[0.1, -0.2]], dtype=DT)
    r = torch.tensor([[0.5, 0.4]], dtype=DT)
    e_hist = torch.tensor([[[0.4, 0.6], [0.5, 0.9], [0.8, 1.0]]], dtype=DT)
    # r[n+1..n+3]: r1 = 0.5, 0.5, 0.9 (a step at n+3), r2 = 0.4, 0.4, 0.4
    ahead = torch.tensor([[[0.5, 0.4], [0.5, 0.4], [0.9, 0.4]]], dtype=DT)
    c = spec.build(u_prev, y, r, e_hist, ahead)
    # pe1_1 = 0.5 − 0.1; pe2_3 = 0.4 + 0.2; pe1_3 = 0.9 − 0.1
    np.testing.assert_allclose(c[0].numpy(), [0.3, 0.7, 0.4, 0.4, 0.6, 0.8], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="preview 3 steps; given the references of 2"):
        spec.build(u_prev, y, r, e_hist, ahead[:, :2])
    with pytest.raises(ValueError, match="preview 3 steps"):
        spec.build(u_prev, y, r, e_hist)
    assert FeatureSpec(ThreeTank.features, n_y=2, n_u=2).preview_steps == 0
    assert preview_features(2, 2) == ("pe1_1", "pe1_2", "pe2_1", "pe2_2")


def test_a_preview_beyond_the_horizon_is_refused_before_any_work():
    from rknn_torch.config import ConfigError, RKNNConfig

    cfg = RKNNConfig()
    cfg.controller.features = ["y1", "pe1_6"]
    with pytest.raises(ConfigError, match="preview 6 steps, beyond the horizon controller.horizon = 5"):
        cfg.validate(ThreeTank())


@pytest.mark.parametrize("bad", ["x1", "e0", "de", "u1", "d3e1", "pe1", "pe1_0", "pe0_2", "pe1_x"])
def test_bad_feature_name_raises_value_error_naming_it(bad):
    with pytest.raises(ValueError, match=repr(bad)):
        FeatureSpec(("y1", bad), n_y=2, n_u=2)


@pytest.mark.parametrize("bad", ["y3", "d2e3", "e10", "pe3_1"])
def test_feature_output_index_beyond_n_y_raises_value_error_naming_it(bad):
    with pytest.raises(ValueError, match=repr(bad)):
        FeatureSpec(("y1", bad), n_y=2, n_u=2)


def test_duplicate_features_raise_value_error():
    with pytest.raises(ValueError, match="duplicates"):
        FeatureSpec(("y1", "y1"), n_y=2, n_u=2)

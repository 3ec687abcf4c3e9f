"""Levenberg–Marquardt adaptation of Θ (paper eqs. 3, 69–70) and the correction δu (eqs. 9–13).

References: the full Jacobian J = ∂ê/∂Θ is formed explicitly, one environment at a time, with
plain reverse-mode autograd (``torch.autograd.functional.jacobian``, not the torch.func code under
test) and checked against central differences; the LM step is then solved in numpy from the
Z × Z normal equations ``ΔΘ = −(JᵀJ + μI)⁻¹ Jᵀ ê``. δu is compared with numpy least squares.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import one_sample

from rknn_torch.control.lm import LMConfig, LMState, lm_direction, lm_update
from rknn_torch.control.network import RKNNNetwork
from rknn_torch.control.objective import PredictionProblem, correction, objective
from rknn_torch.model import RKModel
from rknn_torch.plants import make_plant

DT = torch.float64
PLANTS = ("three_tank", "van_de_vusse")
HORIZON = 5
# "Reasonable" damping ≈ 1e-2·‖J‖² of the fixture problems: ‖J‖ ≈ 0.4 (three tanks) but ≈ 50–340
# for Van de Vusse (scaled T reacts strongly to u). With μ = 1e-2 the Van de Vusse step of seed 3,
# env 0, is essentially Gauss–Newton and overshoots (predicted −7.9, actual +94.6 in F).
REASONABLE_MU = {"three_tank": 1e-2, "van_de_vusse": 1e2}


# ---- fixtures -----------------------------------------------------------------------------
def make_case(plant_name: str, batch: int = 3, seed: int = 0, ref_offset: float = 0.3):
    """A controller, Θ, C[n] and a fixed K-step prediction problem near the plant's steady state.

    Returns ``(controller, problem, theta (B, Z), c (B, N))``; everything scaled as in the loop.
    """
    plant = make_plant(plant_name)
    g = torch.Generator().manual_seed(seed)
    n_feat = 2 + len(plant.controller_features())
    ctrl = RKNNNetwork(n_u=2, n_features=n_feat, neurons=2, T_c=1.0)
    x0, u0 = plant.steady_state(batch, DT)
    x = x0 * (1.0 + 0.002 * torch.randn(batch, 3, generator=g, dtype=DT))
    u_prev = plant.scale_u(u0)
    r = ref_offset + 0.1 * torch.rand(batch, HORIZON, 2, generator=g, dtype=DT)  # scaled references
    problem = PredictionProblem(
        RKModel(plant), x, plant.nominal_params(batch, DT), r, u_prev, torch.full((2,), 0.1, dtype=DT)
    )
    omega = 0.3 * torch.randn(batch, n_feat - 2, generator=g, dtype=DT)
    c = torch.cat([u_prev, omega], dim=1)
    S, R, N = 2, 2, n_feat
    w = 0.05 * torch.randn(batch, R * S, generator=g, dtype=DT)
    rho = c.unsqueeze(1).expand(-1, S, -1).reshape(batch, S * N)  # centres around C[n] ...
    rho = rho + 0.5 * torch.randn(batch, S * N, generator=g, dtype=DT)  # ... so that ψ = O(1)
    s = torch.full((batch, S), 1.5, dtype=DT)
    theta = torch.cat([w, rho, s], dim=1)
    return ctrl, problem, theta, c


def explicit_jacobian(ctrl, problem, theta, c, b: int) -> tuple[np.ndarray, np.ndarray]:
    """``(J (QK+R, Z), ê (QK+R,))`` of environment b by plain autograd, composed end to end."""
    sp = one_sample(problem, b)
    cb = c[b : b + 1]

    def fn(th: torch.Tensor) -> torch.Tensor:
        return sp.residual(ctrl.control(th.unsqueeze(0), cb))[0]

    th = theta[b].clone()
    j = torch.autograd.functional.jacobian(fn, th)
    return j.numpy(), fn(th).detach().numpy()


def reference_step(j: np.ndarray, e: np.ndarray, mu: float) -> np.ndarray:
    """``ΔΘ = −(JᵀJ + μI)⁻¹ Jᵀ ê`` from the Z × Z normal equations (eq. 69), numpy."""
    Z = j.shape[1]
    return -np.linalg.solve(j.T @ j + mu * np.eye(Z), j.T @ e)


def reference_step_svd(j: np.ndarray, e: np.ndarray, mu: float) -> np.ndarray:
    """The same step through the SVD ``J = U diag(s) Vᵀ``: ``ΔΘ = −V diag(s/(s²+μ)) Uᵀ ê``.

    Algebraically identical to :func:`reference_step`, but it never forms JᵀJ, so it stays accurate
    when ``cond(JᵀJ + μI) = 1 + s_max²/μ`` is large (Van de Vusse: s_max ≈ 100, μ = 1e-3 → 1e7).
    """
    u, s, vt = np.linalg.svd(j, full_matrices=False)
    return -vt.T @ ((s / (s * s + mu)) * (u.T @ e))


# ---- the reference Jacobian itself ----------------------------------------------------------
@pytest.mark.parametrize("plant", PLANTS)
def test_explicit_jacobian_agrees_with_central_differences(plant):
    ctrl, problem, theta, c = make_case(plant, batch=1, seed=1)
    j, _ = explicit_jacobian(ctrl, problem, theta, c, 0)
    h = 1e-6
    fd = np.zeros_like(j)
    for k in range(theta.shape[1]):
        tp, tm = theta.clone(), theta.clone()
        tp[0, k] += h
        tm[0, k] -= h
        ep = problem.residual(ctrl.control(tp, c))[0].numpy()
        em = problem.residual(ctrl.control(tm, c))[0].numpy()
        fd[:, k] = (ep - em) / (2 * h)
    err = np.abs(fd - j).max() / np.abs(j).max()
    assert err < 1e-6, f"expected the autograd J to match central differences to 1e-6 relative, got {err:.2e}"


# ---- structured = full = explicit Z × Z -----------------------------------------------------
@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("mu", [1e-3, 1e-1, 1e1])
def test_structured_lm_step_equals_full_jacobian_step_and_explicit_normal_equations(plant, mu):
    """Structured (R × R), full (Z × Z by torch.func) and the explicit-J references all agree.

    Measured (seed 2): structured vs the SVD reference ≤ 2e-11 relative with torch.func's J_m and
    G, ≤ 1.4e-10 with the analytic ones (they differ from autograd's at 1e-15, which the R × R
    solve amplifies by its condition number for Van de Vusse at μ = 1e-3), held to 1e-9; anything
    that solves the Z × Z normal equations (the code's ``"full"`` path, numpy's solve) loses
    accuracy in proportion to cond(JᵀJ + μI) — up to 3e-10 for Van de Vusse at μ = 1e-3 — so those
    are held to 1e-10 + 10·ε_mach·cond.
    """
    ctrl, problem, theta, c = make_case(plant, batch=3, seed=2)
    u = ctrl.control(theta, c)
    e, jm = problem.residual_and_jacobian(u)
    mu_t = torch.full((3,), mu, dtype=DT)
    d_s, elin_s = lm_direction(ctrl, problem, theta, c, e, jm, mu_t, "structured")
    d_f, elin_f = lm_direction(ctrl, problem, theta, c, e, jm, mu_t, "full")
    for b in range(3):
        j, e_ref = explicit_jacobian(ctrl, problem, theta, c, b)
        np.testing.assert_allclose(e[b].numpy(), e_ref, rtol=1e-13, atol=1e-15, err_msg="ê at u⁻")
        d_ref = reference_step_svd(j, e_ref, mu)
        d_normal = reference_step(j, e_ref, mu)
        scale = np.linalg.norm(d_ref)
        cond = 1.0 + np.linalg.norm(j, 2) ** 2 / mu
        tol_normal = 1e-10 + 10 * np.finfo(float).eps * cond
        checks = (
            ("structured", d_s[b].numpy(), 1e-9),
            ("full", d_f[b].numpy(), tol_normal),
            ("numpy normal-equations", d_normal, tol_normal),
        )
        for name, d, tol in checks:
            rel = np.linalg.norm(d - d_ref) / scale
            assert rel < tol, (
                f"{plant}, μ = {mu}, env {b}: expected the {name} LM step to equal "
                f"−(JᵀJ+μI)⁻¹Jᵀê to {tol:.1e} relative, got {rel:.2e}"
            )
        rel_sf = np.linalg.norm(d_s[b].numpy() - d_f[b].numpy()) / scale
        assert rel_sf < tol_normal, f"expected structured = full to {tol_normal:.1e}, got {rel_sf:.2e}"
        for name, elin in (("structured", elin_s), ("full", elin_f)):
            np.testing.assert_allclose(
                elin[b].numpy(),
                e_ref + j @ d_ref,
                rtol=1e-9,
                atol=1e-10 * np.abs(e_ref).max(),
                err_msg=f"{name}: the linearised residual should be ê + JΔΘ",
            )


# ---- one LM step reduces F ------------------------------------------------------------------
@pytest.mark.parametrize("plant", PLANTS)
def test_one_lm_step_reduces_the_objective(plant):
    ctrl, problem, theta, c = make_case(plant, batch=3, seed=3)
    cfg = LMConfig(damping="absolute", max_step=0.0, mu0=REASONABLE_MU[plant], iterations=1)
    state = LMState.new(3, cfg, DT, "cpu")
    f_old = (problem.residual(ctrl.control(theta, c)) ** 2).sum(-1)
    res = lm_update(ctrl, problem, theta, c, state, cfg)
    f_new = (problem.residual(ctrl.control(res.theta, c)) ** 2).sum(-1)
    assert bool(res.accepted.all()), f"expected every environment to accept the step, got {res.accepted}"
    assert bool((f_new < f_old).all()), f"expected F to decrease, got {f_old.tolist()} -> {f_new.tolist()}"
    torch.testing.assert_close(res.F, f_new, rtol=1e-12, atol=0, msg="LMResult.F should be F at Θ⁺")
    torch.testing.assert_close(res.u, ctrl.control(res.theta, c), rtol=0, atol=0, msg="u⁺ = f_NN(Θ⁺, C)")


# ---- adaptive μ -----------------------------------------------------------------------------
@pytest.mark.parametrize("plant", PLANTS)
def test_rejected_step_raises_mu_by_nu_and_keeps_theta(plant, monkeypatch):
    ctrl, problem, theta, c = make_case(plant, batch=2, seed=4)
    cfg = LMConfig(damping="absolute", max_step=0.0, mu0=1e-2, iterations=1)
    state = LMState.new(2, cfg, DT, "cpu")
    u = ctrl.control(theta, c)
    e, jm = problem.residual_and_jacobian(u)
    # After the direction is computed from the true ê, J_m, make the trial objective worse than
    # F(Θ⁻): the actual reduction is negative, so the step must be rejected.
    true_residual = problem.residual
    monkeypatch.setattr(problem, "residual", lambda uu: true_residual(uu) + 10.0)
    mu0, nu0 = state.mu.clone(), state.nu.clone()
    res = lm_update(ctrl, problem, theta, c, state, cfg, u=u, e=e, jm=jm)
    assert not bool(res.accepted.any()), "expected the step to be rejected when F grows"
    torch.testing.assert_close(res.theta, theta, rtol=0, atol=0, msg="a rejected step must keep Θ⁻")
    torch.testing.assert_close(state.mu, mu0 * nu0, rtol=1e-15, atol=0, msg="expected μ ← μ·ν on rejection")
    torch.testing.assert_close(state.nu, 2 * nu0, rtol=0, atol=0, msg="expected ν to double on rejection")
    assert state.rejected.tolist() == [1, 1], f"expected one counted rejection each, got {state.rejected}"
    # a second rejection in a row grows μ by the doubled ν
    res = lm_update(ctrl, problem, theta, c, state, cfg, u=u, e=e, jm=jm)
    torch.testing.assert_close(state.mu, mu0 * nu0 * 2 * nu0, rtol=1e-15, atol=0, msg="μ·ν·2ν after two")


@pytest.mark.parametrize("plant", PLANTS)
def test_passing_g_gives_the_step_that_computing_it_gives(plant):
    """The loop hands the LM the G = ∂u/∂Θ it got with u⁻ (one control_jacobian pass); the update
    must be the one lm_update computes on its own, bit for bit."""
    ctrl, problem, theta, c = make_case(plant, batch=3, seed=6)
    cfg = LMConfig(iterations=2)
    u, g = ctrl.control_jacobian(theta, c)
    e, jm = problem.residual_and_jacobian(u)
    runs = []
    for given in (None, g):
        state = LMState.new(3, cfg, DT, "cpu")
        res = lm_update(ctrl, problem, theta, c, state, cfg, u=u, e=e, jm=jm, g=given)
        runs.append((res.theta, res.u, state.mu.clone()))
    for a, b in zip(*runs, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_overshooting_step_from_tiny_mu_is_rejected_naturally():
    """Van de Vusse, seed 3, env 0, μ = 1e-2: the near-Gauss–Newton step overshoots (measured:
    predicted reduction 7.9, actual −94.6), so the gain ratio is negative without any patching."""
    ctrl, problem, theta, c = make_case("van_de_vusse", batch=3, seed=3)
    cfg = LMConfig(damping="absolute", max_step=0.0, mu0=1e-2, iterations=1)
    state = LMState.new(3, cfg, DT, "cpu")
    res = lm_update(ctrl, problem, theta, c, state, cfg)
    assert not bool(res.accepted[0]), "expected env 0's overshooting step to be rejected"
    torch.testing.assert_close(res.theta[0], theta[0], rtol=0, atol=0, msg="rejected: Θ⁻ kept")
    assert state.mu[0].item() == pytest.approx(2.0 * cfg.mu0, rel=1e-15), "expected μ ← μ·ν = 2μ"
    assert bool(res.accepted[1:].all()), "envs 1, 2 accept (a per-environment decision)"
    assert bool((state.mu[1:] < cfg.mu0).all()), "accepted envs lower μ"


@pytest.mark.parametrize("plant", PLANTS)
def test_accepted_step_lowers_mu_by_nielsen_factor(plant):
    ctrl, problem, theta, c = make_case(plant, batch=3, seed=5)
    mu0 = REASONABLE_MU[plant]
    cfg = LMConfig(damping="absolute", max_step=0.0, mu0=mu0, iterations=1)
    state = LMState.new(3, cfg, DT, "cpu")
    state.nu = torch.full((3,), 8.0, dtype=DT)  # as after two rejections: must reset to 2
    res = lm_update(ctrl, problem, theta, c, state, cfg)
    assert bool(res.accepted.all()), "expected the step to be accepted"
    factors = []
    for b in range(3):
        j, e = explicit_jacobian(ctrl, problem, theta, c, b)
        d = reference_step_svd(j, e, mu0)
        f_old = e @ e
        e_new = one_sample(problem, b).residual(
            ctrl.control(theta[b : b + 1] + torch.from_numpy(d), c[b : b + 1])
        )
        f_new = float((e_new**2).sum())
        pred = f_old - np.sum((e + j @ d) ** 2)
        ratio = (f_old - f_new) / pred
        factor = max(1 / 3, 1 - (2 * ratio - 1) ** 3)
        got = state.mu[b].item() / mu0
        assert 1 / 3 - 1e-12 <= got < 1, f"env {b}: expected μ to decrease by a factor in [1/3, 1), got {got}"
        factors.append(factor)
        assert got == pytest.approx(factor, rel=1e-8), (
            f"env {b}: expected Nielsen's factor max(1/3, 1 − (2ρ−1)³) = {factor:.6g} with gain ratio "
            f"ρ = {ratio:.6g}, got {got:.6g}"
        )
    if plant == "three_tank":  # measured factors 0.473, 0.340, 1/3: the unclamped branch is exercised
        assert max(factors) > 0.4, f"fixture should give a gain ratio away from 1, factors {factors}"
    assert state.nu.tolist() == [2.0] * 3, f"expected ν to reset to 2 on acceptance, got {state.nu}"


def test_environments_with_objective_below_epsilon_keep_theta_and_mu():
    ctrl, problem, theta, c = make_case("three_tank", batch=2, seed=6)
    problem.r[1] += 2.0  # env 1 far from its reference: larger F
    f = objective(problem.residual(ctrl.control(theta, c)))
    assert f[1] > 2 * f[0]
    eps = float(f[0] + f[1]) / 2
    cfg = LMConfig(damping="absolute", max_step=0.0, mu0=1e-2, iterations=1, epsilon=eps)
    state = LMState.new(2, cfg, DT, "cpu")
    res = lm_update(ctrl, problem, theta, c, state, cfg)
    assert res.active.tolist() == [False, True], f"expected only env 1 active (F > ε), got {res.active}"
    torch.testing.assert_close(res.theta[0], theta[0], rtol=0, atol=0, msg="F ≤ ε: Θ must be kept")
    assert state.mu[0].item() == cfg.mu0, f"F ≤ ε: μ must be kept, got {state.mu[0].item()}"
    assert state.nu[0].item() == 2.0 and state.rejected[0].item() == 0, "F ≤ ε: no LM event at all"
    assert not torch.equal(res.theta[1], theta[1]), "env 1 (F > ε) should have been adapted"
    assert state.mu[1].item() != cfg.mu0, "env 1 (F > ε) should have a new μ"


# ---- δu (eqs. 10–13) ------------------------------------------------------------------------
def test_correction_equals_least_squares_for_well_conditioned_jm():
    g = torch.Generator().manual_seed(7)
    jm = torch.randn(4, 12, 2, generator=g, dtype=DT)
    e = torch.randn(4, 12, generator=g, dtype=DT)
    for b in range(4):
        a = jm[b].numpy()
        ref = -np.linalg.solve(a.T @ a, a.T @ e[b].numpy())  # −(J_mᵀJ_m)⁻¹J_mᵀê (eq. 13)
        np.testing.assert_allclose(
            correction(e, jm, reg=0.0)[b].numpy(), ref, rtol=1e-12, err_msg="δu without regularisation"
        )
        np.testing.assert_allclose(
            correction(e, jm)[b].numpy(), ref, rtol=1e-6, err_msg="δu with the default tiny regularisation"
        )


def test_correction_is_finite_when_an_input_has_no_effect_and_lambda_is_zero():
    # QK = 10 prediction rows + R = 2 rows of √λ = 0: J_m's second column is zero, J_mᵀJ_m singular.
    g = torch.Generator().manual_seed(8)
    jm = torch.zeros(1, 12, 2, dtype=DT)
    jm[0, :10, 0] = torch.randn(10, generator=g, dtype=DT)
    e = torch.randn(1, 12, generator=g, dtype=DT)
    du = correction(e, jm)
    assert bool(torch.isfinite(du).all()), f"expected a finite δu for a singular J_mᵀJ_m, got {du}"
    assert du[0, 1].item() == 0.0, "the input with no effect should get no correction"
    col = jm[0, :, 0].numpy()
    ref = -(col @ e[0].numpy()) / (col @ col)
    assert du[0, 0].item() == pytest.approx(ref, rel=1e-6), "the other input: its own least-squares δu"


@pytest.mark.parametrize("plant", PLANTS)
def test_relative_damping_is_mu_times_mean_curvature(plant):
    """damping="relative" solves (JᵀJ + μ(trace(JᵀJ)/Z + floor) I) ΔΘ = −Jᵀê with the explicit J."""
    ctrl, problem, theta, c = make_case(plant, batch=2, seed=7)
    u = ctrl.control(theta, c)
    e_all, jm = problem.residual_and_jacobian(u)
    mu = torch.tensor([0.3, 3.0], dtype=DT)
    floor = 1e-6
    d_struct, _ = lm_direction(ctrl, problem, theta, c, e_all, jm, mu, "structured", "relative", 0.0, floor)
    d_full, _ = lm_direction(ctrl, problem, theta, c, e_all, jm, mu, "full", "relative", 0.0, floor)
    for b in range(2):
        j, e = explicit_jacobian(ctrl, problem, theta, c, b)
        lam = float(mu[b]) * (np.trace(j.T @ j) / j.shape[1] + floor)
        d = reference_step_svd(j, e, lam)
        np.testing.assert_allclose(d_struct[b].numpy(), d, rtol=1e-9, atol=1e-12 * np.abs(d).max())
        np.testing.assert_allclose(d_full[b].numpy(), d, rtol=1e-7, atol=1e-10 * np.abs(d).max())


def test_step_cap_limits_the_norm_and_keeps_the_direction():
    ctrl, problem, theta, c = make_case("three_tank", batch=2, seed=1)
    u = ctrl.control(theta, c)
    e, jm = problem.residual_and_jacobian(u)
    mu = torch.full((2,), 1e-3, dtype=DT)
    free, _ = lm_direction(ctrl, problem, theta, c, e, jm, mu, "structured", "absolute", 0.0)
    cap = 0.5 * float(free.norm(dim=-1).min())
    capped, _ = lm_direction(ctrl, problem, theta, c, e, jm, mu, "structured", "absolute", cap)
    torch.testing.assert_close(capped.norm(dim=-1), torch.full((2,), cap, dtype=DT), rtol=1e-12, atol=0)
    cos = (capped * free).sum(-1) / (capped.norm(dim=-1) * free.norm(dim=-1))
    torch.testing.assert_close(cos, torch.ones(2, dtype=DT), rtol=1e-12, atol=0)


# ---- analytic J_m (eqs. 11, 50–55) ---------------------------------------------------------------
@pytest.mark.parametrize("plant_name", PLANTS)
def test_analytic_residual_jacobian_equals_torch_func_with_active_bounds_and_per_env_weights(plant_name):
    """J_m from the RK sensitivity recursions against torch.func of the residual, with inputs
    inside, above and below [0, 1] (the bound-penalty rows switch on) and per-environment √λ, √κ."""
    _, problem, _, _ = make_case(plant_name, batch=4, seed=7)
    B = 4
    if plant_name == "three_tank":
        u = torch.tensor([[0.4, 0.6], [1.02, 0.5], [0.3, -0.01], [-0.02, 1.03]], dtype=DT)
    else:  # F/V within the RK4-stable range (≲ 220 1/h, see the plant); Q may leave its bounds
        u = problem.u_prev + torch.tensor([[0.01, 0.02], [0.0, 0.5], [-0.05, -0.6], [0.02, 0.0]], dtype=DT)
        u[1, 1], u[2, 1], u[3, 0] = 1.02, -0.01, -0.004  # Q > 0, Q < −1000, F/V < 0
    variants = {
        "shared": problem,
        "per-env": dataclasses.replace(
            problem,
            sqrt_lam=torch.linspace(0.05, 0.4, B, dtype=DT).unsqueeze(1).expand(B, 2),
            sqrt_bound=torch.linspace(1.0, 20.0, B, dtype=DT).unsqueeze(1),
        ),
        "no bound rows": dataclasses.replace(problem, sqrt_bound=0.0),
    }
    for what, prob in variants.items():
        e, jm = prob.residual_and_jacobian(u)
        ref = dataclasses.replace(prob, derivatives="autograd")
        e_ref, jm_ref = ref.residual_and_jacobian(u)
        assert jm.shape == jm_ref.shape, what
        torch.testing.assert_close(e, e_ref, rtol=1e-12, atol=1e-13, msg=f"{what}: ê")
        torch.testing.assert_close(e, prob.residual(u), rtol=1e-12, atol=1e-13, msg=f"{what}: ê = residual()")
        scale = jm_ref.abs().amax(dim=(1, 2), keepdim=True)
        err = float(((jm - jm_ref).abs() / scale).max())
        assert err < 1e-12, f"{plant_name} {what}: analytic J_m vs torch.func, relative error {err:.1e}"


def test_unknown_derivatives_setting_is_refused():
    _, problem, _, _ = make_case("three_tank", batch=1)
    with pytest.raises(ValueError, match="derivatives"):
        dataclasses.replace(problem, derivatives="symbolic")


# ---- the model's input margin and the terminal steady-state rows -----------------------------
def test_the_model_predicts_with_the_input_clamped_to_its_margin_and_its_jacobian_is_cut_there():
    """Past [−m, 1 + m] the prediction is that of the clamped input (reference: predicting at the
    clamped input directly) and its rows of J_m are zero; inside, J_m equals torch.func's."""
    _, problem, _, _ = make_case("three_tank", batch=3, seed=2)
    m = 0.1
    prob = dataclasses.replace(problem, input_margin=m)
    u = torch.tensor([[0.4, 0.6], [1.3, 0.5], [0.3, -0.2]], dtype=DT)
    clamped = torch.tensor([[0.4, 0.6], [1.1, 0.5], [0.3, -0.1]], dtype=DT)
    unclamped = dataclasses.replace(problem, input_margin=None)
    torch.testing.assert_close(prob.predict(u), unclamped.predict(clamped), rtol=0, atol=0)
    e, jm = prob.residual_and_jacobian(u)
    K, Q = problem.r.shape[1], problem.r.shape[2]
    pred = jm[:, : Q * K]
    assert float(pred[1, :, 0].abs().max()) == 0.0, "u₁ of env 1 lies past 1 + m: no prediction rows"
    assert float(pred[2, :, 1].abs().max()) == 0.0, "u₂ of env 2 lies below −m: no prediction rows"
    assert float(pred[0].abs().min(dim=0).values.min()) > 0, "env 0 is inside: its rows stay"
    e_ref, jm_ref = dataclasses.replace(prob, derivatives="autograd").residual_and_jacobian(u)
    torch.testing.assert_close(e, e_ref, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(jm, jm_ref, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("plant_name", PLANTS)
def test_terminal_rows_hold_the_steady_state_error_and_their_implicit_derivative(plant_name):
    """The steady state the terminal rows use solves f(x, u, θ) = 0 (reference: scipy's fsolve on
    the plant's numpy right-hand side), and their J_m rows — the implicit-function derivative
    ∂g/∂u − H f_x⁻¹ f_u — match central differences of the residual itself."""
    from scipy.optimize import fsolve

    _, problem, _, _ = make_case(plant_name, batch=2, seed=4)
    plant = problem.model.plant
    w = 4.0
    u = problem.u_prev + torch.tensor([[0.02, -0.01], [-0.01, 0.02]], dtype=DT)
    prob = dataclasses.replace(problem, sqrt_terminal=w**0.5)
    x_ss, ok = prob.steady(u, iterations=8)
    assert bool(ok.all()), "Newton from the current state converges this close to the steady state"
    u_phys = plant.unscale_u(u)
    for b in range(2):

        def rhs(x, b=b):
            xt = torch.tensor(x, dtype=DT).unsqueeze(0)
            return plant.f(xt, u_phys[b : b + 1], problem.p[b : b + 1])[0].numpy()

        ref = fsolve(rhs, problem.x[b].numpy(), xtol=1e-13)
        np.testing.assert_allclose(x_ss[b].numpy(), ref, rtol=1e-8)
    # the rows: r_K − y_ss, scaled, times √w
    Q, K = problem.r.shape[2], problem.r.shape[1]
    e, jm = prob.residual_and_jacobian(u)
    y_ss = plant.scale_y(plant.g(x_ss, u_phys))
    rows = e[:, -Q:]
    torch.testing.assert_close(rows, w**0.5 * (problem.r[:, -1] - y_ss), rtol=1e-8, atol=1e-10)
    assert e.shape[1] == Q * K + 2 + Q
    h = 1e-7
    fd = torch.zeros(2, Q, 2, dtype=DT)
    for k in range(2):
        up, um = u.clone(), u.clone()
        up[:, k] += h
        um[:, k] -= h
        fd[:, :, k] = (prob.residual(up)[:, -Q:] - prob.residual(um)[:, -Q:]) / (2 * h)
    err = float((jm[:, -Q:] - fd).abs().max() / fd.abs().max())
    assert err < 1e-5, f"{plant_name}: terminal J_m rows vs central differences, relative error {err:.1e}"


def test_terminal_rows_are_zero_where_the_steady_state_is_not_found():
    """An environment whose Newton does not converge in its 3 iterations (started at twice the
    concentration) gets zero terminal rows and zero J_m rows instead of a wrong steady state; the
    converged environment keeps its rows."""
    _, problem, _, _ = make_case("van_de_vusse", batch=2, seed=4)
    far = problem.x.clone()
    far[1] = far[1] * torch.tensor([2.0, 0.5, 1.1], dtype=DT)
    prob = dataclasses.replace(problem, x=far, sqrt_terminal=1.0)
    _, ok = prob.steady(problem.u_prev)
    assert ok.tolist() == [True, False], "fixture: env 0 converges in 3 iterations, env 1 does not"
    e, jm = prob.residual_and_jacobian(problem.u_prev)
    Q = problem.r.shape[2]
    assert bool(torch.isfinite(e).all()) and bool(torch.isfinite(jm).all())
    assert float(e[1, -Q:].abs().max()) == 0.0 and float(jm[1, -Q:].abs().max()) == 0.0
    assert float(e[0, -Q:].abs().max()) > 0 and float(jm[0, -Q:].abs().max()) > 0

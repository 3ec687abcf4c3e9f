"""Butcher tableaux and the generic RK step (paper eqs. 19–24, 57–58).

References: the classical order conditions written out by hand, the exact solution of a
linear ODE by ``scipy.linalg.expm``, and the stability polynomial of each scheme.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.linalg import expm

from rknn_torch.integrators import RK4, TABLEAUX, ButcherTableau, get_tableau, rk_step

DT = torch.float64
NAMES = sorted(TABLEAUX)


# ---- tableaux -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_tableau_is_explicit_and_consistent(name):
    t = TABLEAUX[name]
    assert t.name == name and get_tableau(name) is t
    assert len(t.a) == len(t.b) == len(t.c) == t.stages
    assert all(len(row) == i for i, row in enumerate(t.a)), "expected a strictly lower-triangular a"
    assert t.c[0] == 0.0
    assert math.isclose(sum(t.b), 1.0, abs_tol=1e-15), f"expected Σ b = 1, got {sum(t.b)}"
    for i, row in enumerate(t.a):
        assert math.isclose(sum(row), t.c[i], abs_tol=1e-15), f"row {i}: expected Σ a = c = {t.c[i]}"


def _order_conditions(t: ButcherTableau) -> dict[int, list[tuple[float, float]]]:
    """(value, required) of the classical order conditions up to order 5, grouped by order."""
    s = t.stages
    a = np.zeros((s, s))
    for i, row in enumerate(t.a):
        a[i, : len(row)] = row
    b, c = np.array(t.b), np.array(t.c)
    return {
        1: [(b.sum(), 1.0)],
        2: [(b @ c, 1 / 2)],
        3: [(b @ c**2, 1 / 3), (b @ a @ c, 1 / 6)],
        4: [(b @ c**3, 1 / 4), (b @ (c * (a @ c)), 1 / 8), (b @ a @ c**2, 1 / 12), (b @ a @ a @ c, 1 / 24)],
        5: [
            (b @ c**4, 1 / 5),
            (b @ (c**2 * (a @ c)), 1 / 10),
            (b @ ((a @ c) ** 2), 1 / 20),
            (b @ (c * (a @ c**2)), 1 / 15),
            (b @ a @ c**3, 1 / 20),
            (b @ (c * (a @ a @ c)), 1 / 30),
            (b @ a @ (c * (a @ c)), 1 / 40),
            (b @ a @ a @ c**2, 1 / 60),
            (b @ a @ a @ a @ c, 1 / 120),
        ],
    }


@pytest.mark.parametrize("name", NAMES)
def test_tableau_order_attribute_is_its_classical_order(name):
    t = TABLEAUX[name]
    conds = _order_conditions(t)
    for q in range(1, t.order + 1):
        for val, req in conds[q]:
            assert math.isclose(val, req, abs_tol=1e-14), f"{name}: order-{q} condition {val} != {req}"
    assert not all(math.isclose(v, r, abs_tol=1e-14) for v, r in conds[t.order + 1]), (
        f"{name}: expected order exactly {t.order}, but the order-{t.order + 1} conditions hold"
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(a=((), (0.5,)), b=(0.4, 0.5), c=(0.0, 0.5)), "sum to 1"),
        (dict(a=((), (0.4,)), b=(0.0, 1.0), c=(0.0, 0.5)), "sum to c"),
        (dict(a=((), (0.5,)), b=(0.0, 1.0), c=(0.0,)), "stages"),
        (dict(a=((),), b=(0.5, 0.5), c=(0.0, 1.0)), "stages"),
        (dict(a=((0.0,), (0.5, 0.0)), b=(0.0, 1.0), c=(0.0, 0.5)), "explicit"),
    ],
)
def test_bad_tableau_raises_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ButcherTableau("bad", order=1, **kwargs)


def test_get_tableau_unknown_name_raises_naming_it():
    with pytest.raises(ValueError, match="rk99"):
        get_tableau("rk99")


# ---- a linear ODE with an exact solution ----------------------------------------------------
# dx/dt = p0 · M x + Bm u, with u held; eigenvalues of M: -0.3 ± 2i, -1.
M = np.array([[-0.3, 2.0, 0.0], [-2.0, -0.3, 0.5], [0.0, 0.0, -1.0]])
BM = np.array([[1.0, 0.0], [0.0, 0.5], [0.3, 1.0]])


def linear_f(x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    return p[:, 0:1] * (x @ torch.from_numpy(M).to(x).T) + u @ torch.from_numpy(BM).to(x).T


def exact_linear(x0: np.ndarray, u: np.ndarray, p0: np.ndarray, t: float) -> np.ndarray:
    """z = [x; u] obeys dz/dt = [[p0 M, Bm], [0, 0]] z, so z(t) = expm(t ·[…]) z(0)."""
    out = []
    for xb, ub, pb in zip(x0, u, p0, strict=True):
        aug = np.zeros((5, 5))
        aug[:3, :3] = pb * M
        aug[:3, 3:] = BM
        out.append((expm(t * aug) @ np.concatenate([xb, ub]))[:3])
    return np.array(out)


def _linear_problem():
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(4, 3))
    u = rng.normal(size=(4, 2))
    p = rng.uniform(0.5, 1.5, size=(4, 1))
    return x0, u, p


def _integrate(tableau, x0, u, p, t_end, n):
    x, uu, pp = (torch.from_numpy(v) for v in (x0, u, p))
    for _ in range(n):
        x = rk_step(linear_f, x, uu, pp, t_end / n, tableau)
    return x.numpy()


# Step counts that sit in the asymptotic range of each order and far above round-off.
STEPS = {1: 400, 2: 100, 4: 20}


@pytest.mark.parametrize("name", NAMES)
def test_global_error_shrinks_as_h_to_the_order(name):
    t = TABLEAUX[name]
    x0, u, p = _linear_problem()
    t_end = 2.0
    exact = exact_linear(x0, u, p[:, 0], t_end)
    n = STEPS[t.order]
    e1 = np.abs(_integrate(t, x0, u, p, t_end, n) - exact).max()
    e2 = np.abs(_integrate(t, x0, u, p, t_end, 2 * n) - exact).max()
    observed = math.log2(e1 / e2)
    assert t.order - 0.3 <= observed <= t.order + 0.3, (
        f"{name}: expected observed order in [{t.order - 0.3}, {t.order + 0.3}] "
        f"(errors {e1:.2e} → {e2:.2e}), got {observed:.3f}"
    )
    assert e2 > 1e-11, f"{name}: error {e2:.1e} too close to round-off for the ratio to mean anything"


def test_rk4_observed_order_is_four_when_halving_h_twice():
    x0, u, p = _linear_problem()
    exact = exact_linear(x0, u, p[:, 0], 2.0)
    errs = [np.abs(_integrate(RK4, x0, u, p, 2.0, n) - exact).max() for n in (10, 20, 40)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    for r in ratios:
        assert 2**3.7 <= r <= 2**4.3, f"expected halving h to divide the RK4 error by ≈16, got {ratios}"


def _stability_polynomial(order: int, z: np.ndarray) -> np.ndarray:
    """Σ_{k ≤ order} z^k / k!: one explicit step of an s = order ≤ 4 stage scheme on dz/dt = Λz."""
    out, term = np.eye(z.shape[0]), np.eye(z.shape[0])
    for k in range(1, order + 1):
        term = term @ z / k
        out = out + term
    return out


@pytest.mark.parametrize("name", NAMES)
def test_one_step_on_linear_ode_equals_stability_polynomial(name):
    # For an explicit scheme with as many stages as its order (≤ 4), one step on a linear
    # autonomous ODE is exactly the degree-`order` Taylor polynomial of expm(hΛ).
    t = TABLEAUX[name]
    assert t.stages == t.order
    x0, u, p = _linear_problem()
    h = 0.37
    got = _integrate(t, x0, u, p, h, 1)
    for b in range(x0.shape[0]):
        aug = np.zeros((5, 5))
        aug[:3, :3] = p[b, 0] * M
        aug[:3, 3:] = BM
        ref = (_stability_polynomial(t.order, h * aug) @ np.concatenate([x0[b], u[b]]))[:3]
        np.testing.assert_allclose(got[b], ref, rtol=1e-13, atol=1e-14, err_msg=f"{name}, env {b}")


@pytest.mark.parametrize("name", NAMES)
def test_rk_step_of_constant_field_is_exact_and_zero_step_is_identity(name):
    t = TABLEAUX[name]
    x = torch.randn(3, 2, dtype=DT)
    c = torch.tensor([[1.5, -2.0]], dtype=DT)

    def f(xx, uu, pp):
        return c.expand_as(xx)

    u, p = torch.zeros(3, 1, dtype=DT), torch.zeros(3, 1, dtype=DT)
    torch.testing.assert_close(rk_step(f, x, u, p, 0.25, t), x + 0.25 * c, rtol=1e-15, atol=1e-15)
    x3, u3, p3 = torch.randn(2, 3, dtype=DT), torch.randn(2, 2, dtype=DT), torch.ones(2, 1, dtype=DT)
    torch.testing.assert_close(rk_step(linear_f, x3, u3, p3, 0.0, t), x3, rtol=0, atol=0)


def test_rk_step_keeps_float32():
    x = torch.randn(2, 3)
    out = rk_step(linear_f, x, torch.randn(2, 2), torch.ones(2, 1), 0.1)
    assert out.dtype == torch.float32


# ---- gradients ------------------------------------------------------------------------------
def nonlinear_f(x: torch.Tensor, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    x0, x1 = x[:, 0:1], x[:, 1:2]
    return torch.cat(
        [
            -p[:, 0:1] * x0 + x1 * torch.sin(x0) + u[:, 0:1],
            torch.tanh(x0 * x1) - p[:, 1:2] * x1**3 + u[:, 1:2] * torch.exp(-(x0**2)),
        ],
        dim=1,
    )


@pytest.mark.parametrize("name", NAMES)
def test_rk_step_passes_gradcheck_wrt_x_u_p(name):
    t = TABLEAUX[name]
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(3, 2, dtype=DT, generator=gen, requires_grad=True)
    u = torch.randn(3, 2, dtype=DT, generator=gen, requires_grad=True)
    p = torch.rand(3, 2, dtype=DT, generator=gen).add(0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda xx, uu, pp: rk_step(nonlinear_f, xx, uu, pp, 0.3, t), (x, u, p))
    assert torch.autograd.gradgradcheck(
        lambda xx, uu, pp: rk_step(nonlinear_f, xx, uu, pp, 0.3, t), (x, u, p)
    )

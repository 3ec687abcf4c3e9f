"""Plants: steady states, the plant contract, eqs. (77)–(78) and (81) against independent code,
finite gradients where the paper's formulas are singular.

References used here never come from the plant classes themselves: the paper's equations are
written out again in numpy, the steady state is re-solved and compared with the documented
operating point, and the contract is checked against the class metadata.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import quadruple_tank  # noqa: F401  (registers docs/examples' plant: the contract covers it too)
import torch
from scipy.optimize import fsolve

from rknn_torch.autodiff import torch_func_f_jac
from rknn_torch.jacobians import state_jacobian
from rknn_torch.model import RKModel
from rknn_torch.plants import PLANTS, ThreeTank, VanDeVusse, make_plant
from rknn_torch.plants.base import HeldDynamics, Plant

DT = torch.float64
PLANT_NAMES = sorted(PLANTS)


# ---- independent references (numpy) ---------------------------------------------------------
def three_tank_f_np(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (77)–(78) with the exact sgn·sqrt flows, one environment per row.

    Returns ``(dh/dt (B, 3), scale (B, 3))`` where ``scale`` is the sum of the absolute values
    of the terms of each row of eq. (77) divided by A: the size against which rounding is measured.
    """
    h1, h2, h3 = x[:, 0], x[:, 1], x[:, 2]
    az13, az32, az10, az20, az30, area, sn, g = (p[:, i] for i in range(8))
    q13 = az13 * sn * np.sign(h1 - h3) * np.sqrt(2 * g * np.abs(h1 - h3))
    q32 = az32 * sn * np.sign(h3 - h2) * np.sqrt(2 * g * np.abs(h3 - h2))
    q10 = az10 * sn * np.sqrt(2 * g * np.abs(h1))
    q20 = az20 * sn * np.sqrt(2 * g * np.abs(h2))
    q30 = az30 * sn * np.sqrt(2 * g * np.abs(h3))
    u1, u2 = u[:, 0], u[:, 1]
    f = np.stack([(u1 - q13 - q10) / area, (u2 + q32 - q20) / area, (q13 - q32 - q30) / area], axis=1)
    scale = np.stack(
        [
            (np.abs(u1) + np.abs(q13) + np.abs(q10)) / area,
            (np.abs(u2) + np.abs(q32) + np.abs(q20)) / area,
            (np.abs(q13) + np.abs(q32) + np.abs(q30)) / area,
        ],
        axis=1,
    )
    return f, scale


def van_de_vusse_f_np(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Eq. (81), one environment per row."""
    ca, cb, temp = x[:, 0], x[:, 1], x[:, 2]
    k10, k20, k30, e1, e2, e3, dh1, dh2, dh3, ca0, t0, rho, cp = (p[:, i] for i in range(13))
    d, q = u[:, 0], u[:, 1]
    r1 = k10 * np.exp(-e1 / temp) * ca
    r2 = k20 * np.exp(-e2 / temp) * cb
    r3 = k30 * np.exp(-e3 / temp) * ca**2
    dca = d * (ca0 - ca) - r1 - r3
    dcb = -d * cb + r1 - r2
    dtemp = (r1 * (-dh1) + r2 * (-dh2) + r3 * (-dh3)) / (rho * cp) + d * (t0 - temp) + q / (rho * cp)
    return np.stack([dca, dcb, dtemp], axis=1)


def sample_operating_points(plant, batch: int, seed: int, dtype=DT) -> tuple[torch.Tensor, torch.Tensor]:
    """States near the documented steady state (±10 %, temperature ±2 %) and inputs inside the bounds."""
    gen = torch.Generator().manual_seed(seed)
    x0, _ = plant.steady_state(batch, dtype)
    rel = torch.full((plant.n_x,), 0.1, dtype=dtype)
    if plant.name == "van_de_vusse":
        rel[2] = 0.02
    x = x0 * (1 + rel * (2 * torch.rand(batch, plant.n_x, generator=gen, dtype=dtype) - 1))
    lo, hi = plant.u_bounds(x)
    u = lo + (hi - lo) * torch.rand(batch, plant.n_u, generator=gen, dtype=dtype)
    return x, u


# ---- steady states --------------------------------------------------------------------------
def test_van_de_vusse_steady_state_resolved_from_f_matches_documented_operating_point():
    """C_B = 0.95 mol/l, T = 407.25 K: solve f = 0 for (C_A, F/V, Q) with the plant's own f."""
    plant = VanDeVusse()
    p = plant.nominal_params()

    def residual(z: np.ndarray) -> np.ndarray:
        ca, dil, heat = z
        x = torch.tensor([[ca, 0.95, 407.25]], dtype=DT)
        u = torch.tensor([[dil, heat]], dtype=DT)
        return plant(x, u, p)[0].numpy()

    sol, info, ier, msg = fsolve(residual, x0=[1.0, 20.0, -400.0], xtol=1e-13, full_output=True)
    assert ier == 1, f"fsolve did not converge: {msg}"
    ca, dil, heat = sol
    assert abs(ca - 1.3776) < 5e-5, f"expected C_A ≈ 1.3776 mol/l, got {ca}"
    assert abs(dil - 22.73) < 5e-3, f"expected F/V ≈ 22.73 1/h, got {dil}"
    assert abs(heat - (-507.8)) < 5e-2, f"expected Q ≈ -507.8 kJ/(l h), got {heat}"
    # and the class constants are that steady state to many more digits
    np.testing.assert_allclose(
        [plant.x0[0], plant.u0[0], plant.u0[1]], sol, rtol=1e-9, err_msg="x0/u0 differ from f = 0"
    )


def test_three_tank_steady_state_resolved_from_eq77_numpy_matches_documented_x0_u0():
    """h1 = 0.2, h2 = 0.15 m: solve the numpy eqs. (77)–(78) for (h3, u1, u2)."""
    plant = ThreeTank()
    p = plant.nominal_params().numpy()

    def residual(z):
        h3, u1, u2 = z
        f, _ = three_tank_f_np(np.array([[0.2, 0.15, h3]]), np.array([[u1 * 1e-5, u2 * 1e-5]]), p)
        return f[0] * 1e3

    sol, _, ier, msg = fsolve(residual, x0=[0.17, 5.0, 3.0], xtol=1e-14, full_output=True)
    assert ier == 1, msg
    np.testing.assert_allclose(
        [plant.x0[2], plant.u0[0], plant.u0[1]],
        [sol[0], sol[1] * 1e-5, sol[2] * 1e-5],
        rtol=1e-9,
        err_msg="expected three-tank x0/u0 to solve eqs. (77)–(78)",
    )


def test_documented_x0_u0_are_steady_states_of_both_plants():
    # Exact flows: rounding only (terms of eq. 77 are ~3e-3 m/s, so 1e-15 m/s is a few ulps).
    tank = ThreeTank(flow_eps=0.0)
    x, u = tank.steady_state()
    r = tank(x, u, tank.nominal_params()).abs().max().item()
    assert r < 1e-15, f"expected |f(x0, u0)| < 1e-15 m/s for exact three-tank flows, got {r}"

    # Smoothed flows d (d² + ε²)^(-1/4): each flow is off by at most q ε²/(4 d²) relative; the
    # smallest difference is h3 - h2 ≈ 7e-3 m, so the residual is ≲ 5e-5 · q32/A ≈ 4e-8 m/s.
    smooth = ThreeTank()
    d_min = min(abs(smooth.x0[2] - smooth.x0[1]), abs(smooth.x0[0] - smooth.x0[2]))
    bound = (smooth.flow_eps**2 / (4 * d_min**2)) * 2 * 1e-4 / smooth.nominal.A  # 2·u_max/A m/s
    r = smooth(x, u, smooth.nominal_params()).abs().max().item()
    assert r < bound, f"expected |f(x0, u0)| < {bound:.2e} m/s with smoothed flows, got {r:.2e}"

    vdv = VanDeVusse()
    x, u = vdv.steady_state()
    r = vdv(x, u, vdv.nominal_params()).abs().max().item()
    # Rate terms are ~1e2–1e3 per hour; 1e-11 is a few ulps of them.
    assert r < 1e-11, f"expected |f(x0, u0)| < 1e-11 for Van de Vusse, got {r}"


# ---- the plant contract ---------------------------------------------------------------------
@pytest.fixture(params=PLANT_NAMES)
def plant(request):
    return make_plant(request.param)


def test_registry_maps_each_name_to_a_class_of_that_name(plant):
    assert PLANTS[plant.name] is type(plant)


def test_metadata_lengths_are_consistent(plant):
    n_x, n_u, n_y, n_p = plant.n_x, plant.n_u, plant.n_y, plant.n_p
    assert n_x == len(plant.states) == len(plant.x_min) == len(plant.x_max) == len(plant.x0)
    assert n_u == len(plant.inputs) == len(plant.u_min) == len(plant.u_max) == len(plant.u0)
    assert n_y == len(plant.outputs) == len(plant.y_offset) == len(plant.y_scale)
    assert n_p == len(plant.params) == len(plant.param_names)
    assert len(set(plant.param_names)) == n_p, "parameter names must be unique"
    assert all(lo < hi for lo, hi in zip(plant.u_min, plant.u_max, strict=True)), "expected u_min < u_max"
    assert all(s > 0 for s in plant.y_scale), "expected y_scale > 0"
    assert all(lo <= v <= hi for lo, v, hi in zip(plant.u_min, plant.u0, plant.u_max, strict=True)), (
        "expected u0 inside the input bounds"
    )
    for lo, v, hi in zip(plant.x_min, plant.x0, plant.x_max, strict=True):
        assert (lo is None or lo <= v) and (hi is None or v <= hi), "expected x0 inside the state bounds"
    assert plant.T_s > 0 and plant.time_unit in ("s", "h")
    for sig in (*plant.states, *plant.inputs, *plant.outputs, *plant.params):
        assert sig.name and isinstance(sig.unit, str)
    assert plant.name in plant.describe()


def test_nominal_params_shape_dtype_and_values(plant):
    p = plant.nominal_params(batch=4)
    assert p.shape == (4, plant.n_p) and p.dtype == torch.float64
    assert plant.nominal_params(batch=2, dtype=torch.float32).dtype == torch.float32
    for i, name in enumerate(plant.param_names):
        assert p[0, i].item() == getattr(plant.nominal, name), f"nominal {name} out of order in p"
    assert torch.equal(p[0], p[3]), "expected the nominal vector repeated over the batch"
    p[0, 0] = -1.0  # a clone: editing one row must not touch the others
    assert p[1, 0].item() == getattr(plant.nominal, plant.param_names[0])


def test_estimable_names_are_parameters_and_bounds_contain_nominal(plant):
    assert set(plant.estimable) <= set(plant.param_names)
    assert set(plant.param_bounds) <= set(plant.param_names)
    assert set(plant.estimable) <= set(plant.param_bounds), "every estimable parameter needs bounds"
    for name, (lo, hi) in plant.param_bounds.items():
        v = getattr(plant.nominal, name)
        assert lo <= v <= hi, f"expected nominal {name} = {v} inside its bounds [{lo}, {hi}]"
    plant.check_estimable(list(plant.estimable))
    fixed = [n for n in plant.param_names if n not in plant.estimable]
    if fixed:
        with pytest.raises(ValueError, match=fixed[0]):
            plant.check_estimable([fixed[0]])


def test_param_index_finds_names_and_rejects_unknown(plant):
    names = plant.param_names
    assert plant.param_index(names[-1]) == [len(names) - 1]
    assert plant.param_index([names[2], names[0]]) == [2, 0]
    with pytest.raises(ValueError, match="no_such_param"):
        plant.param_index(["no_such_param"])


def test_input_index_finds_names_and_rejects_unknown(plant):
    names = [sig.name for sig in plant.inputs]
    assert plant.input_index(names[-1]) == [len(names) - 1]
    assert plant.input_index(names[::-1]) == list(range(len(names)))[::-1]
    with pytest.raises(ValueError, match=r"no input 'no_such_input'; inputs: \[" + re.escape(repr(names[0]))):
        plant.input_index(["no_such_input"])


def test_make_plant_with_unknown_name_raises_naming_it():
    with pytest.raises(ValueError, match="not_a_plant"):
        make_plant("not_a_plant")


def test_scale_unscale_u_and_y_are_inverses_and_map_bounds_to_unit_interval(plant):
    x, u = sample_operating_points(plant, 6, seed=1)
    lo, hi = plant.u_bounds(u)
    torch.testing.assert_close(plant.scale_u(lo[None]), torch.zeros(1, plant.n_u, dtype=DT))
    torch.testing.assert_close(plant.scale_u(hi[None]), torch.ones(1, plant.n_u, dtype=DT))
    torch.testing.assert_close(plant.unscale_u(plant.scale_u(u)), u, rtol=1e-14, atol=0)
    s = torch.rand(6, plant.n_u, dtype=DT)
    torch.testing.assert_close(plant.scale_u(plant.unscale_u(s)), s, rtol=1e-12, atol=1e-14)

    y = plant.g(x, u)
    off = torch.tensor(plant.y_offset, dtype=DT)
    torch.testing.assert_close(plant.scale_y(off[None]), torch.zeros(1, plant.n_y, dtype=DT))
    torch.testing.assert_close(plant.unscale_y(plant.scale_y(y)), y, rtol=1e-14, atol=0)
    torch.testing.assert_close(plant.scale_y(plant.unscale_y(s)), s, rtol=1e-12, atol=1e-13)


def test_f_and_g_shapes(plant):
    x, u = sample_operating_points(plant, 5, seed=2)
    p = plant.nominal_params(5)
    assert plant(x, u, p).shape == (5, plant.n_x)
    assert plant.f(x, u, p).shape == (5, plant.n_x)
    assert plant.g(x, u).shape == (5, plant.n_y)


def test_float32_inputs_give_float32_outputs_close_to_float64(plant):
    x, u = sample_operating_points(plant, 5, seed=3)
    p = plant.nominal_params(5)
    f64 = plant(x, u, p)
    f32 = plant(x.float(), u.float(), p.float())
    assert f32.dtype == torch.float32, f"expected float32 output, got {f32.dtype}"
    assert plant.g(x.float(), u.float()).dtype == torch.float32
    # Relative to the row's largest term: float32 carries ~6e-8, the exponentials of eq. (81)
    # amplify the relative error of T by E/T ≈ 24, and eq. (77) cancels terms of similar size.
    scale = f64.abs().amax(dim=1, keepdim=True) + 1e-30
    err = ((f32.double() - f64).abs() / scale).max().item()
    assert err < 1e-4, f"expected float32 f within 1e-4 (relative) of float64, got {err:.2e}"


def test_batched_call_equals_loop_of_single_environment_calls(plant):
    x, u = sample_operating_points(plant, 7, seed=4)
    p = plant.nominal_params(7) * (1 + 0.05 * torch.rand(7, plant.n_p, dtype=DT))
    fb, gb = plant(x, u, p), plant.g(x, u)
    for b in range(7):
        torch.testing.assert_close(
            plant(x[b : b + 1], u[b : b + 1], p[b : b + 1]), fb[b : b + 1], rtol=0, atol=0
        )
        torch.testing.assert_close(plant.g(x[b : b + 1], u[b : b + 1]), gb[b : b + 1], rtol=0, atol=0)


def _good_shapes(plant):
    return (3, plant.n_x), (3, plant.n_u), (3, plant.n_p)


def _bad_shapes(plant):
    B, nx, nu, npar = 3, plant.n_x, plant.n_u, plant.n_p
    return {
        "x with one state too many": ((B, nx + 1), (B, nu), (B, npar)),
        "x without batch dim": ((nx,), (B, nu), (B, npar)),
        "u with one input too few": ((B, nx), (B, nu - 1), (B, npar)),
        "u with another batch": ((B, nx), (B + 1, nu), (B, npar)),
        "p with one parameter too few": ((B, nx), (B, nu), (B, npar - 1)),
        "p 1-D": ((B, nx), (B, nu), (npar,)),
    }


@pytest.mark.parametrize("case", list(_bad_shapes(ThreeTank())))
def test_wrong_shapes_raise_value_error_with_expected_and_got_shape(plant, case):
    shapes = _bad_shapes(plant)[case]
    x, u, p = (torch.zeros(s, dtype=DT) for s in shapes)
    bad = next(t for t, s, good in zip((x, u, p), shapes, _good_shapes(plant), strict=True) if s != good)
    with pytest.raises(ValueError) as exc:
        plant(x, u, p)
    msg = str(exc.value)
    assert "expected" in msg and str(tuple(bad.shape)) in msg, f"{case}: unhelpful message {msg!r}"


def test_mismatched_or_integer_dtype_raises_type_error(plant):
    x, u = sample_operating_points(plant, 2, seed=5)
    p = plant.nominal_params(2)
    with pytest.raises(TypeError, match="expected dtype"):
        plant(x, u.float(), p)
    with pytest.raises(TypeError, match="expected dtype"):
        plant(x, u, p.float())
    with pytest.raises(TypeError, match="expected dtype"):
        plant(x.long(), u.long(), p.long())
    with pytest.raises(TypeError):
        plant(x.numpy(), u, p)


# ---- eqs. (77)–(78) -------------------------------------------------------------------------
def _random_tank_states(n: int, seed: int, min_diff: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xs = []
    while len(xs) < n:
        h = rng.uniform(0.0, 0.6, size=3)
        diffs = np.abs([h[0] - h[2], h[2] - h[1], *h])
        if diffs.min() >= min_diff:
            xs.append(h)
    u = rng.uniform(0.0, 1e-4, size=(n, 2))
    return np.array(xs), u


def test_three_tank_exact_flows_equal_eq77_78_written_in_numpy():
    plant = ThreeTank(flow_eps=0.0)
    x, u = _random_tank_states(64, seed=10)
    rng = np.random.default_rng(11)
    p = plant.nominal_params(64).numpy() * rng.uniform(0.5, 1.5, size=(64, 8))
    ref, scale = three_tank_f_np(x, u, p)
    got = plant(torch.from_numpy(x), torch.from_numpy(u), torch.from_numpy(p)).numpy()
    # Relative to the size of the terms of eq. (77) (the derivative itself may cancel to ~0):
    # sqrt(2g|d|) vs sqrt(2g)·sqrt(|d|) differ by an ulp or two, so a few 1e-16.
    err = (np.abs(got - ref) / scale).max()
    assert err <= 1e-15, f"expected plant f = eqs. (77)–(78) to 1e-15 relative, got {err:.2e}"


def test_three_tank_smoothed_flows_within_eps2_over_4d2_of_exact_when_levels_differ_by_1cm():
    eps = 1e-4
    plant = ThreeTank(flow_eps=eps)
    x, u = _random_tank_states(64, seed=12, min_diff=0.01)
    p = plant.nominal_params(64).numpy()
    ref, scale = three_tank_f_np(x, u, p)
    got = plant(torch.from_numpy(x), torch.from_numpy(u), torch.from_numpy(p)).numpy()
    # d (d²+ε²)^(-1/4) = sgn(d)√|d| (1 + ε²/d²)^(-1/4): relative error ≤ ε²/(4 d²) = 2.5e-5 at 1 cm,
    # so each derivative is within 2.5e-5 of the size of its terms.
    bound = eps**2 / (4 * 0.01**2)
    err = (np.abs(got - ref) / scale).max()
    assert err <= bound, f"expected smoothed f within {bound:.1e} (relative) of exact, got {err:.2e}"
    assert err > 0, "expected the smoothing to change f at all"


# Singular points of sgn(d)·sqrt(|d|): d = 0 exactly, d = 1e-14, empty tanks.
SINGULAR_STATES = {
    "h1 == h3": [0.3, 0.1, 0.3],
    "h3 == h2": [0.3, 0.2, 0.2],
    "h1 - h3 = 1e-14": [0.2 + 1e-14, 0.1, 0.2],
    "h3 - h2 = -1e-14": [0.3, 0.2 + 1e-14, 0.2],
    "empty tank 2": [0.3, 0.0, 0.1],
    "all tanks empty": [0.0, 0.0, 0.0],
}


@pytest.mark.parametrize("name", list(SINGULAR_STATES))
def test_three_tank_smoothed_f_has_finite_gradient_at_singular_levels(name):
    plant = ThreeTank()  # default smoothing
    x = torch.tensor([SINGULAR_STATES[name]], dtype=DT, requires_grad=True)
    u = torch.tensor([[3e-5, 4e-5]], dtype=DT, requires_grad=True)
    p = plant.nominal_params().requires_grad_()
    f = plant(x, u, p)
    assert torch.isfinite(f).all()
    for i in range(plant.n_x):
        grads = torch.autograd.grad(f[0, i], (x, u, p), retain_graph=True)
        for nm, gr in zip("xup", grads, strict=True):
            assert torch.isfinite(gr).all(), f"{name}: d f_{i} / d {nm} not finite: {gr}"
    assert torch.autograd.gradcheck(lambda xx, uu, pp: plant(xx, uu, pp), (x, u, p)), name


@pytest.mark.parametrize("name", list(SINGULAR_STATES))
def test_rk_model_state_jacobian_is_finite_at_singular_levels(name):
    model = RKModel(ThreeTank())
    x = torch.tensor([SINGULAR_STATES[name]], dtype=DT)
    u = torch.tensor([[3e-5, 4e-5]], dtype=DT)
    a, x_next = state_jacobian(model, x, u, model.plant.nominal_params())
    assert torch.isfinite(a).all() and torch.isfinite(x_next).all(), f"{name}: A = {a}"


# ---- eq. (81) -------------------------------------------------------------------------------
def test_van_de_vusse_f_equals_eq81_written_in_numpy():
    plant = VanDeVusse()
    rng = np.random.default_rng(20)
    n = 64
    x = np.stack([rng.uniform(0.1, 4.0, n), rng.uniform(0.1, 1.5, n), rng.uniform(300.0, 450.0, n)], axis=1)
    u = np.stack([rng.uniform(0.0, 500.0, n), rng.uniform(-1000.0, 0.0, n)], axis=1)
    p = plant.nominal_params(n).numpy() * rng.uniform(0.8, 1.2, size=(n, 13))
    ref = van_de_vusse_f_np(x, u, p)
    got = plant(torch.from_numpy(x), torch.from_numpy(u), torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9, err_msg="expected plant f = eq. (81)")


@pytest.mark.parametrize("temp", [0.0, -50.0, -1e6, 1e-300, 1e-3, 150.0])
def test_van_de_vusse_nonpositive_or_tiny_temperature_gives_finite_f_and_gradient(temp):
    plant = VanDeVusse()
    x = torch.tensor([[1.2, 0.9, temp]], dtype=DT, requires_grad=True)
    u = torch.tensor([[20.0, -400.0]], dtype=DT, requires_grad=True)
    p = plant.nominal_params().requires_grad_()
    f = plant(x, u, p)
    assert torch.isfinite(f).all(), f"T = {temp}: f = {f}"
    for i in range(3):
        for nm, gr in zip("xup", torch.autograd.grad(f[0, i], (x, u, p), retain_graph=True), strict=True):
            assert torch.isfinite(gr).all(), f"T = {temp}: d f_{i} / d {nm} = {gr}"
    # Below the floor the rates are those of eq. (81) at T_floor (the documented guard); the
    # dilution term F/V (T0 - T) still uses the real T.
    x_np = np.array([[1.2, 0.9, plant.T_floor]])
    ref = van_de_vusse_f_np(x_np, u.detach().numpy(), p.detach().numpy())[0]
    ref[2] += 20.0 * (plant.T_floor - temp)
    np.testing.assert_allclose(f.detach().numpy()[0], ref, rtol=1e-12, err_msg=f"T = {temp}: guard")


# ---- hand-derived partials (Plant.f_jac) ----------------------------------------------------
def _jac_points(name: str, n: int = 6):
    """Random points of any plant, with its own dimensions: states within ±30 % of the documented
    steady state, inputs anywhere inside their bounds, parameters within ±10 % of nominal. The
    built-ins add the points where their partials are special: the three tanks h1 = h3 (inside
    the flow smoothing), the reactor a temperature below the guard T_floor (∂rates/∂T = 0)."""
    plant = make_plant(name)
    rng = np.random.default_rng(70)
    x0 = np.asarray(plant.x0, dtype=float)
    x = x0 * (1.0 + 0.3 * rng.uniform(-1.0, 1.0, size=(n, plant.n_x)))
    lo, hi = np.asarray(plant.u_min, dtype=float), np.asarray(plant.u_max, dtype=float)
    u = lo + (hi - lo) * rng.uniform(0.0, 1.0, size=(n, plant.n_u))
    if name == "three_tank":
        x = rng.uniform(0.02, 0.6, size=(n, 3))
        x[0, 2] = x[0, 0]
    elif name == "van_de_vusse":
        x = np.stack([rng.uniform(0.5, 3.0, n), rng.uniform(0.3, 1.5, n), rng.uniform(380.0, 430.0, n)], 1)
        x[0, 2] = 150.0
        u[:, 0] = rng.uniform(1.0, 100.0, n)
    p = plant.nominal_params(n).numpy() * rng.uniform(0.9, 1.1, size=(n, plant.n_p))
    return plant, *(torch.from_numpy(v) for v in (x, u, p))


def assert_f_jac_f_is_f(got: torch.Tensor, ref: torch.Tensor, compiled: bool, what: str) -> None:
    """``f_jac``'s own f against ``f``: bit for bit for hand partials (the LM's gain ratio compares
    the two); within a few ulps of the row's scale for the compiled torch.func default, whose
    kernels need not round as the eager ones do (inductor's vectorised ``sqrt`` differed from the
    eager one by an ulp, in float32 on an AVX2 CPU and in float64 for a plant's ``k·sqrt(h)``)."""
    if compiled:
        tol = 4 * torch.finfo(got.dtype).eps * ref.abs().amax(1, keepdim=True)
        assert ((got - ref).abs() <= tol).all(), f"{what}: more than 4 ulps apart"
    else:
        assert torch.equal(got, ref), what


@pytest.mark.parametrize("wrt", ["x", "u", "p"])
def test_hand_derived_partials_match_central_differences_of_f(plant, wrt):
    # independent of autograd: every column of ∂f/∂x, ∂f/∂u, ∂f/∂p by a central difference of f
    pl, x, u, p = _jac_points(plant.name)
    f, fx, fw = pl.f_jac(x, u, p, wrt)
    compiled = type(pl).f_jac is Plant.f_jac  # no hand partials: the compiled torch.func graph
    for dt in (torch.float64, torch.float32):
        got = pl.f_jac(x.to(dt), u.to(dt), p.to(dt), wrt)[0]
        ref = pl.f(x.to(dt), u.to(dt), p.to(dt))
        assert_f_jac_f_is_f(got, ref, compiled, f"{plant.name}: f_jac's f ≠ f ({dt})")
    args = {"x": x, "u": u, "p": p}
    cols = {"x": fx} if wrt == "x" else {"x": fx, wrt: fw}
    for name, jac in cols.items():
        v = args[name]
        for j in range(v.shape[1]):
            h = 1e-6 * v[:, j].abs().clamp_min(1e-9)
            e = torch.zeros_like(v)
            e[:, j] = h
            plus = {**args, name: v + e}
            minus = {**args, name: v - e}
            fd = (pl.f(**plus) - pl.f(**minus)) / (2 * h.unsqueeze(1))
            # truncation ~h², rounding ~1e-16·|f|/h: allow 1e-5 of the column plus the rounding
            rounding = 1e-12 * f.abs().amax(1, keepdim=True) / h.unsqueeze(1)
            tol = 1e-5 * fd.abs().amax(1, keepdim=True) + rounding
            worst = float(((jac[:, :, j] - fd).abs() / tol).max())
            assert worst <= 1.0, (
                f"{plant.name}: ∂f/∂{name}_{j} vs central differences: {worst:.1f}× the tolerance"
            )


@pytest.mark.parametrize("wrt", ["x", "u", "p"])
def test_hand_derived_partials_equal_the_torch_func_default(plant, wrt):

    pl, x, u, p = _jac_points(plant.name)
    got = pl.f_jac(x, u, p, wrt)
    ref = torch_func_f_jac(pl.f, x, u, p, wrt)  # the contract's default, eager: torch.func of f
    for i, (a, b) in enumerate(zip(got, ref, strict=True)):
        if b is None:
            assert a is None
            continue
        scale = b.abs().amax(1, keepdim=True).clamp_min(1e-300)
        err = float(((a - b).abs() / scale).max())
        assert err < 1e-13, f"{plant.name} wrt={wrt}, output {i}: relative error {err:.1e}"


def test_a_plant_without_partials_gets_them_from_torch_func():
    # the contract's default f_jac / g_jac on a plant with a closed-form Jacobian:
    # dx/dt = (−a x0 + u0, x0 x1 − u1²), y = x0 + u1 (so H = [1, 0], ∂g/∂u = [0, 1])
    from rknn_torch.plants.base import Signal

    class Toy(Plant):
        name = "toy"
        states = (Signal("x0", "-"), Signal("x1", "-"))
        inputs = (Signal("u0", "-"), Signal("u1", "-"))
        outputs = (Signal("y", "-"),)
        params = (Signal("a", "-"),)

        def f(self, x, u, p):
            return torch.stack([-p[:, 0] * x[:, 0] + u[:, 0], x[:, 0] * x[:, 1] - u[:, 1] ** 2], 1)

        def g(self, x, u):
            return (x[:, 0] + u[:, 1]).unsqueeze(1)

    toy = Toy()
    x = torch.tensor([[1.0, 2.0], [3.0, -1.0]], dtype=DT)
    u = torch.tensor([[0.5, 0.25], [1.0, -2.0]], dtype=DT)
    p = torch.tensor([[0.7], [1.5]], dtype=DT)
    f, fx, fu = toy.f_jac(x, u, p, "u")
    fx_ref = torch.stack(
        [torch.stack([-p[:, 0], torch.zeros(2, dtype=DT)], 1), torch.stack([x[:, 1], x[:, 0]], 1)], 1
    )
    fu_ref = torch.stack(
        [torch.tensor([[1.0, 0.0]] * 2, dtype=DT), torch.stack([torch.zeros(2, dtype=DT), -2 * u[:, 1]], 1)],
        1,
    )
    torch.testing.assert_close(fx, fx_ref, rtol=0, atol=1e-15)
    torch.testing.assert_close(fu, fu_ref, rtol=0, atol=1e-15)
    _, _, fp = toy.f_jac(x, u, p, "p")
    torch.testing.assert_close(fp, torch.stack([-x[:, 0], torch.zeros(2, dtype=DT)], 1).unsqueeze(-1))
    y, H, gu = toy.g_jac(x, u)
    torch.testing.assert_close(H, torch.tensor([[[1.0, 0.0]]] * 2, dtype=DT), rtol=0, atol=0)
    torch.testing.assert_close(gu, torch.tensor([[[0.0, 1.0]]] * 2, dtype=DT), rtol=0, atol=0)
    with pytest.raises(ValueError, match="wrt"):
        toy.f_jac(x, u, p, "theta")


@pytest.mark.parametrize("wrt", ["x", "u", "p"])
def test_held_dynamics_reused_over_many_states_match_fresh_evaluations(plant, wrt):
    """``plant.hold(u, p)`` computes the parameter terms once and is then evaluated at the states
    of every RK stage: at each new state it must give what ``f``/``f_jac`` give from scratch (a
    term cached from the first state would show here), and its f must equal ``f`` bit for bit."""
    pl, x, u, p = _jac_points(plant.name)
    compiled = type(pl).f_jac is Plant.f_jac  # no hand partials: the compiled torch.func graph
    held = pl.hold(u, p)
    if plant.name in ("three_tank", "van_de_vusse", "cstr"):
        assert type(held) is not HeldDynamics, "the built-in plants hold their parameter terms"
    for scale in (1.0, 1.03, 0.97):  # one held object, three different states
        xs = x * scale
        f, fx, fw = held.f_jac(xs, wrt)
        ref = pl.f_jac(xs, u, p, wrt)
        assert torch.equal(held.f(xs), pl.f(xs, u, p)), f"held f ≠ f at scale {scale}"
        assert_f_jac_f_is_f(f, held.f(xs), compiled, f"held f_jac's f ≠ held f at scale {scale}")
        torch.testing.assert_close(fx, ref[1], rtol=1e-13, atol=0, msg=f"∂f/∂x at scale {scale}")
        if wrt != "x":
            torch.testing.assert_close(fw, ref[2], rtol=1e-13, atol=0, msg=f"∂f/∂{wrt} at scale {scale}")
        # and against the torch.func default of the base class, evaluated on plant.f
        auto = torch_func_f_jac(pl.f, xs, u, p, wrt)
        torch.testing.assert_close(fx, auto[1], rtol=1e-10, atol=1e-12)


def test_a_subclass_that_changes_g_or_f_does_not_inherit_the_parents_partials():
    """Redefining g without output_states (or f without f_jac) falls back to torch.func, so the
    analytic derivatives stay those of the subclass's equations."""
    from rknn_torch.jacobians import output_jacobian, prediction_sensitivity

    class TanksOneThree(ThreeTank):  # measures h1 and h3 instead of h1 and h2
        def g(self, x, u):
            return x[:, [0, 2]].clone()

    class Leaky(ThreeTank):  # an extra leak out of tank 3
        def f(self, x, u, p):
            return super().f(x, u, p) - torch.cat([torch.zeros_like(x[:, :2]), 1e-3 * x[:, 2:3]], 1)

    assert TanksOneThree.output_states is None and TanksOneThree.f_jac is ThreeTank.f_jac
    assert Leaky.f_jac is not ThreeTank.f_jac and Leaky.output_states == (0, 1)
    # the held dynamics of a changed f are the delegating default, not the parent's equations
    assert TanksOneThree.hold is ThreeTank.hold and Leaky.hold is Plant.hold
    for cls in (TanksOneThree, Leaky):
        pl = cls()
        model = RKModel(pl)
        x, u = pl.steady_state(2)
        x = x + torch.tensor([[0.01, -0.02, 0.005], [0.0, 0.01, -0.01]], dtype=DT)
        p = pl.nominal_params(2)
        for fn, args in ((prediction_sensitivity, (model, x, u, p, 3)), (output_jacobian, (model, x, u))):
            a, b = fn(*args, method="analytic"), fn(*args, method="autograd")
            for va, vb in zip(a, b, strict=True):
                torch.testing.assert_close(
                    va, vb, rtol=1e-12, atol=1e-15, msg=f"{cls.__name__} {fn.__name__}"
                )


# ---- what any controller can reach (the bound behind issue 6's aims) --------------------------
def test_lowest_levels_bound_the_true_plant_under_any_pumps_and_are_tight_with_tank_3_empty():
    """``lowest_levels`` (an analytic solution of dh/dt = −k sqrt(h)) against the simulated true
    plant (exact square roots, 10 RK4 substeps): from several states, with the pumps off, at full
    flow or random, no level ever goes below it; from an empty tank 3 with the pumps off it is
    within 5 % of the actual fall after 10 s."""
    from rknn_torch.plants.three_tank import lowest_levels
    from rknn_torch.sim.simulator import PlantSimulator

    pl = ThreeTank(flow_eps=0.0)
    x0 = torch.tensor([[0.2, 0.15, 0.143], [0.3, 0.3, 0.0], [0.5, 0.4, 0.45], [0.2, 0.25, 0.01]], dtype=DT)
    sim = PlantSimulator(pl, pl.nominal_params(4), substeps=10)
    t = torch.arange(60, dtype=DT)
    bounds = torch.stack([lowest_levels(x0[i, :2], t) for i in range(4)], dim=1)  # (T, B, 2)
    gen = torch.Generator().manual_seed(9)
    for pumps in ("off", "full", "random"):
        x = x0.clone()
        for n in range(60):
            assert bool((x[:, :2] >= bounds[n] - 1e-12).all()), (
                f"pumps {pumps}, t = {n} s: {x[:, :2]} < {bounds[n]}"
            )
            if pumps == "off":
                u = torch.zeros(4, 2, dtype=DT)
            elif pumps == "full":
                u = torch.full((4, 2), 1e-4, dtype=DT)
            else:
                u = 1e-4 * torch.rand(4, 2, generator=gen, dtype=DT)
            x = sim.step(x, u, float(n))
            if pumps == "off" and n == 9:  # x is now the state at t = 10 s
                fall, bound_fall = x0[1, 0] - x[1, 0], x0[1, 0] - bounds[10, 1, 0]
                assert 0.95 * bound_fall <= fall <= bound_fall, (
                    f"tank 1 fell {fall:.4f} m, bound {bound_fall:.4f} m"
                )

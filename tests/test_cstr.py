"""The CSTR plant (do-mpc's ``examples/CSTR/template_model.py``) against independent references.

References here never come from the plant class: do-mpc's equations are written out again in
NumPy, the steady state and the operating range are re-solved with ``scipy.optimize.fsolve``,
the open loop is integrated with ``scipy.integrate.solve_ivp``, the hand-derived partials are
compared with finite differences of the NumPy equations and with ``torch.func.jacrev``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

from rknn_torch.plants import CSTR, PLANTS, make_plant
from rknn_torch.plants.cstr import HeldCSTR

try:  # the simulator is moving to rknn_torch.sim (refactor in flight); either place will do
    from rknn_torch.sim import PlantSimulator
except ImportError:  # pragma: no cover - before the move
    from rknn_torch.sim.simulator import PlantSimulator

CONF = Path(__file__).resolve().parents[1] / "conf" / "plant" / "cstr.yaml"

# do-mpc's constants, typed again from its template_model.py (order: alpha, beta, then as listed)
DOMPC_P = np.array(
    [1.0, 1.0, 1.287e12, 1.287e12, 9.043e9, 9758.3, 9758.3, 8560.0, 4.2, -11.0, -41.85, 0.9342, 3.01, 2.0]
    + [0.215, 10.01, 5.0, 130.0, 4032.0, 5.1]
)
U_LO, U_HI = np.array([5.0, -8500.0]), np.array([100.0, 0.0])


# ---- independent reference (numpy) ----------------------------------------------------------
def cstr_terms_np(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """do-mpc's right-hand side, one environment per row: ``(dx/dt (B, 4), scale (B, 4))``, the
    scale being the sum of the absolute values of each row's terms (what rounding is measured
    against: a derivative may cancel to ~0)."""
    c_a, c_b, t_r, t_k = x.T
    f_in, q_dot = u.T
    alpha, beta, k0_ab, k0_bc, k0_ad, e_ab, e_bc, e_ad = p[:, :8].T
    h_ab, h_bc, h_ad, rou, cp, cp_k, a_r, v_r, m_k, t_in, k_w, c_a0 = p[:, 8:].T
    k_1 = beta * k0_ab * np.exp((-e_ab) / (t_r + 273.15))
    k_2 = k0_bc * np.exp((-e_bc) / (t_r + 273.15))
    k_3 = k0_ad * np.exp((-alpha * e_ad) / (t_r + 273.15))
    dc_a = f_in * (c_a0 - c_a) - k_1 * c_a - k_3 * (c_a**2)
    dc_b = -f_in * c_b + k_1 * c_a - k_2 * c_b
    react = (k_1 * c_a * h_ab + k_2 * c_b * h_bc + k_3 * (c_a**2) * h_ad) / (-rou * cp)
    wall = ((k_w * a_r) * (t_k - t_r)) / (rou * cp * v_r)
    dt_r = react + f_in * (t_in - t_r) + wall
    dt_k = (q_dot + k_w * a_r * (t_r - t_k)) / (m_k * cp_k)
    f = np.stack([dc_a, dc_b, dt_r, dt_k], axis=1)
    scale = np.stack(
        [
            np.abs(f_in * (c_a0 - c_a)) + np.abs(k_1 * c_a) + np.abs(k_3 * c_a**2),
            np.abs(f_in * c_b) + np.abs(k_1 * c_a) + np.abs(k_2 * c_b),
            np.abs(k_1 * c_a * h_ab / (rou * cp))
            + np.abs(k_2 * c_b * h_bc / (rou * cp))
            + np.abs(k_3 * c_a**2 * h_ad / (rou * cp))
            + np.abs(f_in * (t_in - t_r))
            + np.abs(wall),
            (np.abs(q_dot) + np.abs(k_w * a_r * (t_r - t_k))) / (m_k * cp_k),
        ],
        axis=1,
    )
    return f, scale


def cstr_f_np(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    return cstr_terms_np(x, u, p)[0]


def random_points(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States in do-mpc's state box, inputs in the input box, parameters ±10 % around nominal."""
    rng = np.random.default_rng(seed)
    x = rng.uniform([0.1, 0.1, 50.0, 50.0], [2.0, 2.0, 180.0, 180.0], size=(n, 4))
    u = rng.uniform(U_LO, U_HI, size=(n, 2))
    p = DOMPC_P * rng.uniform(0.9, 1.1, size=(n, DOMPC_P.size))
    return x, u, p


def t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))


def input_margin(u: np.ndarray) -> float:
    """The smallest distance of ``u (2,)`` to its bounds, as a fraction of the range."""
    rng = U_HI - U_LO
    return float(min(((u - U_LO) / rng).min(), ((U_HI - u) / rng).min()))


def solve_steady(c_b: float, t_r: float, guess: np.ndarray, p: np.ndarray = DOMPC_P) -> np.ndarray:
    """``(C_a, T_K, F, Q̇)`` with ``f = 0`` at the set-point ``(C_b, T_R)``, by fsolve on the numpy f."""
    unit = np.array([1.0, 100.0, 10.0, 1000.0])  # unknowns in O(1) units
    rows = np.array([10.0, 10.0, 100.0, 100.0])  # rows in O(1) units

    def residual(z):
        c_a, t_k, f_in, q_dot = z * unit
        return cstr_f_np(np.array([[c_a, c_b, t_r, t_k]]), np.array([[f_in, q_dot]]), p[None])[0] / rows

    sol, _, ier, msg = fsolve(residual, guess / unit, xtol=1e-13, full_output=True)
    res = np.abs(residual(sol)).max()
    # ier 3 ("no further improvement") at a residual of rounding size is converged too
    assert ier == 1 or res < 1e-12, f"fsolve did not converge at C_b = {c_b}, T_R = {t_r}: {msg}"
    assert res < 1e-10, f"fsolve residual {res:.2e} too large at ({c_b}, {t_r})"
    return sol * unit


@pytest.fixture(scope="module")
def plant() -> CSTR:
    return make_plant("cstr")


@pytest.fixture(scope="module")
def range_grid(plant) -> list[tuple[float, float, np.ndarray]]:
    """Steady states ``(C_b, T_R, (C_a, T_K, F, Q̇))`` on a 5 × 6 grid over ``operating_range``,
    solved by continuation from the documented steady state."""
    (cb_lo, cb_hi), (tr_lo, tr_hi) = plant.operating_range
    guess0 = np.array([plant.x0[0], plant.x0[3], *plant.u0])
    out = []
    for c_b in np.linspace(cb_lo, cb_hi, 5):
        guess = guess0
        for t_r in np.linspace(tr_lo, tr_hi, 6):
            guess = solve_steady(float(c_b), float(t_r), guess)
            out.append((float(c_b), float(t_r), guess))
    return out


# ---- metadata ---------------------------------------------------------------------------------
def test_registered_as_cstr_with_do_mpc_bounds_time_step_and_nominal_constants(plant):
    assert PLANTS["cstr"] is CSTR and isinstance(plant, CSTR)
    assert (plant.n_x, plant.n_u, plant.n_y, plant.n_p) == (4, 2, 2, 20)
    assert plant.time_unit == "h" and plant.T_s == 0.005
    assert plant.u_min == (5.0, -8500.0) and plant.u_max == (100.0, 0.0)
    np.testing.assert_array_equal(plant.nominal_params()[0].numpy(), DOMPC_P)
    assert plant.param_names[:2] == ("alpha", "beta")
    assert {"alpha", "beta", "C_A0", "T_in"} <= set(plant.estimable)
    assert plant.x_min[:2] == (0.0, 0.0) and plant.x_min[2:] == (None, None)
    assert plant.features == ("y1", "y2", "de1", "e1", "d2e1", "de2", "e2", "d2e2")
    assert plant.output_states == (1, 2)
    x, u = plant.steady_state(3)
    y = plant.g(x, u)
    torch.testing.assert_close(y, x[:, 1:3], rtol=0, atol=0)
    y[0, 0] = -1.0
    assert x[0, 1].item() == plant.x0[1], "g must return a copy"
    assert tuple(y[1].tolist()) == plant.y_offset, "expected y_offset = the steady outputs"


# ---- the equations ------------------------------------------------------------------------------
def test_f_equals_do_mpc_equations_written_in_numpy(plant):
    x, u, p = random_points(64, seed=1)
    ref, scale = cstr_terms_np(x, u, p)
    got = plant(t(x), t(u), t(p)).numpy()
    err = (np.abs(got - ref) / scale).max()
    assert err < 1e-14, f"expected f = do-mpc's equations to 1e-14 of the terms, got {err:.2e}"


def test_casadi_rhs_evaluates_to_f(plant):
    ca = pytest.importorskip("casadi")
    xs, us, ps = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("p", 20)
    fun = ca.Function("rhs", [xs, us, ps], [plant.casadi_rhs(xs, us, ps, ca)])
    x, u, p = random_points(16, seed=2)
    _, scale = cstr_terms_np(x, u, p)
    got = plant(t(x), t(u), t(p)).numpy()
    for b in range(16):
        cas = np.asarray(fun(x[b], u[b], p[b])).ravel()
        err = (np.abs(cas - got[b]) / scale[b]).max()
        assert err < 1e-14, f"point {b}: casadi_rhs differs from f by {err:.2e} of the terms"
    # the T_floor guard is transcribed too
    x_cold = np.array([0.7, 0.5, -400.0, 20.0])
    cas = np.asarray(fun(x_cold, u[0], DOMPC_P)).ravel()
    np.testing.assert_allclose(cas, plant(t(x_cold[None]), t(u[:1]), t(DOMPC_P[None]))[0].numpy(), rtol=1e-13)


# ---- partial derivatives --------------------------------------------------------------------------
def _fd_jacobians(x, u, p, rel=1e-6):
    """Central differences of the numpy equations wrt x, u, p at one point (relative steps)."""
    z = np.concatenate([x, u, p])
    typ = np.concatenate([[1.0, 1.0, 100.0, 100.0], U_HI - U_LO, np.abs(p)])
    cols = []
    for j in range(z.size):
        h = rel * typ[j]
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        fp = cstr_f_np(zp[None, :4], zp[None, 4:6], zp[None, 6:])[0]
        fm = cstr_f_np(zm[None, :4], zm[None, 4:6], zm[None, 6:])[0]
        cols.append((fp - fm) / (2 * h))
    jac = np.stack(cols, axis=1)
    return jac, typ


def test_f_jac_matches_central_differences_of_numpy_equations(plant):
    x, u, p = random_points(6, seed=3)
    x[:, 2] = np.linspace(120.0, 150.0, 6)  # the range where the rates matter
    for b in range(6):
        fd, typ = _fd_jacobians(x[b], u[b], p[b])
        _, row = cstr_terms_np(x[b : b + 1], u[b : b + 1], p[b : b + 1])
        norm = typ[None, :] / row[0][:, None]  # ∂f_i/∂z_j · typ_j / (size of f_i): O(1) or less
        xb, ub, pb = t(x[b : b + 1]), t(u[b : b + 1]), t(p[b : b + 1])
        _, fx, fu = plant.f_jac(xb, ub, pb, "u")
        _, fx2, fp = plant.f_jac(xb, ub, pb, "p")
        an = torch.cat([fx[0], fu[0], fp[0]], dim=1).numpy()
        err = np.abs((an - fd) * norm)
        assert err.max() < 1e-7, f"point {b}: f_jac vs finite differences, worst column {err.max(0).argmax()}"
        torch.testing.assert_close(fx2, fx, rtol=0, atol=0)


def test_f_jac_matches_torch_func_jacrev_of_f_including_below_the_temperature_floor(plant):
    x, u, p = random_points(5, seed=4)
    x = np.concatenate([x, [[0.8, 0.6, -300.0, 20.0], [0.8, 0.6, -273.15, 20.0]]])  # the clamp active
    u = np.concatenate([u, u[:2]])
    p = np.concatenate([p, p[:2]])
    for b in range(len(x)):
        xb, ub, pb = t(x[b]), t(u[b]), t(p[b])
        ref = torch.func.jacrev(lambda a, v, q: plant.f(a[None], v[None], q[None])[0], argnums=(0, 1, 2))(
            xb, ub, pb
        )
        for wrt, r in zip("xup", ref, strict=True):
            f, fx, other = plant.f_jac(xb[None], ub[None], pb[None], wrt)
            assert torch.isfinite(f).all() and torch.isfinite(fx).all()
            scale = r.abs().amax(dim=1, keepdim=True) + 1e-300  # per row
            err = ((fx[0] - ref[0]).abs() / ref[0].abs().amax(dim=1, keepdim=True)).max().item()
            assert err < 1e-13, f"point {b}: ∂f/∂x vs jacrev {err:.2e}"
            if wrt != "x":
                err = ((other[0] - r).abs() / scale).max().item()
                assert err < 1e-13, f"point {b}: ∂f/∂{wrt} vs jacrev {err:.2e}"
    # below the floor the rates are frozen: ∂f/∂T_R is the feed and wall terms only
    _, fx, _ = plant.f_jac(t(x[-2:-1]), t(u[:1]), t(p[:1]), "x")
    assert fx[0, 0, 2].item() == 0.0 and fx[0, 1, 2].item() == 0.0


def test_f_and_f_jac_and_hold_are_bit_identical_and_hold_caches_correctly(plant):
    x, u, p = random_points(8, seed=5)
    xt, ut, pt = t(x), t(u), t(p)
    f = plant.f(xt, ut, pt)
    held = plant.hold(ut, pt)
    assert isinstance(held, HeldCSTR)
    for wrt in ("x", "u", "p", "x"):
        fj, fx, other = plant.f_jac(xt, ut, pt, wrt)
        hf, hx, ho = held.f_jac(xt, wrt)
        assert torch.equal(fj, f) and torch.equal(hf, f), f"wrt={wrt}: f differs from f_jac's f"
        assert torch.equal(hx, fx) and (other is None) == (ho is None)
        if other is not None:
            assert torch.equal(ho, other)
    assert torch.equal(held.f(xt), f)
    # a second state through the same held dynamics (its cached u/p terms) agrees with a fresh one
    x2 = xt * 1.01
    torch.testing.assert_close(held.f_jac(x2, "p")[1], plant.f_jac(x2, ut, pt, "x")[1], rtol=0, atol=0)
    torch.testing.assert_close(held.f_jac(x2, "u")[2], plant.f_jac(x2, ut, pt, "u")[2], rtol=0, atol=0)


# ---- steady state ---------------------------------------------------------------------------------
def test_documented_steady_state_is_a_root_of_f_and_fsolve_finds_it_again(plant):
    x0, u0 = np.array(plant.x0), np.array(plant.u0)
    res = plant(t(x0[None]), t(u0[None]), plant.nominal_params())[0].numpy()
    _, scale = cstr_terms_np(x0[None], u0[None], DOMPC_P[None])
    rel = (np.abs(res) / scale[0]).max()
    assert rel < 1e-10, f"expected |f(x0, u0)| < 1e-10 of its terms, got {rel:.2e}"
    guess = np.array([x0[0], x0[3], u0[0], u0[1]]) * np.array([1.2, 0.97, 0.8, 1.3])
    sol = solve_steady(x0[1], x0[2], guess)
    np.testing.assert_allclose(
        sol, [x0[0], x0[3], u0[0], u0[1]], rtol=1e-9, err_msg="x0/u0 differ from f = 0"
    )
    assert input_margin(u0) >= 0.10, f"expected u0 ≥ 10 % inside its bounds, got {input_margin(u0):.3f}"
    (cb_lo, cb_hi), (tr_lo, tr_hi) = plant.operating_range
    assert cb_lo <= x0[1] <= cb_hi and tr_lo <= x0[2] <= tr_hi


def test_every_set_point_of_the_operating_range_has_a_steady_state_5_percent_inside_the_input_bounds(
    plant, range_grid
):
    margins = [input_margin(z[2:]) for _, _, z in range_grid]
    worst = int(np.argmin(margins))
    assert min(margins) >= 0.05, f"set-point {range_grid[worst][:2]}: inputs only {min(margins):.3f} inside"
    assert all(z[0] > 0 for _, _, z in range_grid), "expected positive C_a"
    # the documented lower corner is the binding one (5.15 % of F's range above 5 1/h)
    assert min(margins) < 0.06, "the operating range is documented as nearly tight at its corner"


# ---- stiffness: one RK4 step of T_s over the operating range and the input box ----------------------
def test_one_rk4_step_of_t_s_is_stable_over_the_operating_range_and_input_box(plant, range_grid):
    xs, us = [], []
    for c_b, t_r, (c_a, t_k, _, _) in range_grid:
        for f_in in (5.0, 100.0):
            xs.append([c_a, c_b, t_r, t_k])
            us.append([f_in, -4000.0])
    _, fx, _ = plant.f_jac(t(np.array(xs)), t(np.array(us)), plant.nominal_params(len(xs)))
    lam = np.linalg.eigvals(fx.numpy()) * plant.T_s
    amp = np.abs(1 + lam + lam**2 / 2 + lam**3 / 6 + lam**4 / 24)  # RK4's stability function
    assert (lam.real < 0).all(), "expected a stable linearisation over the operating range"
    assert amp.max() < 1.0, f"one RK4 step of T_s is unstable somewhere: max |R| = {amp.max():.3f}"
    assert 1.0 < np.abs(lam).max() < 1.2, f"documented max |λ| T_s ≈ 1.10, got {np.abs(lam).max():.3f}"


# ---- open loop ----------------------------------------------------------------------------------
def test_open_loop_simulation_matches_solve_ivp(plant):
    p = plant.nominal_params()
    sim = PlantSimulator(plant, p, substeps=10)
    u = np.array(plant.u0) + np.array([2.0, 300.0])  # a step away from u0
    x = t(np.array(plant.x0)[None])
    traj = [x[0].numpy()]
    for k in range(200):
        x = sim.step(x, t(u[None]), k * plant.T_s)
        traj.append(x[0].numpy())
    traj = np.array(traj)
    times = plant.T_s * np.arange(201)
    ref = solve_ivp(
        lambda _, z: cstr_f_np(z[None], u[None], DOMPC_P[None])[0],
        (0.0, times[-1]),
        np.array(plant.x0),
        method="Radau",  # at rtol 1e-10 ~1e-10 accurate here (DOP853 at 1e-10: ~3e-7 K off)
        t_eval=times,
        rtol=1e-10,
        atol=1e-12,
    )
    assert ref.success
    typ = np.array([1.0, 1.0, 100.0, 100.0])
    err = (np.abs(traj - ref.y.T) / typ).max()
    assert err < 1e-8, f"expected RK4 (10 substeps) within 1e-8 of solve_ivp, got {err:.2e}"
    moved = (np.abs(ref.y.T[-1] - ref.y.T[0]) / typ).max()
    assert moved > 1e-2, "expected the step to move the state"


# ---- scenario config ------------------------------------------------------------------------------
def test_conf_plant_cstr_yaml_fits_the_schema_the_operating_range_and_the_dynamics(plant, range_grid):
    raw = OmegaConf.load(CONF)
    # schema defaults a plant file may override
    optional = {
        "pretrain_neurons",
        "pretrain_preview",
        "pretrain_imitation",
        "pretrain_hold",
        "pretrain_steps",
    }
    assert set(raw) - optional == set(OmegaConf.load(CONF.with_name("van_de_vusse.yaml"))) - optional, (
        "expected van_de_vusse's keys"
    )
    from rknn_torch.app.schema import PlantConfig

    cfg = OmegaConf.to_container(OmegaConf.merge(OmegaConf.structured(PlantConfig), raw))  # a typo fails here
    assert cfg["name"] == "cstr"
    assert len(cfg["noise_std"]) == plant.n_y and all(s > 0 for s in cfg["noise_std"])
    assert cfg["uncertain_reference"] == list(plant.y_offset)
    plant.check_estimable(cfg["uncertain_estimate"])
    for name, law in cfg["uncertain"].items():
        lo, hi = plant.param_bounds[name]
        assert lo <= law["offset"] - abs(law["amplitude"]) and law["offset"] + abs(law["amplitude"]) <= hi
        periods = cfg["uncertain_steps"] * plant.T_s / law["period"]
        assert 3.5 <= periods <= 5, f"expected ~4 periods of {name}, got {periods:.2f}"
    (cb_lo, cb_hi), (tr_lo, tr_hi) = plant.operating_range
    st, si, co = cfg["staircase"], cfg["sinusoid"], cfg["constant"]
    for q, (lo, hi) in enumerate(plant.operating_range):
        assert all(lo <= v <= hi for v in st["levels"][q]), f"staircase output {q} outside the range"
        assert (
            lo <= si["offset"][q] - abs(si["amplitude"][q])
            and si["offset"][q] + abs(si["amplitude"][q]) <= hi
        )
        assert lo <= co["value"][q] <= hi
    assert all(len(lv) > 1 for lv in st["levels"]), "expected steps on both outputs"
    assert st["steps"] * plant.T_s > st["times"][-1]
    # hold times at least the slowest open-loop time constant over the operating range
    xs = [[z[0], c_b, t_r, z[1]] for c_b, t_r, z in range_grid]
    us = [z[2:] for _, _, z in range_grid]
    _, fx, _ = plant.f_jac(t(np.array(xs)), t(np.array(us)), plant.nominal_params(len(xs)))
    tau = 1.0 / np.abs(np.linalg.eigvals(fx.numpy()).real).min()
    assert min(np.diff(st["times"])) >= tau, f"hold {min(np.diff(st['times']))} h < slowest τ = {tau:.3f} h"

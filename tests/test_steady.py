"""Steady states, operating points, linearisation and steady-state gains (rknn_torch.plants.steady).

The references are independent of the code under test: NumPy transcriptions of eqs. (77)–(78)
(three tanks) and (81) (Van de Vusse) solved by scipy's fsolve, the Van de Vusse branches in
closed form (for given C_B and T the steady state is a quadratic in C_A), and finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
from scipy.optimize import fsolve

from rknn_torch.plants import Plant, Signal, ThreeTank, VanDeVusse
from rknn_torch.plants.steady import (
    SteadyState,
    linearise,
    operating_point,
    solve_steady_state,
    steady_state_gain,
)

F64 = torch.float64

# ---- NumPy transcriptions of the plants (Tables 1 and 2) ----------------------------------------
TT = dict(az13=0.52, az32=0.55, az10=0.26, az20=0.28, az30=0.45, A=0.0154, Sn=5e-5, g=9.81)
VDV = dict(
    k10=1.287e12, k20=1.287e12, k30=9.043e9, E1=9758.3, E2=9758.3, E3=8560.0,
    dH1=4.2, dH2=-11.0, dH3=-41.85, CA0=5.0, T0=403.15, rho=0.9342, Cp=3.01,
)  # fmt: skip


def tt_f(h, u):
    """Eq. (77)–(78), exact flows: dh/dt (m/s)."""
    h1, h2, h3 = h
    c = TT["Sn"] * np.sqrt(2 * TT["g"])

    def q(az, d):
        return az * c * np.sign(d) * np.sqrt(abs(d))

    q13, q32 = q(TT["az13"], h1 - h3), q(TT["az32"], h3 - h2)
    q10, q20, q30 = q(TT["az10"], h1), q(TT["az20"], h2), q(TT["az30"], h3)
    return np.array([u[0] - q13 - q10, u[1] + q32 - q20, q13 - q32 - q30]) / TT["A"]


def vdv_f(x, u):
    """Eq. (81): d(C_A, C_B, T)/dt."""
    ca, cb, T = x
    D, Q = u
    k1 = VDV["k10"] * np.exp(-VDV["E1"] / T)
    k2 = VDV["k20"] * np.exp(-VDV["E2"] / T)
    k3 = VDV["k30"] * np.exp(-VDV["E3"] / T)
    r1, r2, r3 = k1 * ca, k2 * cb, k3 * ca * ca
    heat = (-VDV["dH1"] * r1 - VDV["dH2"] * r2 - VDV["dH3"] * r3 + Q) / (VDV["rho"] * VDV["Cp"])
    return np.array([D * (VDV["CA0"] - ca) - r1 - r3, -D * cb + r1 - r2, heat + D * (VDV["T0"] - T)])


def solve(res, z0):
    """fsolve to round-off; "no further improvement possible" (ier 5… or 3) is fine at a root."""
    z, info, ier, msg = fsolve(res, z0, xtol=1e-13, full_output=True)
    assert np.abs(info["fvec"]).max() < 1e-11, msg
    return z


def tt_fsolve(y):
    """Three tanks: (h3, u1, u2) with levels (h1, h2) = y held, by fsolve (u in 1e-5 m³/s)."""

    def res(z):
        return tt_f((y[0], y[1], z[0]), z[1:] * 1e-5) * 1e3

    z = solve(res, [0.9 * min(y), 5.0, 3.0])
    return np.array([y[0], y[1], z[0]]), z[1:] * 1e-5


def vdv_fsolve(y, x_start=(1.38, 0.95, 407.25), u_start=(22.7, -508.0)):
    """Van de Vusse: all of (x, u) from f = 0, g = y by fsolve from the documented point."""

    def res(z):
        return np.concatenate([vdv_f(z[:3], z[3:]), z[1:3] - np.asarray(y)])

    z = solve(res, [*x_start, *u_start])
    return z[:3], z[3:]


def vdv_branches(cb, T):
    """Every steady state with outputs (C_B, T), in closed form: ``[(C_A, F/V, Q), …]``.

    dC_B/dt = 0 gives F/V = (k1 C_A − k2 C_B)/C_B; into dC_A/dt = 0 that is the quadratic
    −(k1 + k3 C_B) C_A² + (k1 C_A0 + k2 C_B − k1 C_B) C_A − k2 C_B C_A0 = 0; dT/dt = 0 gives Q.
    """
    k1, k2, k3 = (VDV[f"k{i}0"] * np.exp(-VDV[f"E{i}"] / T) for i in (1, 2, 3))
    roots = np.roots([-(k1 + k3 * cb), k1 * VDV["CA0"] + k2 * cb - k1 * cb, -k2 * cb * VDV["CA0"]])
    out = []
    for ca in sorted(r.real for r in roots if abs(r.imag) == 0 and r.real > 0):
        D = (k1 * ca - k2 * cb) / cb
        r1, r2, r3 = k1 * ca, k2 * cb, k3 * ca * ca
        Q = VDV["dH1"] * r1 + VDV["dH2"] * r2 + VDV["dH3"] * r3 - D * (VDV["T0"] - T) * VDV["rho"] * VDV["Cp"]
        if D >= 0:
            out.append((ca, D, Q))
    return out


def t(v):
    return torch.tensor(v, dtype=F64)


# ---- steady states -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "plant", [ThreeTank(flow_eps=0.0), ThreeTank(), VanDeVusse()], ids=["tt", "tt_eps", "vdv"]
)
def test_documented_steady_state_is_recovered_from_its_outputs(plant):
    x0, u0 = plant.steady_state()
    st = solve_steady_state(plant, plant.g(x0, u0))
    assert isinstance(st, SteadyState)
    assert bool(st.ok[0]) and bool(st.inside[0]) and float(st.residual[0]) <= 1e-10
    # the smoothed three-tank flows move the steady state by ~ε²/(4d²) ≈ 5e-5 relative
    rtol = 1e-4 if getattr(plant, "flow_eps", 0.0) > 0 else 1e-9
    torch.testing.assert_close(st.x, x0, rtol=rtol, atol=0.0)
    torch.testing.assert_close(st.u, u0, rtol=rtol, atol=0.0)


def test_three_tank_steady_states_match_fsolve_of_eq77_in_numpy():
    plant = ThreeTank(flow_eps=0.0)
    targets = [(0.2, 0.15), (0.25, 0.2), (0.1, 0.1), (0.3, 0.3), (0.15, 0.25), (0.4, 0.12)]
    st = solve_steady_state(plant, t(targets))
    assert st.x.shape == (6, 3) and st.u.shape == (6, 2) and st.ok.shape == (6,)
    assert bool(st.ok.all()) and bool(st.inside.all())
    for i, y in enumerate(targets):
        x_ref, u_ref = tt_fsolve(y)
        np.testing.assert_allclose(st.x[i].numpy(), x_ref, rtol=1e-9)
        np.testing.assert_allclose(st.u[i].numpy(), u_ref, rtol=1e-9)


def test_van_de_vusse_steady_states_match_fsolve_and_the_closed_form_branch():
    plant = VanDeVusse()
    targets = [(0.95, 407.25), (1.0, 407.25), (0.8, 400.0), (0.9, 410.0), (1.05, 410.0)]
    st = solve_steady_state(plant, t(targets))
    assert bool(st.ok.all()) and bool(st.inside.all())
    for i, y in enumerate(targets):
        x_ref, u_ref = vdv_fsolve(y)
        np.testing.assert_allclose(st.x[i].numpy(), x_ref, rtol=1e-9)
        np.testing.assert_allclose(st.u[i].numpy(), u_ref, rtol=1e-8, atol=1e-9)
        ca, D, Q = vdv_branches(*y)[0]  # the low-dilution branch, the documented one's
        np.testing.assert_allclose(st.x[i, 0].item(), ca, rtol=1e-9)
        np.testing.assert_allclose(st.u[i].numpy(), [D, Q], rtol=1e-8)


def test_van_de_vusse_a_guess_on_the_other_branch_selects_that_branch():
    # (0.9 mol/l, 410 K) has two steady states, both inside the bounds
    plant = VanDeVusse()
    (ca_lo, d_lo, q_lo), (ca_hi, d_hi, q_hi) = vdv_branches(0.9, 410.0)
    assert 0 < d_lo < d_hi < 500 and -1000 < q_lo < 0 and -1000 < q_hi < 0
    y = t([[0.9, 410.0]])
    low = solve_steady_state(plant, y)
    high = solve_steady_state(plant, y, u_guess=t([150.0, -200.0]))
    np.testing.assert_allclose(low.u[0].numpy(), [d_lo, q_lo], rtol=1e-8)
    np.testing.assert_allclose(high.u[0].numpy(), [d_hi, q_hi], rtol=1e-8)
    np.testing.assert_allclose(high.x[0, 0].item(), ca_hi, rtol=1e-9)
    assert bool(high.ok[0]) and bool(high.inside[0])


def test_restarts_prefer_the_branch_inside_the_bounds_over_one_outside():
    # (0.95, 407.25): the second branch needs Q = −1223 kJ/(l h) < −1000; a guess on it converges
    # there, outside; the restarts find the documented branch inside
    plant = VanDeVusse()
    (_, d_lo, q_lo), (ca_hi, d_hi, q_hi) = vdv_branches(0.95, 407.25)
    assert q_hi < -1000 < q_lo
    y, xg, ug = t([[0.95, 407.25]]), t([3.0, 0.95, 407.25]), t([112.0, -1220.0])
    alone = solve_steady_state(plant, y, x_guess=xg, u_guess=ug, restarts=())
    assert bool(alone.ok[0]) and not bool(alone.inside[0])
    np.testing.assert_allclose(alone.u[0].numpy(), [d_hi, q_hi], rtol=1e-8)
    st = solve_steady_state(plant, y, x_guess=xg, u_guess=ug)
    assert bool(st.ok[0]) and bool(st.inside[0])
    np.testing.assert_allclose(st.u[0].numpy(), [d_lo, q_lo], rtol=1e-8)
    # a hopeless state guess: the restarts from the documented state still converge
    bad = solve_steady_state(plant, y, x_guess=t([0.1, 0.1, 300.0]), u_guess=t([400.0, -10.0]))
    assert bool(bad.feasible[0])
    np.testing.assert_allclose(bad.u[0].numpy(), [d_lo, q_lo], rtol=1e-8)


def test_set_point_without_steady_state_inside_the_bounds_is_flagged_and_operating_point_raises():
    plant = ThreeTank(flow_eps=0.0)
    st = solve_steady_state(plant, t([[0.9, 0.2]]))
    assert bool(st.ok[0]) and not bool(st.inside[0])
    _, u_ref = tt_fsolve((0.9, 0.2))
    assert u_ref[0] > plant.u_max[0]  # independent: pump 1 would have to exceed 1e-4 m³/s
    np.testing.assert_allclose(st.u[0].numpy(), u_ref, rtol=1e-9)
    with pytest.raises(ValueError) as err:
        operating_point(plant, [0.9, 0.2])
    msg = str(err.value)
    for part in (
        "three_tank",
        "y1 = 0.9 m",
        "y2 = 0.2 m",
        "outside the bounds",
        "u1 = 0.00014",
        "[0, 0.0001]",
    ):
        assert part in msg, (part, msg)


def test_van_de_vusse_set_point_above_the_attainable_c_b_does_not_converge_and_raises():
    assert vdv_branches(1.2, 407.25) == []  # no real root: C_B = 1.2 mol/l is unattainable at 407.25 K
    plant = VanDeVusse()
    st = solve_steady_state(plant, t([[1.2, 407.25], [0.95, 407.25]]))
    assert st.ok.tolist() == [False, True] and float(st.residual[0]) > 1e-3
    with pytest.raises(ValueError, match=r"van_de_vusse.*C_B = 1\.2 mol/l, T = 407\.25 K.*did not converge"):
        operating_point(plant, torch.tensor([1.2, 407.25], dtype=F64))


def test_operating_point_returns_one_row_physical():
    plant = ThreeTank(flow_eps=0.0)
    x, u = operating_point(plant, (0.25, 0.2))
    assert x.shape == (1, 3) and u.shape == (1, 2) and x.dtype == F64
    x_ref, u_ref = tt_fsolve((0.25, 0.2))
    np.testing.assert_allclose(x[0].numpy(), x_ref, rtol=1e-9)
    np.testing.assert_allclose(u[0].numpy(), u_ref, rtol=1e-9)


def test_each_environment_is_independent_of_the_batch():
    plant = VanDeVusse()
    targets = t([[1.2, 407.25], [0.9, 410.0], [0.95, 407.25], [0.5, 380.0]])
    st = solve_steady_state(plant, targets)
    for i in range(targets.shape[0]):
        one = solve_steady_state(plant, targets[i : i + 1])
        assert bool(one.ok[0]) == bool(st.ok[i]) and bool(one.inside[0]) == bool(st.inside[i])
        if bool(one.ok[0]):
            torch.testing.assert_close(one.u[0], st.u[i], rtol=1e-10, atol=1e-10)


def test_parameters_enter_the_solve():
    # a lower outflow coefficient az20 needs less pump 2 flow for the same levels; eq. 77 by hand
    plant = ThreeTank(flow_eps=0.0)
    p = plant.nominal_params()
    p[0, 3] = 0.2
    st = solve_steady_state(plant, t([[0.2, 0.15]]), p=p)
    x0, u0 = plant.steady_state()
    c = TT["Sn"] * np.sqrt(2 * TT["g"])
    d_q20 = (0.2 - TT["az20"]) * c * np.sqrt(0.15)  # only q20 changes: h3 and u1 stay
    np.testing.assert_allclose(st.u[0].numpy(), [u0[0, 0].item(), u0[0, 1].item() + d_q20], rtol=1e-9)


# ---- a small linear plant: the torch.func path, exact answers ----------------------------------
A_LIN = np.array([[-1.0, 0.5], [0.2, -2.0]])
B_LIN = np.array([[1.0, 0.3], [0.0, 2.0]])
C_LIN = np.array([[1.0, 1.0], [0.0, 2.0]])
U0_LIN = np.array([0.4, 0.6])
X0_LIN = -np.linalg.solve(A_LIN, B_LIN @ U0_LIN)


@dataclass(frozen=True)
class LinParams:
    k: float = 1.0


class LinearPlant(Plant):
    """dx/dt = A x + k B u, y = C x — no hand-written partials (torch.func), g not a selection."""

    name = "linear_test"
    states = (Signal("x1", "-"), Signal("x2", "-"))
    inputs = (Signal("u1", "-"), Signal("u2", "-"))
    outputs = (Signal("y1", "-"), Signal("y2", "-"))
    params = (Signal("k", "-"),)
    nominal = LinParams()
    estimable = ()
    param_bounds = {}
    u_min = (-1.0, 0.0)
    u_max = (1.0, 4.0)
    x_min = (None, None)
    x_max = (None, None)
    T_s = 0.1
    time_unit = "s"
    y_offset = (0.0, 0.0)
    y_scale = (0.5, 2.0)
    x0 = tuple(X0_LIN.tolist())
    u0 = tuple(U0_LIN.tolist())

    def f(self, x, u, p):
        A, B = self.as_tensor(tuple(map(tuple, A_LIN)), x), self.as_tensor(tuple(map(tuple, B_LIN)), x)
        return x @ A.T + p[:, 0:1] * (u @ B.T)

    def g(self, x, u):
        return x @ self.as_tensor(tuple(map(tuple, C_LIN)), x).T


class TooFewInputs(LinearPlant):
    name = "too_few_inputs"
    inputs = (Signal("u1", "-"),)
    u_min, u_max, u0 = (-1.0,), (1.0,), (0.0,)

    def f(self, x, u, p):
        return -x + u


def test_linear_plant_steady_state_and_gain_are_exact():
    plant = LinearPlant()
    y = np.array([[0.3, -0.2], [1.0, 2.0]])
    st = solve_steady_state(plant, t(y.tolist()), p=t([2.0]))
    for i in range(2):
        x = np.linalg.solve(C_LIN, y[i])
        u = -np.linalg.solve(2.0 * B_LIN, A_LIN @ x)
        np.testing.assert_allclose(st.x[i].numpy(), x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.u[i].numpy(), u, rtol=1e-10, atol=1e-12)
    G = -C_LIN @ np.linalg.solve(A_LIN, B_LIN)
    x0, u0 = plant.steady_state()
    np.testing.assert_allclose(steady_state_gain(plant, x0, u0, scaled=False)[0].numpy(), G, rtol=1e-12)
    span, ysc = np.array([2.0, 4.0]), np.array([0.5, 2.0])
    np.testing.assert_allclose(
        steady_state_gain(plant, x0, u0)[0].numpy(), G * span / ysc[:, None], rtol=1e-12
    )
    A, B, C, D = linearise(plant, x0, u0)
    np.testing.assert_allclose(A[0].numpy(), A_LIN, atol=1e-14)
    np.testing.assert_allclose(B[0].numpy(), B_LIN, atol=1e-14)
    np.testing.assert_allclose(C[0].numpy(), C_LIN, atol=1e-14)
    assert D.shape == (1, 2, 2) and float(D.abs().max()) == 0.0


def test_n_u_different_from_n_y_raises_naming_plant_and_sizes():
    with pytest.raises(ValueError, match=r"too_few_inputs.*n_u = 1.*n_y = 2"):
        solve_steady_state(TooFewInputs(), t([[0.0, 0.0]]))


def test_wrong_target_shape_raises():
    with pytest.raises(ValueError, match="y_target"):
        solve_steady_state(ThreeTank(), t([[0.2, 0.15, 0.1]]))


# ---- steady-state gain against finite differences of an fsolve steady state --------------------
def _fd_gain(f_np, x_start, u0, span, y_idx, y_scale, h, central=True):
    """G[q, j] (scaled) from re-solving f(x, u) = 0 for x by fsolve at u0 ± h·span_j."""
    scale = 1.0 / np.abs(f_np(x_start * 1.01, u0)).max()  # O(1) residuals for the fsolve check

    def y_of(u):
        return solve(lambda x: f_np(x, u) * scale, x_start)[y_idx]

    G = np.zeros((len(y_idx), len(u0)))
    for j in range(len(u0)):
        du = np.zeros(len(u0))
        du[j] = h * span[j]
        lo = y_of(u0 - du) if central else y_of(u0)
        G[:, j] = (y_of(u0 + du) - lo) / ((2.0 if central else 1.0) * h) / np.asarray(y_scale)
    return G


def test_three_tank_steady_state_gain_matches_finite_differences_and_pid_docstring():
    plant = ThreeTank(flow_eps=0.0)
    x0, u0 = plant.steady_state()
    G = steady_state_gain(plant, x0, u0)
    assert G.shape == (1, 2, 2)
    ref = _fd_gain(tt_f, x0[0].numpy(), u0[0].numpy(), [1e-4, 1e-4], [0, 1], [0.1, 0.1], 1e-4)
    np.testing.assert_allclose(G[0].numpy(), ref, rtol=1e-6)
    # pid.py: G = [[5.72, 2.79], [2.79, 4.42]] (also with the smoothed flows of the default plant)
    for g in (G[0], steady_state_gain(ThreeTank(), x0, u0)[0]):
        np.testing.assert_allclose(g.numpy(), [[5.72, 2.79], [2.79, 4.42]], atol=0.005)


def test_van_de_vusse_steady_state_gain_matches_finite_differences_and_pid_docstring():
    plant = VanDeVusse()
    x0, u0 = plant.steady_state()
    G = steady_state_gain(plant, x0, u0)[0].numpy()
    args = (vdv_f, x0[0].numpy(), u0[0].numpy(), [500.0, 1000.0], [1, 2], [0.1, 1.0])
    # C_B is strongly curved in F/V: a central step of 1e-4 is off by 6e-6, 1e-5 by 6e-8
    np.testing.assert_allclose(G, _fd_gain(*args, h=1e-5), rtol=1e-6)
    # pid.py quotes [[43.6, −2.97], [150.3, 16.2]]: three entries to the digits given ...
    assert abs(G[0, 0] - 43.6) <= 0.05 and abs(G[0, 1] + 2.97) <= 0.005 and abs(G[1, 1] - 16.2) <= 0.05
    # ... but the exact G21 is 150.63: the quoted 150.3 is a one-sided difference with a step of
    # 1e-4 of the F/V range (C_B is strongly curved in F/V), reproduced here
    assert abs(G[1, 0] - 150.6) <= 0.05
    one_sided = _fd_gain(*args, h=1e-4, central=False)
    assert abs(one_sided[1, 0] - 150.3) <= 0.05 and abs(one_sided[0, 0] - 43.6) <= 0.05


@pytest.mark.parametrize("plant", [ThreeTank(), VanDeVusse()], ids=["tt", "vdv"])
def test_linearise_matches_central_differences_of_f_and_gain_is_d_minus_c_ainv_b(plant):
    x0, u0 = plant.steady_state()
    x, u = x0 * 1.01, u0 * 0.98  # off the steady state: linearise does not need one
    A, B, C, D = linearise(plant, x, u)
    p = plant.nominal_params()
    for M, arg, n in ((A, "x", plant.n_x), (B, "u", plant.n_u)):
        for k in range(n):
            base = x if arg == "x" else u
            h = 1e-6 * max(abs(float(base[0, k])), 1e-3)
            e = torch.zeros_like(base)
            e[0, k] = h
            fp = plant.f(x + e, u, p) if arg == "x" else plant.f(x, u + e, p)
            fm = plant.f(x - e, u, p) if arg == "x" else plant.f(x, u - e, p)
            torch.testing.assert_close(M[0, :, k], ((fp - fm) / (2 * h))[0], rtol=1e-5, atol=1e-8)
    sel = torch.zeros(2, 3, dtype=F64)
    sel[0, plant.output_states[0]] = sel[1, plant.output_states[1]] = 1.0
    torch.testing.assert_close(C[0], sel)
    G = steady_state_gain(plant, x0, u0, scaled=False)[0]
    A0, B0, C0, D0 = (m[0].numpy() for m in linearise(plant, x0, u0))
    np.testing.assert_allclose(G.numpy(), D0 - C0 @ np.linalg.inv(A0) @ B0, rtol=1e-10)


def test_steady_state_gain_is_batched():
    plant = VanDeVusse()
    st = solve_steady_state(plant, t([[0.95, 407.25], [0.8, 400.0]]))
    G = steady_state_gain(plant, st.x, st.u)
    assert G.shape == (2, 2, 2)
    torch.testing.assert_close(G[1], steady_state_gain(plant, st.x[1], st.u[1])[0])


@pytest.mark.parametrize("plant", [ThreeTank(), VanDeVusse()], ids=["three_tank", "van_de_vusse"])
def test_the_line_search_one_fraction_at_a_time_equals_the_batched_search(plant, monkeypatch):
    """From ``ops.ONE_BY_ONE_BATCH`` environments on, the Newton step's backtracking tries its
    fractions one after the other (a tenth of the memory): the same step bit for bit as all
    fractions in one batched call — including a non-finite start and (Van de Vusse) environments
    where no fraction passes the Armijo test, so the least residual is kept — and each step is the
    rule's own choice, recomputed here environment by environment."""
    import rknn_torch.ops as ops
    from rknn_torch.plants.steady import LINE_SEARCH, newton_step

    g = torch.Generator().manual_seed(3)
    M = 64
    x0 = torch.tensor(plant.x0, dtype=F64).expand(M, -1)
    x = x0 * (1 + 0.3 * torch.randn(M, plant.n_x, generator=g, dtype=F64))
    u = plant.unscale_u(torch.rand(M, plant.n_u, generator=g, dtype=F64))
    y = plant.g(x0 * (1 + 0.2 * torch.randn(M, plant.n_x, generator=g, dtype=F64)), u)
    p = plant.nominal_params().to(F64).expand(M, -1)
    x[5] = float("nan")
    monkeypatch.setattr(ops, "ONE_BY_ONE_BATCH", 10**9)
    batched = newton_step(plant, x, u, y, p)
    monkeypatch.setattr(ops, "ONE_BY_ONE_BATCH", 1)
    looped = newton_step(plant, x, u, y, p)
    for a, b in zip(batched, looped, strict=True):
        assert torch.equal(torch.nan_to_num(a), torch.nan_to_num(b)) and torch.equal(a.isnan(), b.isnan())
    # the rule, environment by environment, in plain Python: the capped Newton step from the
    # module's residual and Jacobian, then the first fraction that lowers ‖r‖ by 1 − 1e-4 α,
    # else the fraction of least ‖r‖
    from rknn_torch.plants.steady import _scaled_system

    xs = torch.tensor(plant.x0, dtype=F64).abs() + 1e-2
    ys = plant.scale_y(y)
    z_new = torch.cat([batched[0] / xs, plant.scale_u(batched[1])], dim=1)
    passed = fallback = 0
    for i in range(M):
        if i == 5:
            continue
        xi, ui, pi, ysi = x[i : i + 1], u[i : i + 1], p[i : i + 1], ys[i : i + 1]
        r, jac = _scaled_system(plant, xi, ui, pi, ysi, xs)
        dz = torch.linalg.solve(jac[0], -r[0])
        dz = dz * min(1.0, 0.5 / float(dz.abs().max()))
        z0 = torch.cat([xi / xs, plant.scale_u(ui)], dim=1)[0]

        def norm(z, pi=pi, ysi=ysi):
            xc, uc = (z[: plant.n_x] * xs).unsqueeze(0), plant.unscale_u(z[plant.n_x :].unsqueeze(0))
            rc = torch.cat(
                [plant.f(xc, uc, pi) * plant.T_s / xs, plant.scale_y(plant.g(xc, uc)) - ysi], dim=1
            )
            v = float(rc.norm())
            return v if np.isfinite(v) else np.inf

        norms = [norm(z0 + a * dz) for a in LINE_SEARCH]
        ok = [n <= (1 - 1e-4 * a) * float(r.norm()) for n, a in zip(norms, LINE_SEARCH, strict=True)]
        k = ok.index(True) if any(ok) else int(np.argmin(norms))
        passed, fallback = passed + any(ok), fallback + (not any(ok))
        torch.testing.assert_close(z_new[i], z0 + LINE_SEARCH[k] * dz, rtol=1e-9, atol=1e-12)
    assert passed > 0
    if isinstance(plant, VanDeVusse):  # its far starts include steps no fraction of which passes
        assert fallback > 0, f"the sample should have both cases: {passed} passed, {fallback} fell back"

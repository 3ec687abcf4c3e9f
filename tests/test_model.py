"""The RK model (eqs. 19–25, 45–49) and the simulated plant against ``scipy.integrate.solve_ivp``.

The reference right-hand sides are eqs. (77)–(78) and (81) written again in numpy; solve_ivp
(DOP853, rtol = 1e-10) integrates them period by period with the input held (zero-order hold).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from rknn_torch.integrators import rk_step
from rknn_torch.model import RKModel, expand_params
from rknn_torch.plants import ThreeTank, VanDeVusse
from rknn_torch.sim.simulator import PlantSimulator

DT = torch.float64


# ---- independent right-hand sides -----------------------------------------------------------
def three_tank_rhs(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Eqs. (77)–(78), exact sgn·sqrt flows; rows are environments."""
    h1, h2, h3 = x[:, 0], x[:, 1], x[:, 2]
    az13, az32, az10, az20, az30, area, sn, g = (p[:, i] for i in range(8))
    q13 = az13 * sn * np.sign(h1 - h3) * np.sqrt(2 * g * np.abs(h1 - h3))
    q32 = az32 * sn * np.sign(h3 - h2) * np.sqrt(2 * g * np.abs(h3 - h2))
    q10 = az10 * sn * np.sqrt(2 * g * np.abs(h1))
    q20 = az20 * sn * np.sqrt(2 * g * np.abs(h2))
    q30 = az30 * sn * np.sqrt(2 * g * np.abs(h3))
    return np.stack(
        [(u[:, 0] - q13 - q10) / area, (u[:, 1] + q32 - q20) / area, (q13 - q32 - q30) / area], axis=1
    )


def van_de_vusse_rhs(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Eq. (81); rows are environments."""
    ca, cb, temp = x[:, 0], x[:, 1], x[:, 2]
    k10, k20, k30, e1, e2, e3, dh1, dh2, dh3, ca0, t0, rho, cp = (p[:, i] for i in range(13))
    d, q = u[:, 0], u[:, 1]
    r1 = k10 * np.exp(-e1 / temp) * ca
    r2 = k20 * np.exp(-e2 / temp) * cb
    r3 = k30 * np.exp(-e3 / temp) * ca**2
    return np.stack(
        [
            d * (ca0 - ca) - r1 - r3,
            -d * cb + r1 - r2,
            (-dh1 * r1 - dh2 * r2 - dh3 * r3) / (rho * cp) + d * (t0 - temp) + q / (rho * cp),
        ],
        axis=1,
    )


def reference_trajectory(rhs, x0, u_seq, param_law, t_s, hold=None):
    """States at the ends of the periods, ``(B, N, n_x)``, from solve_ivp.

    ``u_seq (B, N, n_u)`` is held over each period. ``param_law(t) -> (B, n_p)``. With ``hold``
    = m, the parameters are also held, at their value at the start of each of m equal sub-intervals.
    """
    batch, n_x = x0.shape
    x = x0.copy()
    out = []
    for n in range(u_seq.shape[1]):
        u = u_seq[:, n]
        edges = np.linspace(n * t_s, (n + 1) * t_s, (hold or 1) + 1)
        for t_a, t_b in zip(edges[:-1], edges[1:], strict=True):
            p_held = param_law(t_a)

            def fun(t, z, u=u, p_held=p_held):
                return rhs(z.reshape(batch, n_x), u, p_held if hold else param_law(t)).ravel()

            sol = solve_ivp(fun, (t_a, t_b), x.ravel(), method="DOP853", rtol=1e-10, atol=1e-13)
            assert sol.success, sol.message
            x = sol.y[:, -1].reshape(batch, n_x)
        out.append(x)
    return np.stack(out, axis=1)


def model_trajectory(model, x0, u_seq, p):
    x, p = torch.from_numpy(x0), torch.from_numpy(p)
    out = []
    for n in range(u_seq.shape[1]):
        x = model(x, torch.from_numpy(u_seq[:, n]), p)
        out.append(x)
    return torch.stack(out, dim=1).numpy()


def simulator_trajectory(sim, x0, u_seq):
    x = torch.from_numpy(x0)
    out = []
    for n in range(u_seq.shape[1]):
        x = sim.step(x, torch.from_numpy(u_seq[:, n]), n * sim.T_s)
        out.append(x)
    return torch.stack(out, dim=1).numpy()


# ---- scenarios: 3 environments, 100 periods, inputs changing every period -------------------
N_STEPS = 100


def tank_scenario_no_crossing():
    """h1 > h3 > h2 throughout (checked), so the exact flows are smooth along the trajectory."""
    rng = np.random.default_rng(0)
    x0 = np.array([[0.3, 0.1, 0.2], [0.4, 0.1, 0.25], [0.25, 0.12, 0.18]])
    u_seq = np.stack([rng.uniform(4e-5, 1e-4, (3, N_STEPS)), rng.uniform(0.0, 3e-5, (3, N_STEPS))], axis=-1)
    return x0, u_seq


def tank_scenario_crossing():
    """Inputs over the whole box; levels of neighbouring tanks cross (checked)."""
    rng = np.random.default_rng(1)
    x0 = np.array([[0.2, 0.15, 0.142999], [0.35, 0.1, 0.2], [0.1, 0.3, 0.2]])
    return x0, rng.uniform(0.0, 1e-4, (3, N_STEPS, 2))


def vdv_scenario():
    rng = np.random.default_rng(2)
    x0 = np.array([[1.3775924, 0.95, 407.25], [2.0, 0.8, 400.0], [1.0, 1.1, 415.0]])
    u_seq = np.stack([rng.uniform(5.0, 100.0, (3, N_STEPS)), rng.uniform(-900.0, -100.0, (3, N_STEPS))], -1)
    return x0, u_seq


def _sign_changes(ref):
    d13, d32 = ref[..., 0] - ref[..., 2], ref[..., 2] - ref[..., 1]
    return int((np.diff(np.sign(d13), axis=1) != 0).sum() + (np.diff(np.sign(d32), axis=1) != 0).sum())


# Tolerances. RK4's global error scales as h^4 where the right-hand side is smooth. Measured:
#   three tanks, no crossing, 10 substeps (h = 0.1 s): 4e-12 m (6e-11 at 5, 2e-13 at 20);
#   tolerance 2e-10 m, which also covers solve_ivp's own error at rtol = 1e-10.
#   Van de Vusse, 20 substeps (h = 5e-4 h): 2.6e-7 mol/l, 1.2e-6 K (17× less than at 10);
#   tolerance 2e-6 mol/l and 1e-5 K, ~8× margin, while 1 substep (the paper's) is off by 0.17 mol/l.
TANK_ATOL = 2e-10
VDV_ATOL = np.array([2e-6, 2e-6, 1e-5])


def test_three_tank_rk_model_matches_solve_ivp_over_100_periods_when_flows_are_smooth():
    plant = ThreeTank(flow_eps=0.0)
    x0, u_seq = tank_scenario_no_crossing()
    p = plant.nominal_params(3).numpy()
    ref = reference_trajectory(three_tank_rhs, x0, u_seq, lambda t: p, plant.T_s)
    assert _sign_changes(ref) == 0, "scenario meant to keep h1 > h3 > h2"
    got = model_trajectory(RKModel(plant, substeps=10), x0, u_seq, p)
    err = np.abs(got - ref).max()
    assert err < TANK_ATOL, f"expected the RK model within {TANK_ATOL} m of solve_ivp, got {err:.2e}"


def test_three_tank_rk_model_matches_solve_ivp_when_levels_cross_to_a_looser_tolerance():
    # Where h1 - h3 or h3 - h2 changes sign, sgn(d)·sqrt|d| is not differentiable: RK4 drops to
    # low order over the step that crosses, and solve_ivp itself disagrees with Radau by ~6e-10.
    # Measured 1.2e-6 m at 10 substeps (5e-8 at 20); tolerance 5e-6 m (levels are 0.1–0.4 m).
    plant = ThreeTank(flow_eps=0.0)
    x0, u_seq = tank_scenario_crossing()
    p = plant.nominal_params(3).numpy()
    ref = reference_trajectory(three_tank_rhs, x0, u_seq, lambda t: p, plant.T_s)
    assert _sign_changes(ref) > 0, "scenario meant to cross h1 = h3 or h3 = h2"
    err = np.abs(model_trajectory(RKModel(plant, substeps=10), x0, u_seq, p) - ref).max()
    assert err < 5e-6, f"expected the RK model within 5e-6 m of solve_ivp across crossings, got {err:.2e}"


def test_van_de_vusse_rk_model_matches_solve_ivp_over_100_periods():
    plant = VanDeVusse()
    x0, u_seq = vdv_scenario()
    p = plant.nominal_params(3).numpy()
    ref = reference_trajectory(van_de_vusse_rhs, x0, u_seq, lambda t: p, plant.T_s)
    err = np.abs(model_trajectory(RKModel(plant, substeps=20), x0, u_seq, p) - ref).max(axis=(0, 1))
    assert (err < VDV_ATOL).all(), f"expected errors below {VDV_ATOL} (C_A, C_B, T), got {err}"
    # the test can tell: one RK4 step per period (the paper's setting) is visibly coarser
    err1 = np.abs(model_trajectory(RKModel(plant, substeps=1), x0, u_seq, p) - ref).max(axis=(0, 1))
    assert (err1 > 100 * VDV_ATOL).all()


def test_plant_simulator_with_fixed_params_matches_solve_ivp():
    tank = ThreeTank(flow_eps=0.0)
    x0, u_seq = tank_scenario_no_crossing()
    p = tank.nominal_params(3)
    ref = reference_trajectory(three_tank_rhs, x0, u_seq, lambda t: p.numpy(), tank.T_s)
    err = np.abs(simulator_trajectory(PlantSimulator(tank, p, substeps=10), x0, u_seq) - ref).max()
    assert err < TANK_ATOL, f"expected the simulated tanks within {TANK_ATOL} m of solve_ivp, got {err:.2e}"

    vdv = VanDeVusse()
    x0, u_seq = vdv_scenario()
    p = vdv.nominal_params(3)
    ref = reference_trajectory(van_de_vusse_rhs, x0, u_seq, lambda t: p.numpy(), vdv.T_s)
    err = np.abs(simulator_trajectory(PlantSimulator(vdv, p, substeps=20), x0, u_seq) - ref).max(axis=(0, 1))
    assert (err < VDV_ATOL).all(), f"expected the simulated reactor within {VDV_ATOL}, got {err}"


def _tank_az13_law(batch: int):
    """Section 5.1.3: az13(t) = 0.52 + 0.28 sin(2π t / 150), t in s."""
    nominal = ThreeTank().nominal_params(batch).numpy()

    def law(t: float) -> np.ndarray:
        p = nominal.copy()
        p[:, 0] = 0.52 + 0.28 * math.sin(2 * math.pi * t / 150)
        return p

    return law


def _vdv_ca0_law(batch: int):
    """C_A0(t) = 5 + 0.5 sin(2π t / 0.25 h): faster than section 5.2.3's law, to be visible in 1 h."""
    nominal = VanDeVusse().nominal_params(batch).numpy()

    def law(t: float) -> np.ndarray:
        p = nominal.copy()
        p[:, 9] = 5.0 + 0.5 * math.sin(2 * math.pi * t / 0.25)
        return p

    return law


def test_plant_simulator_with_time_varying_params_matches_held_param_solve_ivp_tightly():
    # The simulator holds p(t) at the start of each substep: with the same hold in the
    # reference only RK4's h^4 error remains (30 periods to keep the 300 solve_ivp calls quick).
    tank = ThreeTank(flow_eps=0.0)
    x0, u_seq = tank_scenario_no_crossing()
    u_seq = u_seq[:, :30]
    law = _tank_az13_law(3)
    ref = reference_trajectory(three_tank_rhs, x0, u_seq, law, tank.T_s, hold=10)
    sim = PlantSimulator(tank, lambda t: torch.from_numpy(law(t)), substeps=10)
    err = np.abs(simulator_trajectory(sim, x0, u_seq) - ref).max()
    assert err < TANK_ATOL, f"expected the held-parameter simulation within {TANK_ATOL} m, got {err:.2e}"


@pytest.mark.parametrize("case", ["three_tank", "van_de_vusse"])
def test_plant_simulator_with_time_varying_params_matches_non_autonomous_ode_to_first_order(case):
    # Holding p over a substep is a first-order (in h) approximation of the non-autonomous ODE.
    # Measured: three tanks 7.4e-5 m at 10 substeps, Van de Vusse 2.7e-3 mol/l, 3.0e-2 K; both
    # halve exactly with h. Tolerances: 2e-4 m and (6e-3, 6e-3, 6e-2), and the error must halve.
    if case == "three_tank":
        plant, (x0, u_seq), law, atol = ThreeTank(0.0), tank_scenario_no_crossing(), _tank_az13_law(3), 2e-4
        rhs = three_tank_rhs
    else:
        plant, (x0, u_seq), law = VanDeVusse(), vdv_scenario(), _vdv_ca0_law(3)
        atol, rhs = np.array([6e-3, 6e-3, 6e-2]), van_de_vusse_rhs
    ref = reference_trajectory(rhs, x0, u_seq, law, plant.T_s)
    errs = []
    for substeps in (10, 20):
        sim = PlantSimulator(plant, lambda t: torch.from_numpy(law(t)), substeps=substeps)
        errs.append(np.abs(simulator_trajectory(sim, x0, u_seq) - ref).max(axis=(0, 1)))
    assert (errs[0] < atol).all(), f"expected errors below {atol}, got {errs[0]}"
    ratio = errs[0] / errs[1]
    assert ((1.8 < ratio) & (ratio < 2.2)).all(), f"expected first-order convergence (ratio 2), got {ratio}"


def test_plant_simulator_keeps_states_inside_physical_bounds_and_checks_shapes():
    tank = ThreeTank(flow_eps=0.0)
    sim = PlantSimulator(tank, tank.nominal_params(2), substeps=5)
    x = torch.tensor([[1e-8, 0.0, 1e-9], [0.3, 0.2, 0.1]], dtype=DT)
    u = torch.zeros(2, 2, dtype=DT)
    # near-empty tanks: sqrt|h| is stiff there and a plain RK4 substep overshoots below 0
    unclipped = rk_step(tank.f, x, u, tank.nominal_params(2), sim.T_s / sim.substeps)
    assert (unclipped < 0).any(), "scenario meant to make an unclipped RK4 step negative"
    for n in range(20):
        x = sim.step(x, u, float(n))
        assert (x >= 0).all(), f"expected levels ≥ 0, got {x}"
    with pytest.raises(ValueError, match="expected"):
        sim.step(x, torch.zeros(2, 3, dtype=DT), 0.0)
    with pytest.raises(ValueError, match="true params"):
        PlantSimulator(tank, tank.nominal_params(2)[:, :5]).step(x, u, 0.0)
    with pytest.raises(ValueError, match="substeps"):
        PlantSimulator(tank, tank.nominal_params(2), substeps=0)
    torch.testing.assert_close(sim.measure(x, u), x[:, :2])


# ---- rollout --------------------------------------------------------------------------------
# Inputs for the one-period tests. Van de Vusse: F/V ≤ 100 1/h, because with one RK4 step per
# T_s = 0.01 h (the paper's setting, substeps = 1) the model is unstable for F/V ≳ 220 1/h
# (|h λ| > 2.79, see test_van_de_vusse_single_rk4_step_is_unstable_at_high_dilution).
INPUT_BOX = {
    "three_tank": (torch.tensor([1e-5, 1e-5], dtype=DT), torch.tensor([9e-5, 9e-5], dtype=DT)),
    "van_de_vusse": (torch.tensor([5.0, -900.0], dtype=DT), torch.tensor([100.0, -100.0], dtype=DT)),
}


def _point(plant, batch=4, seed=0):
    """States ±5 % around the steady state (T ±1 %), inputs in INPUT_BOX, parameters ±5 %
    (activation energies ±0.5 %: exp(-E/T) with E/T ≈ 24 turns 5 % on E into a factor 3 on a rate)."""
    gen = torch.Generator().manual_seed(seed)
    x0, _ = plant.steady_state(batch)
    x_spread = torch.full((plant.n_x,), 0.05, dtype=DT)
    p_spread = torch.full((plant.n_p,), 0.05, dtype=DT)
    if plant.name == "van_de_vusse":
        x_spread[2] = 0.01
        p_spread[3:6] = 0.005
    x = x0 * (1 + x_spread * (2 * torch.rand(batch, plant.n_x, generator=gen, dtype=DT) - 1))
    lo, hi = INPUT_BOX[plant.name]
    u = lo + (hi - lo) * torch.rand(batch, plant.n_u, generator=gen, dtype=DT)
    p = plant.nominal_params(batch) * (
        1 + p_spread * (2 * torch.rand(batch, plant.n_p, generator=gen, dtype=DT) - 1)
    )
    return x, u, p


PLANTS_ = {"three_tank": ThreeTank, "van_de_vusse": VanDeVusse}


@pytest.fixture(params=sorted(PLANTS_))
def plant(request):
    return PLANTS_[request.param]()


def test_rollout_shapes_and_outputs_are_g_of_predicted_states(plant):
    model = RKModel(plant)
    x, u, p = _point(plant)
    x_pred, y_pred = model.rollout(x, u, p, horizon=5)
    assert x_pred.shape == (4, 5, plant.n_x) and y_pred.shape == (4, 5, plant.n_y)
    for k in range(5):
        # ŷ[n+k] = g(x̂[n+k], u[n]) (decision on eq. 45 vs 48–50); g selects measured states
        torch.testing.assert_close(y_pred[:, k], plant.g(x_pred[:, k], u), rtol=0, atol=0)
    meas = [1, 2] if plant.name == "van_de_vusse" else [0, 1]
    torch.testing.assert_close(y_pred, x_pred[..., meas], rtol=0, atol=0)


def test_rollout_equals_repeated_steps_with_input_held(plant):
    model = RKModel(plant, substeps=2)
    x, u, p = _point(plant, seed=1)
    x_pred, _ = model.rollout(x, u, p, horizon=6)
    xk = x
    for k in range(6):
        xk = model.step(xk, u, p)
        torch.testing.assert_close(x_pred[:, k], xk, rtol=0, atol=0, msg=f"step {k + 1}")


def test_rollout_horizon_below_one_raises(plant):
    model = RKModel(plant)
    x, u, p = _point(plant)
    for k in (0, -1):
        with pytest.raises(ValueError, match="horizon"):
            model.rollout(x, u, p, k)


def test_checked_entry_points_reject_bad_shapes_and_bad_settings(plant):
    model = RKModel(plant)
    x, u, p = _point(plant)
    with pytest.raises(ValueError, match="expected"):
        model(x[:, :-1], u, p)
    with pytest.raises(ValueError, match="expected"):
        model.checked_rollout(x, u, p[:, :-1], 3)
    with pytest.raises(ValueError, match="substeps"):
        RKModel(plant, substeps=0)
    with pytest.raises(ValueError, match="T_s"):
        RKModel(plant, T_s=0.0)
    with pytest.raises(ValueError, match="rk99"):
        RKModel(plant, tableau="rk99")
    assert RKModel(plant).T_s == plant.T_s and RKModel(plant, tableau="euler").tableau.name == "euler"


def test_one_model_step_equals_rk4_written_out_as_in_eqs_19_to_24(plant):
    model = RKModel(plant)
    x, u, p = _point(plant, seed=2)
    ts = plant.T_s
    k1 = ts * plant.f(x, u, p)
    k2 = ts * plant.f(x + k1 / 2, u, p)
    k3 = ts * plant.f(x + k2 / 2, u, p)
    k4 = ts * plant.f(x + k3, u, p)
    torch.testing.assert_close(model.step(x, u, p), x + k1 / 6 + 2 * k2 / 6 + 2 * k3 / 6 + k4 / 6)


def test_expand_params_accepts_vector_or_batch_and_rejects_wrong_shape():
    p = torch.arange(3.0, dtype=DT)
    assert expand_params(p, 4, 3).shape == (4, 3)
    assert expand_params(p.expand(4, 3), 4, 3).shape == (4, 3)
    with pytest.raises(ValueError, match="expected"):
        expand_params(torch.zeros(2, 3, dtype=DT), 4, 3)
    with pytest.raises(ValueError, match="expected"):
        expand_params(torch.zeros(4, dtype=DT), 4, 3)


def test_batched_rollout_equals_loop_of_single_environment_rollouts(plant):
    model = RKModel(plant, substeps=2)
    x, u, p = _point(plant, batch=5, seed=3)
    xb, yb = model.rollout(x, u, p, 5)
    for b in range(5):
        xs, ys = model.rollout(x[b : b + 1], u[b : b + 1], p[b : b + 1], 5)
        torch.testing.assert_close(xs, xb[b : b + 1], rtol=1e-15, atol=0)
        torch.testing.assert_close(ys, yb[b : b + 1], rtol=1e-15, atol=0)


def test_float32_rollout_is_float32_and_close_to_float64(plant):
    model = RKModel(plant)
    x, u, p = _point(plant, seed=4)
    x64, y64 = model.rollout(x, u, p, 5)
    x32, y32 = model.rollout(x.float(), u.float(), p.float(), 5)
    assert x32.dtype == y32.dtype == torch.float32
    # float32 carries ~6e-8 relative; five RK4 steps with E/T ≈ 24 amplification in eq. (81)
    # stay well inside 1e-5 relative to the state's magnitude.
    rel = ((x32.double() - x64).abs() / x64.abs()).max().item()
    assert rel < 1e-5, f"expected float32 rollout within 1e-5 relative of float64, got {rel:.2e}"


# ---- gradcheck ------------------------------------------------------------------------------
# Van de Vusse parameters span 1e12 (k10) to 1 (rho): gradcheck's absolute perturbation 1e-6 is
# lost on k10 and huge on nothing, so the check differentiates w.r.t. a multiplicative factor
# s ≈ 1 with p = p_nominal · s (∂/∂s_i = p_i ∂/∂p_i, every entry then O(f)). States and inputs
# are O(1)–O(1e3) and passed as they are. The three-tank parameters are differentiated directly.
def _grad_args(plant, seed):
    x, u, p = _point(plant, batch=2, seed=seed)
    s = torch.ones_like(p) + 0.01 * torch.rand(
        p.shape, dtype=DT, generator=torch.Generator().manual_seed(seed)
    )
    if plant.name == "van_de_vusse":
        return x, u, s.requires_grad_(), (lambda ss: p * ss)
    return x, u, (p * s).requires_grad_(), (lambda pp: pp)


def test_plant_f_passes_gradcheck_wrt_x_u_p(plant):
    x, u, q, to_p = _grad_args(plant, 10)
    args = (x.requires_grad_(), u.requires_grad_(), q)
    assert torch.autograd.gradcheck(lambda xx, uu, qq: plant(xx, uu, to_p(qq)), args)


def test_rk_model_step_passes_gradcheck_wrt_x_u_p(plant):
    model = RKModel(plant, substeps=2)
    x, u, q, to_p = _grad_args(plant, 11)
    args = (x.requires_grad_(), u.requires_grad_(), q)
    assert torch.autograd.gradcheck(lambda xx, uu, qq: model(xx, uu, to_p(qq)), args)


def test_rk_model_rollout_passes_gradcheck_wrt_x_u_p(plant):
    model = RKModel(plant)
    x, u, q, to_p = _grad_args(plant, 12)
    args = (x.requires_grad_(), u.requires_grad_(), q)
    assert torch.autograd.gradcheck(lambda xx, uu, qq: model.rollout(xx, uu, to_p(qq), 3), args)


# ---- stability of the discretisation --------------------------------------------------------
def _spectral_radius(model, x, u, p):
    a = torch.autograd.functional.jacobian(lambda xx: model.step(xx, u, p), x)[0, :, 0, :]
    return torch.linalg.eigvals(a).abs().max().item()


def test_van_de_vusse_single_rk4_step_is_unstable_at_high_dilution():
    # The continuous plant is stable at the operating point for every F/V in [0, 500] 1/h, but the
    # fastest eigenvalue is ≈ -(F/V + k1 + 2 k3 C_A): one RK4 step of T_s = 0.01 h leaves RK4's
    # stability region (|h λ| ≤ 2.79) above F/V ≈ 220 1/h. Four substeps are stable on the box.
    plant = VanDeVusse()
    x, _ = plant.steady_state()
    p = plant.nominal_params()
    one, four = RKModel(plant, substeps=1), RKModel(plant, substeps=4)
    for dil in (0.0, 50.0, 100.0, 200.0, 300.0, 500.0):
        u = torch.tensor([[dil, -500.0]], dtype=DT)
        assert _spectral_radius(four, x, u, p) < 1.0, f"expected a stable 4-substep model at F/V = {dil}"
        rho1 = _spectral_radius(one, x, u, p)
        assert (rho1 < 1.0) == (dil <= 200.0), f"F/V = {dil}: one-step spectral radius {rho1:.3g}"


def _rk4_stability(z: torch.Tensor) -> torch.Tensor:
    """RK4's stability polynomial R(z) = 1 + z + z²/2 + z³/6 + z⁴/24."""
    return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24


#: the states each built-in plant's ``model_substeps`` is chosen for (its docstring says why)
REACHABLE = {
    "three_tank": ((0.02, 0.8), (0.02, 0.8), (0.02, 0.8)),  # m
    "van_de_vusse": ((0.0, 5.0), (0.0, 1.5), (380.0, 430.0)),  # mol/l, mol/l, K
    "cstr": ((0.2, 4.2), (0.2, 1.5), (80.0, 150.0), (70.0, 150.0)),  # mol/l, mol/l, °C, °C
}


@pytest.mark.parametrize("name", sorted(REACHABLE))
def test_the_plants_model_substeps_keep_one_model_step_stable_at_every_input_bound(name):
    """|R(λ T_s / s)| ≤ 1 for every decaying eigenvalue of ∂f/∂x over the reachable states, at
    every corner of the input box, with s = ``model_substeps`` — and s − 1 would not do."""
    from rknn_torch.plants import make_plant

    plant = make_plant(name)
    X = torch.cartesian_prod(*[torch.linspace(a, b, 7, dtype=DT) for a, b in REACHABLE[name]])
    lo, hi = plant.u_bounds(X)
    corners = torch.cartesian_prod(*[torch.stack([lo[j], hi[j]]) for j in range(plant.n_u)])

    def worst(s: int) -> float:
        out = 0.0
        for u in corners:
            _, A, _ = plant.f_jac(X, u.expand(X.shape[0], -1), plant.nominal_params(X.shape[0]), "x")
            ev = torch.linalg.eigvals(A)
            ev = ev[ev.real < 0]
            out = max(out, float(_rk4_stability(ev * (plant.T_s / s)).abs().max()))
        return out

    s = plant.model_substeps
    assert worst(s) <= 1.0 + 1e-9, f"{name}: {s} substep(s) leave RK4's stability region ({worst(s):.3f})"
    if s > 1:
        assert worst(s - 1) > 1.0, f"{name}: {s - 1} substeps would do; model_substeps is not the fewest"


def test_van_de_vusse_prediction_at_the_dilution_bound_stays_finite_and_accurate():
    """At F/V = 500 1/h the paper's one-step model diverges within the horizon (NaN); the plant's
    own substeps (3) predict 5 steps stably, within 6 % of a fine integration (RK4, 100 substeps)
    at this extreme input — a prediction to steer by, no longer a divergence."""
    plant = VanDeVusse()
    x, _ = plant.steady_state()
    p = plant.nominal_params()
    u = torch.tensor([[500.0, -1000.0]], dtype=DT)
    fine = RKModel(plant, substeps=100).rollout(x, u, p, 5)[0]
    paper = RKModel(plant, substeps=1).rollout(x, u, p, 5)[0]
    ours = RKModel(plant, substeps=plant.model_substeps).rollout(x, u, p, 5)[0]
    assert not bool(torch.isfinite(paper).all()), "the one-step model should diverge here"
    # measured: errors (0.060 mol/l, 0.019 mol/l, 0.21 K) on (4.37, 0.36, 405.4): relative 1.4 %,
    # 5.4 %, 0.05 %; bound 10 %
    assert bool(torch.isfinite(ours).all())
    rel = float(((ours - fine).abs() / fine.abs()).max())
    assert rel < 0.1, f"expected the 3-substep prediction within 10 % of the fine one, got {rel:.2e}"

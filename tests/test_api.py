"""The public API, used as a user would: ``import rknn_torch as rk`` and nothing deeper.

The main test closes the loop around a plant the project does not simulate — the three-tank
equations (77)–(78) written out here in NumPy and integrated by ``scipy.integrate.solve_ivp`` —
with the RK-NN controller's step interface, and checks that it tracks a staircase.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

import rknn_torch as rk

# Table 1 of the paper: az13, az32, az10, az20, az30, A (m²), Sn (m²), g (m/s²)
AZ13, AZ32, AZ10, AZ20, AZ30, AREA, SN, G = 0.52, 0.55, 0.26, 0.28, 0.45, 0.0154, 5e-5, 9.81


def tanks_rhs(t, h, u):
    """Eqs. (77)–(78), exact signed square roots, levels kept ≥ 0 by the solver's event-free form."""
    h1, h2, h3 = np.maximum(h, 0.0)

    def q(az, d):
        return az * SN * np.sign(d) * np.sqrt(2 * G * abs(d))

    q13, q32, q10, q20, q30 = q(AZ13, h1 - h3), q(AZ32, h3 - h2), q(AZ10, h1), q(AZ20, h2), q(AZ30, h3)
    return [(u[0] - q13 - q10) / AREA, (u[1] + q32 - q20) / AREA, (q13 - q32 - q30) / AREA]


def test_the_rknn_controller_tracks_a_staircase_on_a_plant_it_does_not_simulate():
    ctrl = rk.RKNNController("three_tank")
    plant = ctrl.plant
    h = np.array(plant.x0, dtype=float)  # the documented steady state (0.2, 0.15, 0.143) m
    ctrl.reset()
    steps, switch = 300, 100
    ys, rs, us = [], [], []
    for n in range(steps):
        r = [0.2, 0.15] if n < switch else [0.25, 0.18]  # both levels step at t = 100 s
        y = h[:2].copy()  # the reading: h1, h2 (the controller never sees h3)
        u = ctrl.step(y, r)  # 1-D in, 1-D out, physical units (m³/s)
        assert u.shape == (2,) and bool(torch.isfinite(u).all())
        sol = solve_ivp(tanks_rhs, (0.0, plant.T_s), h, args=(u.numpy(),), rtol=1e-10, atol=1e-12)
        h = sol.y[:, -1]
        ys.append(y)
        rs.append(r)
        us.append(u.numpy())
    ys, rs, us = np.array(ys), np.array(rs), np.array(us)
    assert (us >= np.array(plant.u_min) - 1e-15).all() and (us <= np.array(plant.u_max) + 1e-15).all()
    err = np.abs(ys - rs)
    assert err[switch].max() > 0.02, "the staircase should start 5 cm and 3 cm away"
    # measured: |y − r| < (2e-6, 5e-6) m over the last 50 s (the model is the exact plant up to the
    # smoothed flows and one RK4 step); tolerance 1e-4 m, 0.2 % of the 5 cm step
    assert err[-50:].max() < 1e-4, f"expected |y − r| < 1e-4 m at the end, got {err[-50:].max(0)}"
    assert err[switch - 20 : switch].max() < 1e-4, "and on the first level before the switch"
    info = ctrl.info
    assert (
        isinstance(info, rk.StepInfo)
        and info.x_hat.shape == (1, 3)
        and info.theta.shape == (1, ctrl.network.Z)
    )


def test_a_reference_may_be_a_set_point_per_environment_a_window_or_a_callable():
    ctrl = rk.RKNNController("van_de_vusse", batch=2)
    y = torch.tensor([[0.95, 407.25], [0.95, 407.25]], dtype=torch.float64)
    for r in (
        [1.0, 407.25],
        torch.tensor([[1.0, 407.25], [0.9, 407.25]]),
        lambda t: torch.stack([0.95 + 0 * t, 407.25 + 0 * t], 1),
    ):
        ctrl.reset()
        u = ctrl.step(y, r)
        assert u.shape == (2, 2) and bool(torch.isfinite(u).all())
    ctrl.reset()
    window = torch.tensor([[[0.95, 407.25], [1.0, 407.25]]], dtype=torch.float64)  # (1, H = 2, Q)
    ctrl.step(y, window)  # a window shorter than K + 1 holds its last value
    with pytest.raises(ValueError, match=r"reference: expected \(Q,\), \(B, Q\) or \(B, H, Q\)"):
        ctrl.step(y, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"y: expected shape \(2, 2\)"):
        ctrl.step(torch.zeros(3, 2, dtype=torch.float64), [1.0, 407.25])


def test_preview_reads_the_future_reference_of_a_window():
    """With ``preview`` the prediction is scored against r[n+1..n+K]: a window whose future steps
    differs from the held set-point changes u[n]; without preview it does not. Preview is the default."""
    cfg = rk.RKNNConfig()
    assert cfg.controller.preview
    y = torch.tensor([0.2, 0.15], dtype=torch.float64)
    now = torch.tensor([0.2, 0.15], dtype=torch.float64)
    later = torch.tensor([0.25, 0.15], dtype=torch.float64)
    window = torch.stack([now] + [later] * 5).unsqueeze(0)  # (1, K + 1, Q)
    held, ahead = rk.RKNNController("three_tank", cfg), rk.RKNNController("three_tank", cfg)
    u_held, u_ahead = held.step(y, now), ahead.step(y, window)
    assert float(u_ahead[0] - u_held[0]) > 1e-6, "a coming rise of r1 should open pump 1 earlier"
    off = rk.RKNNConfig(controller=rk.ControllerConfig(preview=False))
    blind = rk.RKNNController("three_tank", off)
    assert torch.equal(blind.step(y, window), rk.RKNNController("three_tank", off).step(y, now))


def test_state_dict_continues_a_controller_exactly():
    sc = rk.paper("vdv_uncertain")
    a = sc.controller(batch=2)
    sim = sc.simulate(a)
    sim.run(20)
    b = sc.controller(batch=2)
    b.load_state_dict(a.state_dict())
    y = torch.tensor([[0.95, 407.3], [0.96, 407.2]], dtype=torch.float64)
    for _ in range(5):
        torch.testing.assert_close(a.step(y, [0.95, 407.25]), b.step(y, [0.95, 407.25]), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"controller\.u_prev expected shape \(3, 2\), got \(2, 2\)"):
        rk.RKNNController("van_de_vusse", batch=3, estimate=("C_A0",)).load_state_dict(a.state_dict())


def test_weights_saved_by_one_controller_warm_start_another(tmp_path):
    sc = rk.paper("tts_nominal_staircase")
    a = sc.controller()
    sc.simulate(a).run(30)
    path = a.save_weights(tmp_path / "w.pt")
    b = rk.RKNNController("three_tank")
    b.load_weights(path)
    assert torch.equal(b.theta, a.theta) and torch.equal(b.theta0, a.theta)
    with pytest.raises(ValueError, match="plant 'three_tank' ≠ 'van_de_vusse'"):
        rk.RKNNController("van_de_vusse").load_weights(path)


def test_a_bad_setting_through_the_api_names_its_key():
    with pytest.raises(
        rk.ConfigError,
        match=r"^controller\.horizon: must be ≥ 2 \(K: a one-step horizon cannot steer\), got 0$",
    ):
        rk.RKNNController("three_tank", rk.RKNNConfig(controller=rk.ControllerConfig(horizon=0)))
    with pytest.raises(rk.ConfigError, match=r"^controller\.lm\.mu0: "):
        rk.RKNNController(
            "three_tank", rk.RKNNConfig(controller=rk.ControllerConfig(lm=rk.LMConfig(mu0=1e9)))
        )
    with pytest.raises(rk.ConfigError, match=r"^controller\.lam: must be a number or a list of 2 values"):
        rk.RKNNController("three_tank", rk.RKNNConfig(controller=rk.ControllerConfig(lam=[0.1, 0.1, 0.1])))
    # one λ for every input
    a = rk.RKNNController("three_tank", rk.RKNNConfig(controller=rk.ControllerConfig(lam=0.1)))
    assert torch.allclose(a.sqrt_lam, torch.full((2,), 0.1, dtype=torch.float64).sqrt())


def test_every_public_name_imports_and_the_core_does_not_import_hydra():
    for name in rk.__all__:
        assert hasattr(rk, name), f"rknn_torch.{name} is in __all__ but missing"
    assert rk.__version__ and rk.__version__ != "0+unknown"
    code = "import sys, rknn_torch; print(sorted(m for m in ('hydra', 'omegaconf') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"importing rknn_torch imported {out.strip()}"


def test_the_paper_presets_run_through_the_api():
    sc = rk.paper("tts_uncertain")
    ctrl = sc.controller(batch=2)
    assert ctrl.estimated == ("az13",) and tuple(ctrl.observer.r_std.tolist()) == pytest.approx((1e-4, 1e-4))
    traj = sc.simulate(ctrl).run(30)
    m = sc.metrics(traj)
    assert set(m["params"]) == {"az13"} and m["batch"] == 2 and m["nonfinite_steps"]["worst"] == 0


# ---- edges of the step interface -----------------------------------------------------------
def test_a_one_environment_reading_is_refused_by_a_batched_controller():
    # broadcasting one reading to B environments and returning the first's input would drop
    # the others without a word
    ctrl = rk.RKNNController("three_tank", batch=2)
    with pytest.raises(ValueError, match=r"y: a 1-D reading .*batch=2.*\(2, 2\)"):
        ctrl.step(torch.tensor([0.2, 0.15]), [0.22, 0.15])
    assert ctrl.step(torch.tensor([[0.2, 0.15]] * 2), [0.22, 0.15]).shape == (2, 2)


def test_one_parameter_name_as_a_string_is_that_parameter_not_its_letters():
    one = rk.RKNNController("three_tank", estimate="az13")
    assert one.estimated == ("az13",) == rk.RKNNController("three_tank", estimate=["az13"]).estimated
    assert rk.Case(name="uncertain", estimate="az13").estimate == ("az13",)


def test_the_guard_holds_an_out_of_bounds_readback_inside_the_input_bounds():
    # non-finite weights: the guard holds u*[n−1], here an actuator readback outside the box
    theta0 = torch.full_like(rk.RKNNController("three_tank").theta0, float("nan"))
    ctrl = rk.RKNNController("three_tank", theta0=theta0)
    y = torch.tensor([0.2, 0.15], dtype=torch.float64)
    readback = torch.tensor([3e-4, -1e-4], dtype=torch.float64)  # the bounds are [0, 1e-4]
    u = ctrl.step(y, [0.22, 0.15], u_applied=readback)
    assert int(ctrl.counters()["nonfinite_steps"][0]) == 1, "the guard fired"
    lo, hi = ctrl.plant.u_bounds(u)
    assert torch.equal(u, torch.minimum(torch.maximum(readback, lo), hi)), u


@dataclass(frozen=True)
class _DecayParams:
    a: float = -0.5  # 1/s
    b: float = 1.0  # 1/s


class _Decay(rk.Plant):
    """dx/dt = a·x + b·u with y = x, and no state bounds given (not registered)."""

    name = "decay_no_state_bounds"
    states = (rk.Signal("x", "m"),)
    inputs = (rk.Signal("u", "m/s"),)
    outputs = (rk.Signal("y", "m"),)
    params = (rk.Signal("a", "1/s"), rk.Signal("b", "1/s"))
    nominal = _DecayParams()
    estimable = ()
    param_bounds = {}
    u_min, u_max = (0.0,), (2.0,)
    T_s, time_unit = 0.5, "s"
    y_offset, y_scale = (1.0,), (0.2,)
    x0, u0 = (1.0,), (0.5,)
    output_states = (0,)

    def f(self, x, u, p):
        return p[:, 0:1] * x + p[:, 1:2] * u

    def g(self, x, u):
        return x[:, 0:1].clone()


def test_a_plant_without_state_bounds_has_every_state_unbounded_and_runs():
    assert _Decay.x_min == (None,) == _Decay.x_max
    plant = _Decay()
    x = torch.tensor([[-3.0], [7.0]], dtype=torch.float64)
    assert torch.equal(plant.clip_x(x), x)
    ctrl = rk.RKNNController(plant)
    tr = rk.Simulation(ctrl, rk.Case(), rk.Constant((1.1,))).run(30)
    assert torch.isfinite(tr.y).all() and abs(float(tr.y[0, -1, 0]) - 1.1) < 0.05, tr.y[0, -5:, 0]

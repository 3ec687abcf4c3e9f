"""Baseline controllers through the controller protocol and the harness: RK-model NMPC, PID, do-mpc.

Each tolerance is stated beside the error measured when it was set (2-core machine, float64).
Runs are short: the RK NMPC costs ~10 ms per step (three Gauss–Newton iterations, each a
K-step residual with its analytic J_m), the PID ~2 ms (the EKF), do-mpc ~70–90 ms (IPOPT).
The do-mpc tests need the optional extra (``pip install do-mpc casadi``) and are skipped without it.
"""

from __future__ import annotations

import json

import pytest
import torch

from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import build_simulation
from rknn_torch.baselines import (
    NMPCConfig,
    NMPCController,
    PIDConfig,
    PIDController,
    available_controllers,
    baseline_metrics,
)
from rknn_torch.control import Controller, RKNNController, StepInfo
from rknn_torch.control.objective import PredictionProblem, correction
from rknn_torch.scenarios import Case, Constant, Staircase
from rknn_torch.sim import Simulation, compute_metrics

DT = torch.float64
#: (plant, reference, initial steady state's outputs) of the constant-reference tracking tests
TRACKING = {
    "three_tank": ((0.25, 0.2), (0.2, 0.15)),
    "van_de_vusse": ((1.0, 407.25), (0.95, 407.25)),
}


def assert_sane(tr, plant, allow_nan=("F", "mu")) -> None:
    """Every recorded value finite (``F``/``mu`` may be NaN for a baseline), u* inside its bounds."""
    for name in ("y", "y_meas", "u", "u_nn", "du", "x", "x_hat", "F", "mu"):
        v = getattr(tr, name)
        ok = torch.isfinite(v) | (
            torch.isnan(v) if name in allow_nan else torch.zeros_like(v, dtype=torch.bool)
        )
        assert bool(ok.all()), f"expected trajectory.{name} to be finite"
    lo = torch.tensor(plant.u_min, dtype=DT)
    hi = torch.tensor(plant.u_max, dtype=DT)
    assert bool((tr.u >= lo).all() and (tr.u <= hi).all()), (
        f"expected u* within [{plant.u_min}, {plant.u_max}], got [{tr.u.amin((0, 1)).tolist()}, "
        f"{tr.u.amax((0, 1)).tolist()}]"
    )
    assert int(tr.counters["nonfinite_steps"].sum()) == 0, "expected no step with a non-finite control"


def tail_error(tr, n_tail: int) -> list[float]:
    return (tr.y[0, -n_tail:] - tr.r[0, -n_tail:]).abs().amax(0).tolist()


# ---- RK-model NMPC -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("plant", "steps", "tol"),
    [
        # measured: |y − r| < 1.2e-4 m from step 30 on, then an exponential approach (the √λ Δu
        # rows; the RK-NN loop's is the same to 5 %): max over the last 10 of 100 steps
        # (3.0e-6, 6.6e-6) m; tolerance 2e-5 m, 0.04 % of the 5 cm step
        ("three_tank", 100, (2e-5, 2e-5)),
        # measured: (9e-8 mol/l, 1.1e-6 K) over the last 10 of 60 steps (settled by step 20);
        # tolerance 1e-5 mol/l (0.02 % of the 0.05 step) and 1e-4 K
        ("van_de_vusse", 60, (1e-5, 1e-4)),
    ],
)
def test_rk_nmpc_tracks_a_constant_reference(plant, steps, tol):
    r, y0 = TRACKING[plant]
    loop = Simulation(NMPCController(plant, settings=NMPCConfig(iterations=3)), Case(), Constant(r))
    tr = loop.run(steps)
    assert_sane(tr, loop.plant)
    start = (tr.y[0, 0] - torch.tensor(r, dtype=DT)).abs()
    assert float(start.max()) > 0.04, f"the run should start away from the reference, got |y − r| = {start}"
    err = tail_error(tr, 10)
    assert all(e < t for e, t in zip(err, tol, strict=True)), (
        f"expected |y − r| < {tol} over the last 10 steps, got {err}"
    )
    assert bool(torch.isfinite(tr.F).all()), "the NMPC records its objective at the final u"
    assert tr.theta.shape[-1] == 0, "a baseline has no network weights"


def test_rk_nmpc_one_iteration_is_the_correction_of_eqs_10_to_13_from_the_applied_control():
    # with one iteration, u*[n] = clip(u*[n−1] + δu(u*[n−1])) with δu of eq. (13) on the RK-NN's own
    # objective (same K, λ, κ), the Δu rows against the applied u*[n−1]
    ctrl = NMPCController("three_tank", settings=NMPCConfig(iterations=1))
    loop = Simulation(ctrl, Case(), Constant((0.22, 0.17)))
    loop.run(3)
    u_prev = ctrl.u_prev.clone()
    r_grid = loop.reference_grid(loop.n + 1)
    cc = ctrl.config.controller
    rec = loop.step(r_grid, {})
    x_hat = rec["x_hat"]
    r_s = loop.plant.scale_y(r_grid[:, loop.n - 1 : loop.n]).expand(-1, cc.horizon, -1)
    problem = PredictionProblem(ctrl.model, x_hat, ctrl.p_hat, r_s, u_prev, ctrl.sqrt_lam, ctrl.sqrt_bound)
    e, jm = problem.residual_and_jacobian(u_prev)
    expected = torch.clamp(u_prev + correction(e, jm, cc.correction_reg), 0.0, 1.0)
    got = loop.plant.scale_u(rec["u"])
    assert torch.allclose(got, expected, atol=1e-12, rtol=0), f"expected u* = {expected}, got {got}"
    span = torch.tensor(loop.plant.u_max, dtype=DT) - torch.tensor(loop.plant.u_min, dtype=DT)
    assert torch.allclose(rec["du"], (expected - u_prev) * span, atol=1e-15), (
        "du = the step's total correction"
    )


def test_rk_nmpc_more_iterations_lower_the_objective_of_the_step():
    # same state, same data: the objective at the final u after 3 iterations ≤ after 1 (monotone on)
    F = {}
    for it in (1, 3):
        ctrl = NMPCController("van_de_vusse", settings=NMPCConfig(iterations=it, monotone=True))
        loop = Simulation(ctrl, Case(), Constant((1.0, 407.25)))
        F[it] = float(loop.run(1).F[0, 0])
    assert F[3] <= F[1] + 1e-12, f"expected F(3 iterations) ≤ F(1 iteration), got {F}"


# ---- PID -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("plant", "steps", "tol"),
    [
        # measured with the rule's gains (SIMC, τ_c = θ): overshoot (0.02, 0.03) mm on the 5 cm
        # steps, |y − r| < 1e-4 m from step 39 on; over the last 50 of 250 steps max (2.0e-8,
        # 2.2e-8) m; tolerance 5e-5 m (0.1 % of the step)
        ("three_tank", 250, (5e-5, 5e-5)),
        # measured: overshoot 6.0 mmol/l (C_B) and 0.31 K (T, the coupling); |y − r| < 1e-4 from
        # step 28 (C_B) / 44 (T) on; over the last 50 of 150 steps ≤ 1e-9; tolerance 1e-6 mol/l, 1e-5 K
        ("van_de_vusse", 150, (1e-6, 1e-5)),
    ],
)
def test_pid_tracks_a_constant_reference(plant, steps, tol):
    r, _ = TRACKING[plant]
    loop = Simulation(PIDController(plant), Case(), Constant(r))
    tr = loop.run(steps)
    assert_sane(tr, loop.plant)
    err = tail_error(tr, 50)
    assert all(e < t for e, t in zip(err, tol, strict=True)), (
        f"expected |y − r| < {tol} over the last 50 steps, got {err}"
    )


def test_pid_anti_windup_no_overshoot_once_the_reference_becomes_reachable():
    # r1 = 0.6 m for 100 s: unreachable (u1 pinned at its 1e-4 m³/s maximum the whole stretch, h1
    # creeps up to 0.363 m), then r1 = 0.35 m, reachable; r2 = 0.15 m throughout.
    ref = Staircase(times=(0.0, 100.0), levels=((0.6, 0.35), (0.15,)))
    runs = {}
    for aw in (True, False):
        loop = Simulation(PIDController("three_tank", PIDConfig(anti_windup=aw)), Case(), ref)
        runs[aw] = loop.run(300)
    tr = runs[True]
    assert_sane(tr, loop.plant)
    y1, u1 = tr.y[0, :, 0], tr.u[0, :, 0]
    saturated = float((u1[:100] >= 1e-4 * (1 - 1e-9)).double().mean())
    assert saturated > 0.9, f"the first stretch should saturate u1, got {100 * saturated:.0f} % of the steps"
    at_switch = float(y1[100])
    # measured: y1 never rises above its value at the switch (the integrator holds no charge) and
    # comes down onto r1 without undershoot (2.9e-8 m below it); |y1 − r1| ≤ 1.9e-8 m over the last
    # 50 steps. Bounds: rise 1 mm, undershoot 2 cm, 1e-4 m.
    rise = float(y1[100:].max()) - at_switch
    undershoot = 0.35 - float(y1[100:].min())
    assert rise < 1e-3, f"anti-windup: y1 should turn at once after the switch, it rose {rise:.4f} m"
    assert undershoot < 2e-2, f"anti-windup: y1 should not overshoot 0.35 m by > 2 cm, got {undershoot:.4f} m"
    tail = float((y1[-50:] - 0.35).abs().max())
    assert tail < 1e-4, f"y1 should settle at the reachable reference, |y1 − r1| = {tail:.2e} m"
    # the textbook windup (base of the increments = the unclipped output) is what this test catches:
    # measured, y1 keeps rising 7.7 cm after the switch and is still 9.0 cm off at the end.
    wound = runs[False].y[0, 100:, 0]
    assert float(wound.max()) - at_switch > 2e-2, (
        "without anti-windup y1 should keep rising (test sensitivity)"
    )


class Hold:
    """A controller written against the protocol alone (no base class): it holds u[n−1]; environment 1
    answers NaN at step 3."""

    needs_state = False
    estimated = ()

    def __init__(self, plant, batch: int) -> None:
        from rknn_torch.plants import make_plant

        self.plant, self.batch, self.info = make_plant(plant), batch, None

    def reset(self, x0=None, u0=None) -> None:
        self.u, self.n = u0.clone(), 0

    def step(self, y, r, *, u_applied=None, state=None):
        u = self.u.clone()
        if self.n == 3:
            u[1] = float("nan")
        self.n += 1
        self.info = StepInfo(u=u, u_nn=u, du=torch.zeros_like(u))
        return u

    def counters(self):
        return {}

    def state_dict(self):
        return {"u": self.u.clone(), "n": self.n}

    def load_state_dict(self, state):
        self.u, self.n = state["u"].clone(), state["n"]


def test_every_controller_implements_the_protocol_and_none_subclasses_the_harness():
    ctrls = [RKNNController("three_tank"), NMPCController("three_tank"), PIDController("three_tank")]
    for c in ctrls:
        assert isinstance(c, Controller), f"{type(c).__name__} should implement the Controller protocol"
        assert not isinstance(c, Simulation)
    assert isinstance(Hold("three_tank", 1), Controller), "a plain class with the protocol's methods is one"


def test_the_harness_guards_any_controller_against_a_non_finite_input():
    """A controller the package does not know goes through the same harness: its NaN input is
    replaced by the last applied one, counted, and F/μ without an objective are recorded as NaN."""
    loop = Simulation(Hold("three_tank", 2), Case(), Constant((0.2, 0.15)))
    tr = loop.run(6)
    assert torch.isfinite(tr.u).all(), "the guard replaced the NaN control"
    torch.testing.assert_close(tr.u[1, 3], tr.u[1, 2], rtol=0, atol=0)  # held u*[n−1]
    assert loop.counters()["nonfinite_steps"].tolist() == [0, 1]
    assert torch.isnan(tr.F).all() and torch.isnan(tr.mu).all(), "no objective, no damping: NaN"
    assert tr.theta.shape == (2, 6, 0) and torch.isnan(tr.x_hat).all(), "no weights, no estimate"


def test_pid_rejects_bad_settings():
    with pytest.raises(ValueError, match="pid.source"):
        PIDController("three_tank", PIDConfig(source="raw"))
    with pytest.raises(ValueError, match=r"pid.kp: expected 2 values"):
        PIDController("three_tank", PIDConfig(kp=(1.0,)))


# ---- harness: factory, metrics, compare.py --------------------------------------------------------
def test_every_controller_builds_from_a_composed_config_and_reports_comparable_metrics():
    cfg = compose_config(["experiment=tts_noise_staircase", "logger=none", "steps=4"])
    for name in [c for c in available_controllers() if c != "dompc"]:
        loop, plant, ref = build_simulation(cfg, name)
        tr = loop.run(4)
        m = compute_metrics(tr, plant, ref.stretches(tr.t))
        if name != "rknn":
            baseline_metrics(m)
            assert all(
                "du_share_late" not in v and "du_share_early_unsaturated" not in v
                for v in m["inputs"].values()
            ), "no δu share for a baseline"
        assert set(m["outputs"]) == {"y1", "y2"} and set(m["loop_ms"]) >= {"total", "ekf", "prediction"}
        assert m["bound_violations"]["worst"] == 0
    with pytest.raises(ValueError, match="unknown controller"):
        build_simulation(cfg, "lqr")


def test_compare_script_writes_the_table_and_a_figure_per_scenario(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "compare.py"
    spec = importlib.util.spec_from_file_location("compare_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(
        [
            "--experiments",
            "vdv_nominal_staircase",
            "--steps",
            "5",
            "--controllers",
            "rknn",
            "nmpc_rk",
            "pid",
            "--out",
            str(tmp_path),
        ]
    )
    md = (tmp_path / "comparison.md").read_text()
    for ctrl in ("rknn", "nmpc_rk", "pid"):
        for y in ("C_B", "T"):
            assert f"| vdv_nominal_staircase | {ctrl} | {y} |" in md, f"missing row {ctrl}/{y} in\n{md}"
    assert (tmp_path / "vdv_nominal_staircase.png").stat().st_size > 10_000
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert data["vdv_nominal_staircase"]["pid"]["steps"] == 5


# ---- do-mpc (optional extra) ------------------------------------------------------------------------
def _dompc():
    pytest.importorskip("casadi")
    pytest.importorskip("do_mpc")
    import rknn_torch.baselines.dompc as dompc

    return dompc


@pytest.mark.parametrize("plant_name", ["three_tank", "van_de_vusse"])
def test_dompc_casadi_rhs_equals_the_plant_equations(plant_name):
    dompc = _dompc()
    import casadi as ca

    from rknn_torch.plants import make_plant

    plant = make_plant(plant_name, **({"flow_eps": 1e-4} if plant_name == "three_tank" else {}))
    g = torch.Generator().manual_seed(0)
    x0, u0 = plant.steady_state(16, DT)
    x = x0 * (1 + 0.3 * (torch.rand(16, plant.n_x, generator=g, dtype=DT) - 0.5))
    u = plant.unscale_u(torch.rand(16, plant.n_u, generator=g, dtype=DT))
    p = plant.nominal_params(16, DT)
    ours = plant.f(x, u, p)
    xs, us, ps = ca.SX.sym("x", plant.n_x), ca.SX.sym("u", plant.n_u), ca.SX.sym("p", plant.n_p)
    fn = ca.Function("f", [xs, us, ps], [dompc.casadi_rhs(plant, xs, us, ps, flow_eps=1e-4)])
    theirs = torch.tensor(
        [fn(x[i].numpy(), u[i].numpy(), p[i].numpy()).full().ravel().tolist() for i in range(16)], dtype=DT
    )
    # measured: relative difference ≤ 1e-15 (the same expressions)
    assert torch.allclose(theirs, ours, rtol=1e-12, atol=1e-12 * float(ours.abs().max())), (
        (ours - theirs).abs().max()
    )


@pytest.mark.parametrize(
    ("plant_name", "atol"),
    [
        # measured: max |Δx| over 30 steps = (4e-10, 2.4e-9, 2.9e-9) m — our RK4 (100 substeps)
        # against do-mpc's CVODES (1e-10) — for state moves of (4.1, 2.6, 1.0) mm
        ("three_tank", (1e-8, 1e-8, 1e-8)),
        # measured: (1.1e-8, 7.2e-9) mol/l and 2e-7 K for moves of (1.3, 0.6) mol/l and 4.9 K
        ("van_de_vusse", (1e-6, 1e-6, 1e-5)),
    ],
)
def test_dompc_model_and_ours_give_the_same_open_loop_trajectory(plant_name, atol):
    dompc = _dompc()
    from rknn_torch.plants import make_plant
    from rknn_torch.sim.simulator import PlantSimulator

    plant = make_plant(plant_name)
    truth = make_plant(plant_name, **({"flow_eps": 0.0} if plant_name == "three_tank" else {}))
    x0, u0 = plant.steady_state(1, DT)
    g = torch.Generator().manual_seed(0)
    u_s = torch.clamp(plant.scale_u(u0) + 0.1 * torch.randn(30, plant.n_u, generator=g, dtype=DT), 0.0, 1.0)
    us = plant.unscale_u(u_s)
    sim = PlantSimulator(truth, plant.nominal_params(1, DT), substeps=100)
    x, xs = x0.clone(), [x0[0]]
    for n in range(30):
        x = sim.step(x, us[n : n + 1], n * plant.T_s)
        xs.append(x[0])
    ours = torch.stack(xs)
    theirs = torch.tensor(dompc.simulate(plant, x0[0].numpy(), us.numpy(), flow_eps=0.0), dtype=DT)
    diff = (ours - theirs).abs().amax(0)
    moved = (ours - ours[0]).abs().amax(0)
    assert bool((moved > 100 * torch.tensor(atol, dtype=DT)).all()), (
        f"the inputs should move the states, got {moved}"
    )
    assert bool((diff < torch.tensor(atol, dtype=DT)).all()), f"expected |Δx| < {atol}, got {diff.tolist()}"


@pytest.mark.parametrize(
    ("plant", "steps", "tol"),
    [
        # measured: (2e-8, 3e-8) m after 50 steps (|y − r| < 1e-4 m from step ~20); tolerance 1e-6 m
        ("three_tank", 50, (1e-6, 1e-6)),
        # measured: (3e-10 mol/l, 2e-10 K) from step 20 on; tolerance 1e-6 mol/l, 1e-5 K
        ("van_de_vusse", 30, (1e-6, 1e-5)),
    ],
)
def test_dompc_perfect_model_nmpc_tracks_a_constant_reference(plant, steps, tol):
    dompc = _dompc()
    r, _ = TRACKING[plant]
    loop = Simulation(dompc.DoMPCController(plant), Case(), Constant(r))
    tr = loop.run(steps)
    assert_sane(tr, loop.plant)
    err = tail_error(tr, 5)
    assert all(e < t for e, t in zip(err, tol, strict=True)), (
        f"expected |y − r| < {tol} at the end, got {err}"
    )
    assert int(loop.counters()["solver_failures"].sum()) == 0

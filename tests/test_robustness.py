"""Off the paper's scenarios: offset-free tracking under an unmodelled drift, recovery from a
non-finite prediction, the bound-aware correction, and settings refused with a reason."""

from __future__ import annotations

import pytest
import torch

import rknn_torch as rk
import rknn_torch.control.objective as objective_mod
from rknn_torch.config import ControllerConfig, EKFConfig, LMConfig, RKNNConfig

DRIFT = {
    # three tanks: the outflow coefficient az32 (not estimated) falls by 10 % over 200 s
    "three_tank": ("az32", 0.55, (0.25, 0.2), 800),
    # Van de Vusse: the collision factor k10 (not estimated) rises by 10 % over 2 h
    "van_de_vusse": ("k10", 1.287e12, (0.95, 407.25), 600),
    # CSTR: the pre-exponential factor k0_ab of A → B (not estimated) rises by 10 % over 1 h
    "cstr": ("k0_ab", 1.287e12, (0.8, 138.0), 600),
}


@pytest.mark.slow  # 10–25 s per plant (CI runs it)
@pytest.mark.parametrize("plant", sorted(DRIFT))
def test_the_output_disturbance_model_makes_an_unmodelled_drift_offset_free(plant):
    name, nominal, r, steps = DRIFT[plant]
    T_s = rk.make_plant(plant).T_s
    law = rk.ParameterLaw(
        nominal,
        0.1 * nominal * (-1 if plant == "three_tank" else 1),
        kind="ramp",
        start=20 * T_s,
        duration=200 * T_s,
    )
    case = rk.Case(name="drift", param_laws={name: law})
    err = {}
    for dist in ("none", "output"):
        ctrl = rk.RKNNController(plant, RKNNConfig(ekf=EKFConfig(disturbance=dist)))
        tr = rk.Simulation(ctrl, case, rk.Constant(r)).run(steps)
        err[dist] = float(((tr.y - tr.r).abs() / tr.r.abs())[0, -50:].mean(0).max())
        assert tr.counters["nonfinite_steps"].sum() == 0
    # measured (worst output, last 50 steps, ekf.disturbance_std = 1e-3): three tanks 0.15 % → 0.00003 %;
    # Van de Vusse 4.36 % (and 473 readings gated by the EKF) → 0.061 % (none gated); CSTR 2.31 %
    # (474 gated) → 0.021 %; the aim: ≤ 0.1 %
    assert err["output"] <= 1e-3, f"{plant}: offset {100 * err['output']:.3f} % with the disturbance model"
    assert err["none"] > 2 * err["output"], f"{plant}: the drift should leave an offset without it: {err}"


def test_a_prediction_that_turns_non_finite_is_recovered_from_and_counted(monkeypatch):
    """The K-step prediction of environment 1 is NaN for 10 steps: the LM cannot run, and without
    recovery the input would be held there for good. After lm.nonfinite_patience (3) non-finite
    objectives the environment goes back to its last input with a finite prediction and its network
    restarts; it then tracks again."""
    original = objective_mod.PredictionProblem.predict
    state = {"n": 0}

    def poisoned(self, u_s):
        y = original(self, u_s)
        if 40 <= state["n"] < 50:
            y = y.clone()
            y[1] = float("nan")
        return y

    monkeypatch.setattr(objective_mod.PredictionProblem, "predict", poisoned)
    monkeypatch.setattr(
        objective_mod.PredictionProblem, "residual_and_jacobian", lambda self, u: _rj(self, u, state)
    )
    ctrl = rk.RKNNController("three_tank", batch=2)
    sim = rk.Simulation(ctrl, rk.Case(), rk.Constant((0.25, 0.2)))
    for n in range(120):
        state["n"] = n
        sim.run(1)
    c = ctrl.counters()
    assert int(c["recoveries"][1]) >= 1 and int(c["recoveries"][0]) == 0, c["recoveries"]
    assert int(c["nonfinite_steps"][1]) >= 3
    y = sim.measure()[0]
    assert float((y[1] - torch.tensor([0.25, 0.2], dtype=torch.float64)).abs().max()) < 1e-3, "tracking again"


def _rj(problem, u, state):
    e = problem.residual(u)
    from rknn_torch.jacobians import batched_jacobian

    jm, _ = batched_jacobian(problem.residual, u)
    return e, jm


def test_the_projected_correction_keeps_u_star_in_the_box_without_clipping_it():
    """With correction_bounds=project, u⁻ + δu lies in the input box by construction (the clip of
    u* = clip(u⁺ + δu) then only trims the LM's own move)."""
    from rknn_torch.control.objective import bounded_correction

    g = torch.Generator().manual_seed(1)
    jm = torch.randn(64, 12, 2, generator=g, dtype=torch.float64)
    e = 5 * torch.randn(64, 12, generator=g, dtype=torch.float64)
    u = torch.rand(64, 2, generator=g, dtype=torch.float64)
    d = bounded_correction(e, jm, u)
    v = u + d
    assert bool(((v >= -1e-12) & (v <= 1 + 1e-12)).all())
    free = -torch.linalg.solve(jm.transpose(1, 2) @ jm, (jm.transpose(1, 2) @ e.unsqueeze(-1))).squeeze(-1)
    inside = ((u + free >= 0) & (u + free <= 1)).all(-1)
    assert bool(inside.any()) and bool((~inside).any()), "the sample has steps inside and outside the box"
    torch.testing.assert_close(
        d[inside], free[inside], rtol=1e-7, atol=1e-9
    )  # the unconstrained step where feasible


def test_a_one_step_horizon_is_refused_with_its_reason():
    with pytest.raises(
        rk.ConfigError, match=r"controller\.horizon: must be ≥ 2 \(K: a one-step horizon cannot steer\)"
    ):
        rk.RKNNController("van_de_vusse", RKNNConfig(controller=ControllerConfig(horizon=1)))


def test_no_metric_is_nan_for_a_sinusoid_or_a_baseline():
    sc = rk.paper("tts_nominal_sinusoid")
    traj = sc.simulate(rk.PIDController("three_tank")).run(20)
    m = sc.metrics(traj)
    from rknn_torch.sim.metrics import flatten_metrics

    flat = flatten_metrics(m)
    assert all(v == v for v in flat.values()), [k for k, v in flat.items() if v != v]
    assert "steady_state_rel_error" not in m["outputs"]["y1"], "a sinusoid has no steady state"
    traj.u_nn.zero_()
    traj.du.zero_()
    m = sc.metrics(traj)
    assert m["inputs"]["u1"]["du_share_late"]["mean"] == 0.0, "nothing to share: 0, not NaN"
    from rknn_torch.app.runner import summary

    assert "steady-state rel. error –" in summary({**m, "wall_s": 0.0}, sc.name), "the summary prints –"


def test_recovery_can_be_switched_off():
    cfg = RKNNConfig(controller=ControllerConfig(lm=LMConfig(nonfinite_patience=0)))
    ctrl = rk.RKNNController("three_tank", cfg)
    rk.Simulation(ctrl, rk.Case(), rk.Constant((0.2, 0.15))).run(3)
    assert int(ctrl.counters()["recoveries"].sum()) == 0


@pytest.mark.parametrize("R", [1, 2, 3])
def test_the_projected_correction_is_the_bounded_least_squares_step_face_by_face_as_batched(R, monkeypatch):
    """bounded_correction against scipy's bounded least squares (``lsq_linear`` on [J_m; √η I],
    [−ê; 0] with lo ≤ δ ≤ hi), and its two ways of comparing the faces — all 3^R in one batched
    solve (small B) and one after the other (large B, less memory) — bit for bit the same."""
    from scipy.optimize import lsq_linear

    import rknn_torch.ops as ops
    from rknn_torch.control import objective as ob

    g = torch.Generator().manual_seed(R)
    B = 48
    jm = torch.randn(B, 10, R, generator=g, dtype=torch.float64)
    jm[3] = 0.0  # no effect inside the horizon: only η keeps the step defined
    scale = torch.logspace(-2, 1, B, dtype=torch.float64).unsqueeze(-1)  # small steps to large ones
    e = scale * torch.randn(B, 10, generator=g, dtype=torch.float64)
    u = 1.4 * torch.rand(B, R, generator=g, dtype=torch.float64) - 0.2  # some start outside the box
    u[5] = torch.tensor([0.0, 1.0, 0.0][:R], dtype=torch.float64)  # on the bounds
    monkeypatch.setattr(ops, "ONE_BY_ONE_BATCH", 10**9)
    batched = ob.bounded_correction(e, jm, u)
    monkeypatch.setattr(ops, "ONE_BY_ONE_BATCH", 1)
    one_by_one = ob.bounded_correction(e, jm, u)
    assert torch.equal(batched, one_by_one)
    m = jm.transpose(1, 2) @ jm
    eta = 1e-8 * (1.0 + torch.diagonal(m, dim1=1, dim2=2).sum(-1) / R)
    at_bound = 0
    for b in range(B):
        a = torch.cat([jm[b], eta[b].sqrt() * torch.eye(R, dtype=torch.float64)]).numpy()
        rhs = torch.cat([-e[b], torch.zeros(R, dtype=torch.float64)]).numpy()
        lo, hi = (-u[b]).numpy(), (1.0 - u[b]).numpy()
        ref = lsq_linear(a, rhs, bounds=(lo, hi), method="bvls", tol=1e-14).x
        at_bound += int(((ref <= lo + 1e-12) | (ref >= hi - 1e-12)).any())
        torch.testing.assert_close(one_by_one[b], torch.from_numpy(ref), rtol=1e-7, atol=1e-8)
    assert 0 < at_bound < B, "the sample has steps at a bound and steps inside"

"""Leaving a parked set-point (rknn_torch/control/retarget.py).

References: the steady-state target is checked against scipy's fsolve on the plant's right-hand
side (not the package's Newton); the parking rule on hand-made error sequences whose answer is
known; the jump on a Van de Vusse set-point of the stress study where the default objective
parks on the high-dilution branch, against the set-point itself.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import fsolve

from rknn_torch.app.runner import summary
from rknn_torch.config import RetargetConfig, RKNNConfig
from rknn_torch.control import RKNNController
from rknn_torch.control.retarget import Retarget, SteadyTarget
from rknn_torch.plants import make_plant
from rknn_torch.plants.steady import solve_steady_state
from rknn_torch.scenarios.cases import Case
from rknn_torch.sim import Simulation, compute_metrics

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("stress", ROOT / "scripts" / "stress.py")
stress = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stress)


@pytest.mark.parametrize("plant_name", ["three_tank", "van_de_vusse", "cstr"])
def test_the_target_converges_to_the_steady_input_of_the_reference(plant_name):
    plant = make_plant(plant_name)
    y, x, u = stress.feasible_levels(plant, torch.arange(4), 1, 0.05, seed=3)  # targets
    x0, u0 = plant.steady_state(4, torch.float64)
    p = plant.nominal_params(4, torch.float64)
    target = SteadyTarget(plant, x0, u0)
    for _ in range(40):  # one Newton step per sampling step
        u_s, ok = target.update(y, p)
    assert bool(ok.all())
    u_phys = plant.unscale_u(u_s)
    for b in range(4):  # f(x, u_ss) = 0 solved by scipy from the target's state; g there = y
        ub = u_phys[b : b + 1]

        def rhs(xv, ub=ub):
            return plant.f(torch.tensor(xv).unsqueeze(0), ub, p[:1])[0].numpy()

        x_ref = fsolve(rhs, target.x[b].numpy(), xtol=1e-13)
        np.testing.assert_allclose(np.abs(rhs(x_ref)), 0.0, atol=1e-9)
        y_ref = plant.g(torch.tensor(x_ref).unsqueeze(0), ub)[0].numpy()
        np.testing.assert_allclose(y_ref, y[b].numpy(), rtol=1e-7)


def _decide(rt, r, y, u):
    return rt.decide(torch.tensor(r).view(1, -1), torch.tensor(y).view(1, -1), torch.tensor(u).view(1, -1))


def _retarget(patience=3, distance=0.05):
    plant = make_plant("van_de_vusse")
    x0, u0 = plant.steady_state(1, torch.float64)
    rt = Retarget(plant, RetargetConfig(patience=patience, distance=distance), x0, u0)
    rt.target.ok[:] = True  # the target: the documented input, converged
    return rt, plant.scale_u(u0)[0].tolist()


def test_a_loop_parked_off_its_set_point_and_far_from_u_ss_jumps_after_patience_steps():
    rt, u_ss = _retarget(patience=3)
    u_far = [u_ss[0] + 0.2, u_ss[1]]
    r, y = [1.0, 410.0], [1.05, 410.0]  # 5 % off, not moving
    jumps = [bool(_decide(rt, r, y, u_far)) for _ in range(8)]
    # step 1 has no previous reference; steps 2-4 fill the first window, the jump ends it
    assert jumps == [False, False, False, True, False, False, True, False]
    assert int(rt.count) == 2 and bool(rt.recovering)
    sqrt_w = RetargetConfig().weight ** 0.5  # the rows' weight while recovering
    assert float(rt.row_weight(torch.zeros(1))) == pytest.approx(sqrt_w)
    _decide(rt, r, [1.005, 410.0], u_far)  # within tol: recovering ends
    assert not bool(rt.recovering) and float(rt.row_weight(torch.zeros(1))) == 0.0


def test_no_jump_while_converging_near_u_ss_after_a_switch_or_within_tolerance():
    rt, u_ss = _retarget(patience=3)
    u_far = [u_ss[0] + 0.2, u_ss[1]]
    r = [1.0, 410.0]
    # converging: the error falls by more than a tenth per window
    errs = [0.05 * 0.8**k for k in range(12)]
    assert not any(bool(_decide(rt, r, [1.0 + e, 410.0], u_far)) for e in errs)
    # near u_ss (within distance): parked, but a jump would change nothing
    rt, u_ss = _retarget(patience=3)
    assert not any(bool(_decide(rt, r, [1.05, 410.0], [u_ss[0] + 0.01, u_ss[1]])) for _ in range(8))
    # the reference changes every step (a sinusoid): never the same set-point
    rt, u_ss = _retarget(patience=3)
    assert not any(bool(_decide(rt, [1.0 + 0.001 * k, 410.0], [1.05, 410.0], u_far)) for k in range(8))
    # within tol: not off
    rt, u_ss = _retarget(patience=3)
    assert not any(bool(_decide(rt, r, [1.009, 410.0], u_far)) for _ in range(8))
    # patience 0: never; null: the plant's (Van de Vusse 3, the others and a new plant 0)
    assert not Retarget.available(make_plant("van_de_vusse"), RetargetConfig(patience=0))
    assert Retarget.patience(make_plant("van_de_vusse"), RetargetConfig()) == 3
    assert not Retarget.available(make_plant("three_tank"), RetargetConfig())
    assert not Retarget.available(make_plant("cstr"), RetargetConfig())


def _stress_envs(B: int, level: int):
    """Environments 0..B−1 of the stress study (Van de Vusse, nominal), each from set-point
    ``level − 1`` at rest to set-point ``level``: ``(plant, x0, u0, reference (B, 100, 2))`` (the
    controller's initial centres are drawn per environment, so environment i needs B > i)."""
    plant = make_plant("van_de_vusse")
    x0, u0, ref, holds, hold, tau, u_levels = stress.scenario(plant, B, 3, 0.05, 4.0, 0)
    ss = solve_steady_state(plant, ref[:, holds[level - 1][0]], x_guess=x0, u_guess=u_levels[level - 1])
    y_next = ref[:, holds[level][0] : holds[level][0] + 1]
    return plant, ss.x, ss.u, y_next.expand(B, 100, -1).contiguous()


def test_a_van_de_vusse_step_that_parks_on_the_wrong_branch_reaches_its_set_point_with_the_jump():
    # environment 12's first set-point change of the stress study, from rest: without the jump the
    # loop settles with an output 7.7 % off (measured); of the 192 changes of 64 environments
    # started this way, 24 park without the jump and none with it (docs/robustness.md)
    plant, x0, u0, ref = _stress_envs(13, 1)
    i = 12
    rel = {}
    for patience in (0, 3):
        cfg = RKNNConfig()
        cfg.controller.retarget.patience = patience
        ctrl = RKNNController(plant, cfg, batch=13, x0=x0, u0=u0)
        traj = Simulation(ctrl, Case(), ref, x0=x0, u0=u0).run(ref.shape[1])
        rel[patience] = ((traj.y[i, -20:] - ref[i, -20:]).abs() / ref[i, -20:]).mean(0).amax().item()
        assert ("retargets" in ctrl.counters()) == bool(patience)
        if patience:
            assert int(ctrl.counters()["retargets"][i]) >= 1
            m = compute_metrics(traj, plant)  # the printed summary says so, with the count
            jumps = int(ctrl.counters()["retargets"].sum())
            assert f"retargets: {jumps} jumps" in summary({**m, "wall_s": 0.0}, "out")
    assert rel[0] > 0.01, rel  # parked without the jump
    assert rel[3] < 0.01, rel  # reached with it


def test_the_retarget_state_is_saved_and_restored_with_the_controller():
    plant = make_plant("van_de_vusse")
    x0, u0 = plant.steady_state(2, torch.float64)
    r = torch.tensor([[1.0, 405.0], [0.95, 410.0]], dtype=torch.float64)
    y = plant.g(x0, u0)

    def fresh():
        return RKNNController(plant, RKNNConfig(), batch=2, x0=x0, u0=u0)

    a = fresh()
    for _ in range(5):
        a.step(y, r)
    state = a.state_dict()
    assert set(state["retarget"]) == {"r_last", "run", "err_start", "recovering", "count", "target"}
    b = fresh()
    b.load_state_dict(state)
    for _ in range(3):
        torch.testing.assert_close(a.step(y, r), b.step(y, r), rtol=0, atol=0)
    torch.testing.assert_close(a.retarget.target.x, b.retarget.target.x, rtol=0, atol=0)
    del state["retarget"]["run"]
    with pytest.raises(ValueError, match="retarget.run"):
        fresh().load_state_dict(state)


def test_the_prediction_margin_is_the_plants_unless_set_and_inf_means_unclamped():
    from rknn_torch.config import ControllerConfig, prediction_margin

    vdv, tanks = make_plant("van_de_vusse"), make_plant("three_tank")
    assert prediction_margin(ControllerConfig(), vdv) == 0.05
    assert prediction_margin(ControllerConfig(), tanks) is None
    assert prediction_margin(ControllerConfig(prediction_margin=float("inf")), vdv) is None
    assert prediction_margin(ControllerConfig(prediction_margin=0.2), tanks) == 0.2
    # the reactor's default controller predicts an input 30 % below F/V's range as one 5 % below:
    # the same K-step outputs as the model rolled out by hand with the clamped input
    ctrl = RKNNController(vdv, RKNNConfig(), batch=1)
    x, u0 = vdv.steady_state(1, torch.float64)
    u_s = vdv.scale_u(u0).clone()
    u_s[0, 0] = -0.3
    from rknn_torch.control.objective import PredictionProblem

    r = torch.zeros(1, 5, 2, dtype=torch.float64)
    problem = PredictionProblem(
        ctrl.model,
        x,
        vdv.nominal_params(1),
        r,
        u_s,
        ctrl.sqrt_lam,
        input_margin=prediction_margin(ctrl.config.controller, vdv),
    )
    clamped = u_s.clone()
    clamped[0, 0] = -0.05
    xk, ys = x, []
    for _ in range(5):  # the model by hand: model_substeps RK4 steps per period, then g
        xk = ctrl.model.step(xk, vdv.unscale_u(clamped), vdv.nominal_params(1))
        ys.append(vdv.scale_y(vdv.g(xk, vdv.unscale_u(clamped))))
    torch.testing.assert_close(problem.predict(u_s), torch.stack(ys, 1), rtol=1e-12, atol=1e-12)


def test_the_target_rows_jacobian_matches_torch_func():
    from rknn_torch.control.objective import PredictionProblem

    plant = make_plant("van_de_vusse")
    ctrl = RKNNController(plant, RKNNConfig(), batch=2)
    x, u0 = plant.steady_state(2, torch.float64)
    u_s = plant.scale_u(u0) + torch.tensor([[0.02, -0.03], [-0.01, 0.04]], dtype=torch.float64)
    r = plant.scale_y(plant.g(x, u0)).unsqueeze(1).expand(2, 5, 2).contiguous()
    rows = {}
    for method in ("analytic", "autograd"):
        problem = PredictionProblem(
            ctrl.model,
            x,
            plant.nominal_params(2),
            r,
            plant.scale_u(u0),
            ctrl.sqrt_lam,
            ctrl.sqrt_bound,
            method,
            u_target=plant.scale_u(u0) + 0.1,
            sqrt_target=torch.tensor([[0.0], [31.6]], dtype=torch.float64),  # one environment recovering
        )
        rows[method] = problem.residual_and_jacobian(u_s)
    e, jm = rows["analytic"]
    torch.testing.assert_close(e, rows["autograd"][0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jm, rows["autograd"][1], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(e[1, -2:], 31.6 * (u_s[1] - plant.scale_u(u0)[1] - 0.1))
    assert torch.equal(e[0, -2:], torch.zeros(2, dtype=torch.float64))

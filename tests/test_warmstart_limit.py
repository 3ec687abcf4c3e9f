"""What any warm start can do to the RK-NN step (docs/pretraining.md, "The zero-δu limit").

With correction_order "paper" the loop applies u* = u⁺ + δu(u⁻): δu the Gauss–Newton step of the
K-step objective F at the network's u⁻, u⁺ the network's output after one LM step on Θ. Two
statements hold for every weight set Θ, and are checked here against scipy's least-squares
optimum u_opt of the same objective (an optimiser independent of the controller's code):

- **the limit**: weights with δu = 0 put u⁻ at u_opt, and the LM step leaves it there, so
  u* = u_opt — the loop becomes the K-step NMPC (:mod:`rknn_torch.baselines.nmpc_rk`);
- **the departure bound**: on a step where no input and no bound row is active, u* − u_opt = P·δu
  to first order, P = G(GᵀAG + μD)⁻¹GᵀA (A = J_mᵀJ_m, G = ∂u/∂Θ), a contraction in the A-norm:
  ‖u* − u_opt‖_A ≤ ‖δu‖_A. A warm start with half the δu may depart from the NMPC's input by at
  most half as much.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warmstart_compare as wc
from helpers import one_sample, synthetic_trajectory
from scipy.optimize import least_squares

import rknn_torch.app.pretrain as pt
from rknn_torch.app.runner import build_simulation
from rknn_torch.control.lm import LMState, lm_update
from rknn_torch.control.objective import bounded_correction, stationary_point

STEPS = 60  # the first 60 s of the three-tank nominal staircase: a set-point step and its settling


@pytest.fixture(scope="module")
def cold_samples():
    from benchlib import case_config

    loop, _, _ = build_simulation(case_config("three_tank", "nominal"))
    traj, samples = pt.collect(loop, STEPS)
    return loop.controller, traj, samples


def scipy_optimum(problem, u0: torch.Tensor) -> torch.Tensor:
    """``(M, R)`` the least-squares minimiser of each sample's residual ê(u), from u0 (scipy)."""
    out = []
    for m in range(u0.shape[0]):
        one = one_sample(problem, m)

        def fun(v, one=one):
            return one.residual(torch.as_tensor(v, dtype=torch.float64)[None])[0].numpy()

        sol = least_squares(fun, u0[m].numpy(), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        out.append(sol.x)
    return torch.as_tensor(np.stack(out))


def a_norm(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (v.unsqueeze(1) @ a @ v.unsqueeze(-1)).reshape(-1).clamp_min(0.0).sqrt()


def interior(u: torch.Tensor, margin: float = 0.02) -> torch.Tensor:
    return ((u > margin) & (u < 1.0 - margin)).all(-1)


def test_weights_without_correction_make_the_loop_the_k_step_nmpc(cold_samples):
    ctrl, traj, samples = cold_samples
    net, lm_cfg = ctrl.network, ctrl.config.controller.lm
    problem, c = samples.problem(ctrl)
    theta_minus = torch.cat([traj.theta[0, :1], traj.theta[0, :-1]])  # Θ before each step
    u_opt = scipy_optimum(problem, net.control(theta_minus, c))
    steps = [n for n in range(5, STEPS, 9) if bool(interior(u_opt[n : n + 1]))][:3]
    assert len(steps) == 3, "the staircase's first minute should have unsaturated optima"
    # the scripts' optimum (objective.stationary_point) is scipy's where it is inside the bounds
    gn = stationary_point(problem, net.control(theta_minus, c))
    torch.testing.assert_close(gn[steps], u_opt[steps], rtol=0, atol=1e-7)
    for n in steps:
        one = one_sample(problem, n)
        fit = pt.pooled_lm(net, one, c[n : n + 1], theta_minus[n : n + 1], 300, tol=1e-14, patience=10)
        u = net.control(fit.theta, c[n : n + 1])  # the network's u⁻ at the LM's stationary Θ
        torch.testing.assert_close(u, u_opt[n : n + 1], rtol=0, atol=1e-7)
        e, jm = one.residual_and_jacobian(u)
        du = bounded_correction(e, jm, u, ctrl.config.controller.correction_reg)
        assert float(du.abs().max()) < 1e-7, f"step {n}: δu {du.tolist()} at the optimum"
        state = LMState.new(1, lm_cfg, torch.float64, "cpu")
        res = lm_update(net, one, fit.theta, c[n : n + 1], state, lm_cfg)
        torch.testing.assert_close(res.u, u, rtol=0, atol=1e-7)  # u⁺ = u⁻: u* = u_opt


@pytest.mark.parametrize("scale", [0.0, 0.3, 1.0])
def test_the_applied_input_departs_from_the_nmpc_by_at_most_du(cold_samples, scale):
    ctrl, traj, samples = cold_samples
    net, cc = ctrl.network, ctrl.config.controller
    problem, c = samples.problem(ctrl)
    M, lay = c.shape[0], net.layout
    theta = torch.cat([traj.theta[0, :1], traj.theta[0, :-1]]).clone()
    gen = torch.Generator().manual_seed(7)
    w = slice(0, lay.R * lay.S)  # the output weights W (eq. 68's first block)
    theta[:, w] += scale * 0.02 * torch.randn(M, w.stop - w.start, generator=gen, dtype=torch.float64)
    u_minus = net.control(theta, c)
    e, jm = problem.residual_and_jacobian(u_minus)
    du = bounded_correction(e, jm, u_minus, cc.correction_reg)
    res = lm_update(
        net, problem, theta, c, LMState.new(M, cc.lm, torch.float64, "cpu"), cc.lm, u=u_minus, e=e, jm=jm
    )
    u_star = res.u + du
    u_opt = scipy_optimum(problem, u_minus)
    _, jm_opt = problem.residual_and_jacobian(u_opt)
    a = jm_opt.transpose(1, 2) @ jm_opt
    keep = interior(u_minus) & interior(u_opt) & interior(u_star) & interior(res.u)
    assert int(keep.sum()) >= 20, f"only {int(keep.sum())} unsaturated samples"
    dep, size = a_norm(a, u_star - u_opt)[keep], a_norm(a, du)[keep]
    ratio = dep / size
    # measured ≤ 1.0024: the second-order terms the bound leaves out
    assert bool((ratio <= 1.01).all()), f"departure ÷ δu up to {float(ratio.max()):.4f}"
    assert float(ratio.median()) > 0.1, "the LM step should move u⁺ (else the bound says nothing)"


def test_the_compare_script_runs_the_limit_only_where_it_is_the_nmpc():
    from rknn_torch.app.compose import compose_config
    from rknn_torch.plants import make_plant

    def exact(plant: str, *over: str) -> bool:
        return wc.limit_is_exact(make_plant(plant), compose_config([f"plant={plant}", "logger=none", *over]))

    assert exact("three_tank") and exact("cstr")
    assert not exact("van_de_vusse")  # its retarget rows and prediction margin
    assert not exact("van_de_vusse", "controller.retarget.patience=0")  # the margin stays (null: the plant's)
    assert not exact("three_tank", "controller.correction_order=post")
    assert not exact("three_tank", "controller.terminal_weight=1.0")


def test_the_cold_start_applies_the_optimum_plus_its_whole_du():
    """What docs/pretraining.md reads off the bound: the cold start's LM step takes all of δu
    (P ≈ I), so its applied input is u_opt + δu, and a warm start with half its δu must apply an
    input at least half a cold δu away from the cold start's."""
    from rknn_torch.app.compose import compose_config
    from rknn_torch.plants import make_plant

    cfg = compose_config(
        ["plant=three_tank", "case=nominal", "reference=staircase", "logger=none", "steps=120"]
    )
    med, top, n = wc.cold_departure(make_plant("three_tank"), cfg)
    assert n >= 40 and 0.99 <= med <= 1.0 + 1e-6 and top <= 1.05, (med, top, n)


def test_the_compare_script_reports_tracking_apart_from_the_late_du_share():
    """A 100× ratio of tiny late δu shares must not hide a 15× worse ISE: two columns."""
    from rknn_torch.sim.metrics import flatten_metrics

    def metrics(ise: float, rmse: float, share: float, p: float) -> dict:
        agg = lambda v: {"mean": v, "worst": v}  # noqa: E731
        return {
            "outputs": {"T_R": {"ise": agg(ise), "rmse_late": agg(rmse), "iae": agg(1.0)}},
            "inputs": {"F": {"du_share_late": agg(share), "saturated_share": agg(0.5)}},
            "params": {"beta": {"rmse_late": agg(p)}},
        }

    cold = flatten_metrics(metrics(ise=1e-5, rmse=1e-3, share=1e-5, p=0.1))
    warm = flatten_metrics(metrics(ise=1.5e-4, rmse=2e-3, share=1e-3, p=0.4))
    tracking = wc.worst_ratio(cold, warm, wc.is_tracking)
    other = wc.worst_ratio(cold, warm, wc.is_other)
    assert tracking[1] == "outputs/T_R/ise/worst" and abs(tracking[0] - 15.0) < 1e-9
    # the cell shows the cold and warm values beside the ratio: 15× of 1e-5 is not 15× of 1
    assert tracking[2:] == (1e-5, 1.5e-4)
    cells = wc.worst_cells(
        {"switch": None, "switch_all": (1.5, "change 2"), "tracking": tracking, "other": None}
    )
    assert cells == ("–", "1.50 (change 2)", "15.00 (outputs/T_R/ise/worst: 1e-05 → 0.00015)", "–")
    # the parameter error (rmse_late, like the outputs') belongs to the second group, not the first
    assert other[1] == "inputs/F/du_share_late/worst" and abs(other[0] - 100.0) < 1e-9
    assert not wc.is_tracking("params/beta/rmse_late/worst") and wc.is_other("params/beta/rmse_late/worst")
    assert not wc.is_tracking("inputs/F/saturated_share/worst") and not wc.is_other(
        "inputs/F/saturated_share/worst"
    )
    # a cold value at round-off forms no ratio
    tiny = flatten_metrics(metrics(ise=1e-12, rmse=1e-12, share=1e-5, p=0.1))
    assert wc.worst_ratio(tiny, warm, wc.is_tracking)[1] == "outputs/T_R/iae/worst"


def test_a_held_outputs_coupling_error_is_weighed_by_its_size_in_the_all_outputs_column():
    """Three tanks (y_scale 0.1 both): y1 steps at step 10, y2 is held. The warm start tracks y1
    10 % better and quadruples y2's small error: the per-output column shows the 4× on y2, the
    all-outputs column the change's whole ISE, written out here."""
    from rknn_torch.plants import make_plant

    plant = make_plant("three_tank")
    T, stretches = 30, [(0, 10), (10, 30)]
    r = torch.full((1, T, 2), 0.2, dtype=torch.float64)
    r[:, 10:, 0] = 0.25
    n = torch.arange(T, dtype=torch.float64)
    e1 = torch.where(n >= 10, 0.05 * torch.exp(-(n - 10) / 4), torch.zeros_like(n))  # y1's error
    e2 = 1e-3 * e1  # y2's coupling error, 1000× smaller
    u = torch.full((1, T, 2), 5e-5, dtype=torch.float64)

    def run(f1: float, f2: float):
        y = r - torch.stack([f1 * e1, f2 * e2], -1).unsqueeze(0)
        return synthetic_trajectory(y, r, u, u, 0.1 * u)

    res = wc.compare(plant, run(1.0, 1.0), run(0.9, 4.0), stretches, {}, 0)
    assert res["switch"][1] == "y2, change 1" and res["switch"][0] == pytest.approx(16.0, rel=1e-12)
    a, b = float((e1[10:] ** 2).sum()), float((e2[10:] ** 2).sum())
    assert res["switch_all"][1] == "change 1"
    assert res["switch_all"][0] == pytest.approx((0.81 * a + 16.0 * b) / (a + b), rel=1e-12)
    assert res["switch_all"][0] < 0.82  # y2's 16× ISE is 1e-6 of the change's


def test_the_change_columns_take_the_worst_change_and_skip_a_stretch_that_is_no_change():
    """Three stretches, warm ÷ cold of y1's error 3 (stretch 0), 1.2 (stretch 1), 1.5 (stretch 2):
    a run that starts with a hold rates stretches 1 and 2 (the worst: change 2, 1.5² in ISE); one
    that starts with a step (the held-out staircase) rates stretch 0 as change 1 (3²)."""
    from rknn_torch.plants import make_plant

    plant = make_plant("three_tank")
    T, stretches = 30, [(0, 10), (10, 20), (20, 30)]
    r = torch.full((1, T, 2), 0.2, dtype=torch.float64)
    e = torch.full((T,), 0.01, dtype=torch.float64)
    u = torch.full((1, T, 2), 5e-5, dtype=torch.float64)
    gain = torch.cat([torch.full((10,), f) for f in (3.0, 1.2, 1.5)])

    def run(f: torch.Tensor):
        y = r.clone()
        y[0, :, 0] -= f * e
        return synthetic_trajectory(y, r, u, u, 0.1 * u)

    cold, warm = run(torch.ones(T)), run(gain)
    held = wc.compare(plant, cold, warm, stretches, {}, 0)
    assert held["switch"][1] == "y1, change 2" and held["switch"][0] == pytest.approx(2.25, rel=1e-12)
    assert held["switch_all"][1] == "change 2" and held["switch_all"][0] == pytest.approx(2.25, rel=1e-12)
    step = wc.compare(plant, cold, warm, stretches, {}, 0, first_change=wc.HELDOUT_FIRST_CHANGE)
    assert step["switch"][1] == "y1, change 1" and step["switch"][0] == pytest.approx(9.0, rel=1e-12)
    assert step["switch_all"][1] == "change 1" and step["switch_all"][0] == pytest.approx(9.0, rel=1e-12)


@pytest.mark.parametrize("scenario", ["tts_uncertain", "tts_nominal_staircase"])
def test_the_two_columns_hold_every_final_metric_and_nothing_else(scenario):
    """On a real run's metrics, tracking ∪ other is the set the single column used to cover:
    the outputs' ISE, IAE, late RMSE and steady-state error, the inputs' late δu share, and
    every worst parameter error (written out here); and no key is in both."""
    import rknn_torch as rk
    from rknn_torch.sim.metrics import flatten_metrics

    sc = rk.paper(scenario)
    traj = sc.simulate(sc.controller(batch=2)).run(30)
    flat = flatten_metrics(sc.metrics(traj))
    suffixes = (
        "/ise/worst",
        "/iae/worst",
        "/rmse_late/worst",
        "/steady_state_rel_error/worst",
        "du_share_late/worst",
    )
    final = {k for k in flat if k.endswith(suffixes) or (k.startswith("params/") and k.endswith("/worst"))}
    tracking = {k for k in flat if wc.is_tracking(k)}
    other = {k for k in flat if wc.is_other(k)}
    assert tracking | other == final and not tracking & other
    assert tracking and other and all(k.startswith("outputs/") for k in tracking)
    assert any(k.startswith("params/") for k in other) is (scenario == "tts_uncertain")


@pytest.mark.parametrize("exp", ["tts_nominal_staircase", "tts_noise_staircase"])
def test_another_cold_seed_draws_that_runs_centres_and_keeps_the_noise(exp, monkeypatch):
    """``side_by_side(…, cold_seed=S)``: the cold half starts from the weights a plain run of seed
    S draws (a nominal run is then that run, step for step), on the noise of the run's own seed
    (the measurement noise y_meas − y is the default comparison's); the warm half does not change."""
    from rknn_torch.app.compose import compose_config
    from rknn_torch.app.runner import build_case

    plant = wc.make_plant("three_tank")
    plain = compose_config([f"experiment={exp}", "logger=none", "steps=15"])
    ref = build_simulation({**plain, "batch": 1})[2]
    warm = build_simulation({**plain, "batch": 1, "seed": 7})[0].controller.theta.clone()
    case = build_case(plain["case"])
    seen = []  # the Θ0 each loop starts from
    real = wc._simulation
    monkeypatch.setattr(wc, "_simulation", lambda *a, **k: seen.append(a[4].clone()) or real(*a, **k))
    c0, w0 = wc.side_by_side(plant, plain, plain, case, ref, warm, 2)
    c3, w3 = wc.side_by_side(plant, plain, plain, case, ref, warm, 2, cold_seed=3)
    alone = build_simulation({**plain, "batch": 2, "seed": 3})[0]
    assert len(seen) == 2, "one loop of 2B environments each (one network)"
    torch.testing.assert_close(seen[1][:2], alone.controller.theta, rtol=0, atol=0)
    assert not torch.equal(seen[1][:2], seen[0][:2]), "seed 3 draws other centres"
    assert torch.equal(seen[1][2:], seen[0][2:]), "the warm half starts from the checkpoint"
    torch.testing.assert_close(c3.y_meas - c3.y, c0.y_meas - c0.y, rtol=0, atol=1e-15)  # y + n − y
    for key in ("y", "u", "theta"):
        assert torch.equal(getattr(w3, key), getattr(w0, key)), key
    if exp == "tts_nominal_staircase":  # no noise: the cold half is the plain run of seed 3
        run = alone.run(15)  # (a loop of another batch size: round-off may differ)
        for key in ("y", "u", "du", "theta"):
            torch.testing.assert_close(getattr(c3, key), getattr(run, key), rtol=1e-9, atol=1e-12)


def test_a_warm_half_of_the_same_network_keeps_its_own_stall_rule_and_the_cold_half_a_cold_starts(
    monkeypatch,
):
    """Same network both halves (a fit_start=cold checkpoint): with the warm half's stall rule a
    warm start's (1e-6) and the cold half's a cold start's (0), they run as two loops, so that the
    cold half is what a plain run does; with the same rule, one loop of 2B."""
    from rknn_torch.app.compose import compose_config
    from rknn_torch.app.runner import build_case

    plant = wc.make_plant("three_tank")
    cold_plain = compose_config(["experiment=tts_nominal_staircase", "logger=none", "steps=3"])
    warm_plain = compose_config(["experiment=tts_nominal_staircase", "logger=none", "steps=3"])
    warm_plain["controller"]["lm"]["stall_rest_du"] = 1e-6  # what controller.init of a fit resolves
    ref = build_simulation({**cold_plain, "batch": 1})[2]
    warm = build_simulation({**cold_plain, "batch": 1, "seed": 7})[0].controller.theta.clone()
    case = build_case(cold_plain["case"])
    rules = []
    real = wc._simulation
    monkeypatch.setattr(
        wc,
        "_simulation",
        lambda *a, **k: (
            rules.append((a[4].shape[0], a[1]["controller"]["lm"]["stall_rest_du"])) or real(*a, **k)
        ),
    )
    cold, warm_t = wc.side_by_side(plant, cold_plain, warm_plain, case, ref, warm, 2)
    assert rules == [(2, None), (2, 1e-6)], rules
    assert "lm_rest_stalls" in warm_t.counters and "lm_rest_stalls" not in cold.counters
    rules.clear()
    wc.side_by_side(plant, cold_plain, cold_plain, case, ref, warm, 2)
    assert rules == [(4, None)], "one rule, one network: one loop of 2B"


def test_the_script_gives_a_row_per_cold_seed_and_runs_only_the_heldout_staircase_when_told(tmp_path):
    """``--experiments`` with no names and ``--cold-seeds 0 2``: two held-out rows, labelled with
    their seed, the first the default comparison's (seed 0 is the run's own draw); a repeated seed
    is refused."""
    from rknn_torch.control import RKNNController

    ckpt = tmp_path / "w.pt"
    RKNNController("three_tank", seed=5).save_weights(ckpt)  # any weights of the default network
    common = ["--plants", "three_tank", "--checkpoint", f"three_tank={ckpt}", "--steps", "20", "--no-limit"]
    wc.main([*common, "--experiments", "--cold-seeds", "0", "2", "--out", str(tmp_path / "s.md")])
    wc.main([*common, "--experiments", "--out", str(tmp_path / "d.md")])
    rows = [r for r in (tmp_path / "s.md").read_text().splitlines() if r.startswith("| three_tank")]
    plain = [r for r in (tmp_path / "d.md").read_text().splitlines() if r.startswith("| three_tank")]
    assert len(rows) == 2 and len(plain) == 1 and all("held-out staircase" in r for r in rows + plain)
    assert "cold start of seed 0" in rows[0] and "cold start of seed 2" in rows[1]
    assert rows[0].replace(", cold start of seed 0", "") == plain[0], "seed 0: the default comparison"
    assert rows[1].split("|")[3:] != rows[0].split("|")[3:], "another draw, other ratios"
    with pytest.raises(SystemExit):
        wc.main([*common, "--experiments", "--cold-seeds", "1", "1"])


def test_the_restart_note_counts_the_environments_whose_network_went_back_to_w_zero():
    """A loop at rest with random initial output weights (W0 ≠ 0, as a warm start) stalls and
    restarts with W = 0 (``controller.lm.stall_patience``): ``restarted`` must flag exactly the
    environments whose W block is 0 at some step — which random weights never are otherwise — and
    the note must count them; without restarts there is no note."""
    from helpers import closed_loop, settled_three_tank

    from rknn_torch.config import ControllerConfig, LMConfig, RKNNConfig
    from rknn_torch.scenarios import Case, Constant

    def run(patience: int):
        cc = ControllerConfig(lm=LMConfig(stall_patience=patience), weight_scale=0.05)
        loop = closed_loop("three_tank", Case(), Constant((0.2, 0.15)), RKNNConfig(controller=cc), batch=4)
        return loop.run(600), loop.controller.network.layout

    loop, tr = settled_three_tank()  # run(20), shared with tests/test_faults.py
    lay = loop.controller.network.layout
    w_zero = torch.stack([(lay.blocks(tr.theta[:, k])[0] == 0).all(-1) for k in range(600)], 1).any(1)
    assert bool(w_zero.any()), "the settled loops must stall and restart here"
    assert torch.equal(wc.restarted(tr), w_zero)
    calm, _ = run(0)  # no stall restarts
    assert not bool(wc.restarted(calm).any())
    note = wc.restart_note("x", calm, tr)
    n = int(w_zero.sum())
    assert note is not None and f"in {n} of 4 warm (stall {n}) and 0 of 4 cold environments" in note
    assert "controller.lm.stall_rest_du=1e-6" in note, "the option that keeps Θ at a stall at rest"
    assert wc.restart_note("x", tr, calm) is None, "no note when no warm environment restarted"
    # with the option on, these stalls at rest keep Θ: no restart, no note
    _, kept = settled_three_tank(1e-6)
    assert int(kept.counters["lm_rest_stalls"].sum()) >= n and not bool(wc.restarted(kept).any())
    assert wc.restart_note("x", tr, kept) is None
    rests = kept.counters["lm_rest_stalls"]
    note = wc.rest_stall_note("x", tr, kept)
    assert note is not None and f"{int(rests.sum())} times in {int((rests > 0).sum())} of 4 warm" in note
    assert note.endswith("the cold half restarts at every stall (a cold start's rule, stall_rest_du = 0)")
    both = wc.rest_stall_note("x", kept, kept)
    assert both is not None and both.endswith(
        f"{int(rests.sum())} times in {int((rests > 0).sum())} of 4 cold ones"
    )
    assert wc.rest_stall_note("x", kept, tr) is None, "option off in the warm half: no note"


def test_a_held_input_of_the_warm_network_holds_u_and_the_rest_of_its_weights_is_kept(tmp_path):
    """``--hold-inputs u2``: u2's output weights 0, so f_NN leaves u2 at u[n−1] exactly for any
    features (every RK stage's slope of u2 is 0); centres, widths and u1's weights are the
    checkpoint's. ``--scale-inputs u2=0.5`` halves u2's output weights and keeps the rest. An
    unknown input, a malformed or negative factor, an input named twice, a prior's checkpoint and
    a Θ of another size than the checkpoint's declared network are refused, naming the problem."""
    from rknn_torch.app.runner import ConfigError
    from rknn_torch.control import RKNNController
    from rknn_torch.plants import make_plant

    plant = make_plant("three_tank")
    ctrl = RKNNController(plant, batch=1)
    lay = ctrl.network.layout
    gen = torch.Generator().manual_seed(3)
    theta = torch.randn(1, lay.Z, generator=gen, dtype=torch.float64)
    ck = {"neurons": lay.S, "features": list(ctrl.features.names)}
    with pytest.raises(
        ConfigError, match=rf"Θ has {lay.Z} weights, not the {lay.Z - lay.S} = S\(R \+ N \+ 1\)"
    ):
        wc.scale_inputs(plant, {**ck, "features": ck["features"][1:]}, theta, {"u2": 0.0})  # a feature fewer
    held = wc.scale_inputs(plant, ck, theta, wc.input_factors(["u2"], []))
    half = wc.scale_inputs(plant, ck, theta, wc.input_factors([], ["u2=0.5"]))
    w, w_held, w_half = (lay.blocks(t)[0].view(lay.R, lay.S) for t in (theta, held, half))
    assert bool((w_held[1] == 0).all()) and torch.equal(w_held[0], w[0]) and bool((w[1] != 0).all())
    assert torch.equal(w_half[1], w[1] / 2) and torch.equal(w_half[0], w[0])
    for t in (held, half):
        assert torch.equal(t[:, lay.R * lay.S :], theta[:, lay.R * lay.S :])
    rho = lay.split(theta)[1][0]  # the centres (S, N): features near them, where the RBFs are not 0
    c = rho + 0.01 * torch.randn(rho.shape, generator=gen, dtype=torch.float64)  # [u[n−1]; Ω[n]]
    n = c.shape[0]
    u_held, u_fit = ctrl.network.control(held.expand(n, -1), c), ctrl.network.control(theta.expand(n, -1), c)
    assert torch.equal(u_held[:, 1], c[:, 1]), "u2 held at u[n−1]"
    assert bool(((u_fit[:, 1] - c[:, 1]).abs() > 1e-6).all()), "the fitted u2 moves: the check can fail"
    with pytest.raises(
        ConfigError,
        match=r"--hold-inputs/--scale-inputs: plant 'three_tank' has no input 'Q'; inputs: \['u1', 'u2'\]",
    ):
        wc.main(["--plants", "three_tank", "--hold-inputs", "Q"])
    for bad in ("u2", "u2=-1", "u2=x", "u2=inf", "=0.5"):
        with pytest.raises(
            ConfigError, match=r"--scale-inputs: expected INPUT=FACTOR with a finite FACTOR ≥ 0"
        ):
            wc.main(["--plants", "three_tank", "--scale-inputs", bad])
    with pytest.raises(ConfigError, match=r"input 'u2' named twice"):
        wc.main(["--plants", "three_tank", "--hold-inputs", "u2", "--scale-inputs", "u2=0.5"])
    from test_prior import cstr_prior, save_prior

    path = save_prior(tmp_path, cstr_prior(1.0))
    with pytest.raises(
        ConfigError, match=r"--hold-inputs/--scale-inputs: .* holds a prior law, not the network's weights"
    ):
        wc.main(
            ["--plants", "cstr", "--checkpoint", f"cstr={path}", "--steps", "5", "--scale-inputs", "F=0.5"]
        )


def test_a_prior_is_refused_before_any_work_and_a_change_of_no_weight_is_said(tmp_path, monkeypatch):
    """``--hold-inputs`` with ``--pretrain pretrain.prior=true``: refused before the pretraining
    (which would fit a prior law, no network weights to hold). On a checkpoint whose output
    weights are 0 (a cold network's), holding u2 changes nothing, and the summary says so."""
    from rknn_torch.app.runner import ConfigError
    from rknn_torch.control import RKNNController

    monkeypatch.setattr(wc.pt, "pretrain", lambda *a, **k: pytest.fail("pretrained before the refusal"))
    with pytest.raises(
        ConfigError, match=r"pretrain.prior=true pretrains a prior law, not the network's weights"
    ):
        wc.main(["--plants", "cstr", "--pretrain", "pretrain.prior=true", "--hold-inputs", "F"])
    ckpt = tmp_path / "w.pt"
    RKNNController("three_tank", seed=5).save_weights(ckpt)  # a cold network: output weights 0
    common = ["--plants", "three_tank", "--checkpoint", f"three_tank={ckpt}", "--steps", "20", "--no-limit"]
    wc.main([*common, "--experiments", "--hold-inputs", "u2", "--out", str(tmp_path / "h.md")])
    notes = (tmp_path / "h.md").read_text()
    assert "three_tank: the warm network holds u2 at u[n−1] (output weights 0)" in notes
    assert "changed no weight" in notes

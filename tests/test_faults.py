"""Faults during a run: the loop goes on, counts each event, and recovers after the fault ends.

Three tanks, constant reference r = (0.2, 0.15) m from the steady state x0 = (0.2, 0.15, ·)
after a 60-step settling period (the reference itself is the steady state, so any tracking error
is the fault's doing). Bounds in each test were set from measured values (given in comments)
with a margin, and each test checks that the fault did have an effect, so it can fail.
"""

from __future__ import annotations

import pytest
import torch
from helpers import closed_loop, settled_three_tank

import rknn_torch.control.objective as objective_mod
from rknn_torch.config import ControllerConfig, EKFConfig, LMConfig, RKNNConfig
from rknn_torch.scenarios import Case, Constant, Staircase
from rknn_torch.sim.faults import Fault, FaultSchedule

R = (0.2, 0.15)


def run_with(faults, steps=160, case=None, reference=None, batch=1):
    case = case or Case()
    loop = closed_loop("three_tank", case, reference or Constant(R), faults=list(faults), batch=batch)
    tr = loop.run(steps)
    assert torch.isfinite(tr.u).all() and torch.isfinite(tr.theta).all(), "nothing non-finite reaches u or Θ"
    lo = torch.tensor(loop.plant.u_min, dtype=tr.u.dtype)
    hi = torch.tensor(loop.plant.u_max, dtype=tr.u.dtype)
    assert bool(((tr.u >= lo - 1e-12) & (tr.u <= hi + 1e-12)).all()), "applied u within bounds"
    return loop, tr


def err(tr):
    return (tr.r - tr.y).abs().amax(-1)[0]  # worst output, env 0: (T,)


def test_a_dropout_stretch_is_predict_only_counted_and_recovered():
    loop, tr = run_with([Fault("nan", start=60, length=15)])
    # no LM update on a residual built from a predict-only estimate: Θ and μ frozen over the gap
    assert torch.equal(tr.theta[0, 59], tr.theta[0, 74]), "Θ must not change while readings are missing"
    assert torch.equal(tr.mu[0, 59], tr.mu[0, 74]), "μ must not change while readings are missing"
    assert not torch.equal(tr.theta[0, 40], tr.theta[0, 59]), "(Θ does adapt when readings are there)"
    c = loop.counters()
    assert c["measurement_faults"].item() == 15, "each missing sample is counted"
    assert c["ekf_skipped_updates"].item() >= 15 and c["lm_skipped"].item() >= 15, (
        "predict-only, no LM update"
    )
    assert torch.isfinite(tr.x_hat).all(), "the estimate never becomes NaN"
    # measured: max error during the dropout 2e-7 m (the model predicts well); after it 3e-8 m
    assert float(err(tr)[90:].max()) < 1e-5, "tracking back under 1e-5 m within 15 samples of the end"


def test_an_inf_reading_on_one_channel_is_treated_as_missing():
    loop, tr = run_with([Fault("inf", start=70, length=3, channel=1)], steps=100)
    assert loop.counters()["measurement_faults"].item() == 3
    assert float(err(tr)[80:].max()) < 1e-5


def test_an_outlier_spike_is_gated_by_the_innovation_test():
    noise = Case(name="noise", noise_std=(0.005, 0.005))
    loop, tr = run_with([Fault("spike", start=80, length=1, channel=0, value=0.5)], case=noise)
    ref_loop, ref = run_with([], case=noise)
    assert loop.counters()["ekf_gated_updates"].item() >= 1, "a 0.5 m spike on 5 mm noise must be gated"
    # the gated spike leaves no trace: the trajectory equals the fault-free one up to the spike's
    # own step, and stays within 1 mm of it afterwards (measured 0: the gated update is skipped)
    assert float((tr.y - ref.y).abs().max()) < 1e-3
    assert ref_loop.counters()["ekf_gated_updates"].item() == 0, "no false alarm without the spike"


def test_without_the_gate_the_same_spike_disturbs_the_loop():
    """The gate matters: with it off, the spike moves the estimate and the plant (so the test above can fail)."""
    noise = Case(name="noise", noise_std=(0.005, 0.005))
    faults = [Fault("spike", start=80, length=1, channel=0, value=0.5)]
    cfg = RKNNConfig(ekf=EKFConfig(gate=None))
    tr = closed_loop("three_tank", noise, Constant(R), cfg, faults=faults).run(160)
    _, ref = run_with([], case=noise)
    assert float((tr.y - ref.y).abs().max()) > 1e-3


def test_a_frozen_sensor_during_a_set_point_change_recovers_after_it_thaws():
    ref = Staircase(times=[0, 80], levels=[[0.2, 0.25], [0.15]])
    loop, tr = run_with([Fault("frozen", start=78, length=30)], steps=220, reference=ref)
    _, clean = run_with([], steps=220, reference=ref)
    assert float((tr.y - clean.y).abs().max()) > 1e-4, "a frozen sensor must matter"
    # measured: error below 1 mm 37 samples after the sensor thaws (step 108)
    assert float(err(tr)[160:].max()) < 1e-3, "back within 1 mm of the set-point 52 samples after thawing"


@pytest.mark.parametrize("kind,value", [("stuck", 0.0), ("saturated", 1.0)])
def test_an_actuator_fault_does_not_wind_the_controller_up(kind, value):
    loop, tr = run_with([Fault(kind, start=60, length=40, channel=0, value=value)], steps=260)
    applied = tr.u[0, 60:100, 0]
    expected = 0.0 if kind == "stuck" else loop.plant.u_max[0]
    assert torch.allclose(applied, torch.full_like(applied, expected)), "the fault holds the input"
    assert float(err(tr)[60:100].max()) > 5e-3, "the fault moves the level"
    # the network's own integrator state is clamped to the bounds (no wind-up) ...
    u_net = loop.controller.u_net
    assert float(u_net.min()) >= 0.0 and float(u_net.max()) <= 1.0
    # ... and tracking recovers: measured 3e-6 m (stuck) and 6e-6 m (saturated) at 100 samples after
    assert float(err(tr)[200:].max()) < 1e-4, "back within 0.1 mm 100 samples after the fault"


def test_a_non_finite_residual_rejects_the_lm_step_and_keeps_the_weights(monkeypatch):
    """Numerical fault: the residual of environment 1 turns NaN at step 40 (both in the first
    evaluation and the LM trial) — Θ of that environment must be kept, u must stay finite."""
    original = objective_mod.PredictionProblem.residual
    original_rj = objective_mod.PredictionProblem.residual_and_jacobian
    state = {"n": 0}

    def poison(e):
        if state["n"] == 40:
            e = e.clone()
            e[1] = float("nan")
        return e

    def poisoned(self, u_s):
        return poison(original(self, u_s))

    def poisoned_rj(self, u_s):
        e, jm = original_rj(self, u_s)
        return poison(e), jm

    monkeypatch.setattr(objective_mod.PredictionProblem, "residual", poisoned)
    monkeypatch.setattr(objective_mod.PredictionProblem, "residual_and_jacobian", poisoned_rj)
    loop = closed_loop("three_tank", Case(), Constant((0.25, 0.2)), batch=2)
    tr40 = loop.run(40)
    theta_before = loop.controller.theta.clone()
    state["n"] = 40
    tr = loop.run(1)
    state["n"] = 41
    theta = loop.controller.theta
    assert torch.equal(theta[1], theta_before[1]), "the poisoned environment keeps its weights"
    assert not torch.equal(theta[0], theta_before[0]), "the healthy one still adapts"
    assert torch.isfinite(tr.u).all() and torch.isfinite(theta).all()
    assert int(loop.counters()["nonfinite_steps"][1]) >= 1, "the event is counted"
    tr_after = loop.run(60)
    assert torch.isfinite(tr_after.u).all()
    assert float((tr_after.r - tr_after.y).abs()[1, -10:].max()) < 1e-3, "the environment goes on tracking"
    del tr40


def test_bad_fault_specifications_are_refused():
    with pytest.raises(ValueError, match="unknown"):
        Fault("melt", start=1)
    with pytest.raises(ValueError, match="length"):
        Fault("nan", start=1, length=0)
    with pytest.raises(ValueError, match="channel 5"):
        FaultSchedule([Fault("nan", start=0, channel=5)]).measurement(
            torch.zeros(1, 2), 0, torch.zeros(1, dtype=torch.long), None
        )


def test_faults_can_target_chosen_environments():
    loop, tr = run_with([Fault("nan", start=60, length=5, envs=(1,))], steps=80, batch=3)
    assert loop.counters()["measurement_faults"].tolist() == [0, 5, 0]


def _kill_network(ctrl, b: int) -> tuple[int, int, int]:
    """Environment ``b``'s network stuck as the soak found it: centres 1e3 away (ψ = 0), non-zero
    output weights. Returns the layout's (R, S, N)."""
    lay = ctrl.network.layout
    R, S, N = lay.R, lay.S, lay.N
    theta = ctrl.theta.clone()
    theta[b, R * S : R * S + S * N] += 1e3
    theta[b, : R * S] = 0.7
    ctrl.theta = theta
    return R, S, N


def test_a_stalled_network_is_restarted_at_todays_features_and_counted():
    """Numerical fault found by the soak: a network whose features lie far from every centre has
    ∂u/∂Θ ≈ 0, every LM step is rejected and μ sits at mu_max for good. After
    ``lm.stall_patience`` steps there the environment restarts from Θ0 re-centred at C[n], W = 0."""
    lm = LMConfig(stall_patience=20)
    cfg = RKNNConfig(controller=ControllerConfig(lm=lm))
    loop = closed_loop("three_tank", Case(), Constant((0.25, 0.2)), cfg, batch=2)
    ctrl = loop.controller
    loop.run(30)
    R, S, N = _kill_network(ctrl, 1)
    before = ctrl.theta[0].clone()
    tr = loop.run(lm.stall_patience + 40)
    counters = loop.counters()
    assert counters["lm_resets"].tolist() == [0, 1], "exactly one restart, of the stalled environment"
    mu = tr.mu[1]
    k = int((mu >= lm.mu_max).nonzero()[0])  # first step at mu_max
    assert bool((mu[k : k + lm.stall_patience - 1] >= lm.mu_max).all()), "stalled: μ pinned at mu_max"
    assert float(mu[k + lm.stall_patience - 1]) == lm.mu0, "restarted on the patience-th step, μ = μ0"
    assert float(mu[-1]) < lm.mu_max, "after the restart μ left mu_max again"
    rho = ctrl.theta[1, R * S : R * S + S * N].view(S, N)
    assert float(rho.abs().max()) < 10.0, "the centres are back where the features are"
    assert not torch.equal(ctrl.theta[0], before) and int(counters["lm_resets"][0]) == 0
    assert torch.isfinite(tr.u).all() and float((tr.y[:, -20:] - tr.r[:, -20:]).abs().max()) < 5e-3
    # off switch
    off = closed_loop(
        "three_tank",
        Case(),
        Constant((0.25, 0.2)),
        RKNNConfig(controller=ControllerConfig(lm=LMConfig(stall_patience=0))),
    )
    off.run(2)
    assert int(off.counters()["lm_resets"].sum()) == 0


def test_a_restart_holds_the_input_even_when_the_initial_weights_do_not_vanish():
    """A loop at rest stalls too: with nothing to improve every LM step is rejected and μ climbs to
    mu_max. The restart must then leave the plant at rest. Initial output weights W0 ≠ 0 (a warm
    start, or ``controller.weight_scale`` > 0) belong to Θ0's own centres; restarted with the
    centres moved to C[n] and W0 kept, such a network stepped u at rest and knocked a settled level
    off by 3e-4 to 7e-4 m (measured on this loop); the restart uses W = 0. Independent check: the
    restarted network's output at the restart's features is u[n−1] to round-off, and the level
    stays within the settled error (8e-8 m) afterwards."""
    loop, tr = settled_three_tank()  # stall_patience 20, weight_scale 0.05, 4 environments, 600 steps
    ctrl = loop.controller
    lm = ctrl.config.controller.lm
    lay = ctrl.network.layout
    assert float(lay.blocks(ctrl.theta_init)[0].abs().min()) > 0  # W0 ≠ 0 everywhere
    mu = tr.mu
    restarts = ((mu[:, 1:] == lm.mu0) & (mu[:, :-1] >= lm.mu_max)).nonzero().tolist()
    restarts = [(b, k) for b, k in restarts if k + 41 <= tr.y.shape[1]]  # a full window after each
    assert len(restarts) >= 3, f"expected the settled loops to stall and restart, got {restarts}"
    for b, k in restarts:
        k += 1  # the step whose μ shows the restart
        settled = float((tr.r[b, k] - tr.y[b, k]).abs().max())
        after = float((tr.r[b, k + 1 : k + 40] - tr.y[b, k + 1 : k + 40]).abs().max())
        assert settled < 1e-6, f"env {b}: not at rest before the restart at step {k} ({settled:.2e} m)"
        assert after < 1e-6, f"env {b}: the restart at step {k} moved the level by {after:.2e} m"
    # the restart itself, on features away from Θ0's centres: the network holds the u it is given
    c = torch.cat(
        [torch.full((4, lay.R), 0.4), torch.linspace(-0.5, 0.5, 4 * (lay.N - lay.R)).view(4, -1)], 1
    )
    c = c.to(ctrl.theta)
    fresh = ctrl._restart_where(torch.ones(4, dtype=torch.bool), ctrl.theta.clone(), c)
    torch.testing.assert_close(ctrl.network.control(fresh, c), c[:, : lay.R], rtol=0, atol=1e-15)
    rho = lay.split(fresh)[1]  # (4, S, N)
    torch.testing.assert_close(rho.mean(1), c, rtol=0, atol=1e-12)  # the centres moved to C[n]


# controller.lm.stall_rest_du of the tests below; stall runs at rest measured |δu| 1e-17 to 2e-14
# on these three-tank loops, 4e-12 to 2e-9 on the reactor's staircase
REST = 1e-6


def _mu_restarts(tr, lm):
    """(env, step) where μ went from mu_max back to μ0: a restart or a stall at rest."""
    mu = tr.mu
    hits = ((mu[:, 1:] == lm.mu0) & (mu[:, :-1] >= lm.mu_max)).nonzero().tolist()
    return [(b, k + 1) for b, k in hits]


def test_a_stall_at_rest_keeps_the_weights_with_stall_rest_du():
    """``lm.stall_rest_du`` > 0: a loop at rest stalls (nothing to improve, every LM step rejected),
    and where δu stayed below the tolerance over the whole stall run the network is what held the
    input, so Θ is kept and only μ and ν restart (counted in ``lm_rest_stalls``). Independent
    checks from the trajectory: at each μ restart the max |δu| over the preceding stall run decides
    whether Θ is the previous step's (at rest) or was re-initialised (centres moved by O(1),
    W = 0); the counters agree; the kept networks keep their W ≠ 0; and the levels stay settled."""
    loop, tr = settled_three_tank(REST)  # stall_patience 20, weight_scale 0.05, 4 environments
    ctrl = loop.controller
    lm = ctrl.config.controller.lm
    lay = ctrl.network.layout
    events = _mu_restarts(tr, lm)
    kept = restarted = 0
    for b, k in events:
        du_run = float(tr.du[b, k - lm.stall_patience + 1 : k + 1].abs().max())
        if du_run <= REST:
            kept += 1
            # not re-initialised: at most an accepted LM step at mu_max (measured ≤ 1.4e-17)
            step = float((tr.theta[b, k] - tr.theta[b, k - 1]).abs().max())
            assert step < 1e-12, f"env {b}: Θ moved by {step:.2e} at the rest stall {k}"
            assert float(lay.blocks(tr.theta[b, k : k + 1])[0].abs().min()) > 0, "W kept (≠ 0)"
        else:
            restarted += 1
            assert float(lay.blocks(tr.theta[b, k : k + 1])[0].abs().max()) == 0, "a real restart: W = 0"
    counters = loop.counters()
    assert kept >= 3, f"expected the settled loops to stall at rest, got {events}"
    assert int(counters["lm_rest_stalls"].sum()) == kept
    assert int(counters["lm_resets"].sum()) == restarted
    settled = (tr.r[:, -200:] - tr.y[:, -200:]).abs().max()
    assert float(settled) < 1e-6, f"the levels left rest ({float(settled):.2e} m)"
    # off (the default): the same loop restarts those networks (W = 0) and has no such counter
    off, tr_off = settled_three_tank()
    assert "lm_rest_stalls" not in off.counters()
    assert int(off.counters()["lm_resets"].sum()) >= 3
    b, k = _mu_restarts(tr_off, lm)[0]
    assert float(lay.blocks(tr_off.theta[b, k : k + 1])[0].abs().max()) == 0


def test_a_stuck_network_held_up_by_du_still_restarts_with_stall_rest_du():
    """The soak's stall (features far from every centre, ψ ≈ 0) with ``lm.stall_rest_du`` on: δu
    carries the control there (u⁺ holds its own last output), so the stall is not one at rest and
    the network restarts at today's features, as with the option off."""
    lm = LMConfig(stall_patience=20, stall_rest_du=REST)
    loop = closed_loop(
        "three_tank", Case(), Constant((0.25, 0.2)), RKNNConfig(controller=ControllerConfig(lm=lm)), batch=2
    )
    ctrl = loop.controller
    loop.run(10)  # in the transient: δu over the stall run measured 5.3e-5 (at step 30: 4.9e-6)
    R, S, N = _kill_network(ctrl, 1)
    tr = loop.run(lm.stall_patience + 40)
    counters = loop.counters()
    assert int(counters["lm_resets"][1]) == 1 and int(counters["lm_rest_stalls"][1]) == 0
    (k,) = [k for b, k in _mu_restarts(tr, lm) if b == 1]
    assert float(tr.du[1, k - lm.stall_patience + 1 : k + 1].abs().max()) > 10 * REST  # δu did control
    rho = ctrl.theta[1, R * S : R * S + S * N].view(S, N)
    assert float(rho.abs().max()) < 10.0, "the centres are back where the features are"
    assert float((tr.y[:, -20:] - tr.r[:, -20:]).abs().max()) < 5e-3


def test_a_stall_at_rest_is_decided_by_the_largest_du_over_the_whole_stall_run():
    """``_restart_stalled`` driven directly, μ held at mu_max: the decision takes the largest
    |δu| over the stall run's active steps — one large δu early in the run makes it a restart even
    though the last steps' δu are tiny — and a step on which the LM did not run (``active`` False)
    counts neither for the run nor for its δu."""
    lm = LMConfig(stall_patience=5, stall_rest_du=REST)
    loop = closed_loop(
        "three_tank", Case(), Constant((0.2, 0.15)), RKNNConfig(controller=ControllerConfig(lm=lm)), batch=3
    )
    ctrl = loop.controller
    loop.run(2)
    st, lay = ctrl.lm_state, ctrl.network.layout
    theta = ctrl.theta.clone()
    c = torch.full((3, lay.N), 0.3, dtype=theta.dtype)
    finite = torch.ones(3, dtype=torch.bool)
    st.mu = torch.full_like(st.mu, lm.mu_max)
    st.stall_run = torch.zeros_like(st.stall_run)
    st.stall_du = torch.zeros_like(st.stall_du)
    st.resets, st.rest_stalls = torch.zeros_like(st.resets), torch.zeros_like(st.rest_stalls)
    # env 0: tiny δu throughout; env 1: a large δu on the first step; env 2: the large δu on a
    # step where the LM did not run, which must not count (so its run is one step longer)
    for n in range(6):
        du = torch.full((3, 2), 1e-9, dtype=theta.dtype)
        active = torch.ones(3, dtype=torch.bool)
        if n == 0:
            du[1, 0] = du[2, 1] = 1e-3
            active[2] = False
        with torch.inference_mode():  # as in the loop (its state tensors are inference tensors)
            out, _ = ctrl._restart_stalled(theta, c, active, finite, du)
        if n == 4:  # the 5th active step of envs 0 and 1
            assert st.rest_stalls.tolist() == [1, 0, 0] and st.resets.tolist() == [0, 1, 0]
            assert torch.equal(out[0], theta[0]) and not torch.equal(out[1], theta[1])
            assert float(st.mu[0]) == lm.mu0 and float(st.mu[1]) == lm.mu0
            st.mu = torch.full_like(st.mu, lm.mu_max)
        theta = out
    assert st.rest_stalls.tolist() == [1, 0, 1] and st.resets.tolist() == [0, 1, 0], (
        "env 2: at rest, a step later"
    )


def test_stall_rest_du_is_validated_and_its_state_resumes():
    from rknn_torch.config import ConfigError

    with pytest.raises(ConfigError, match=r"controller\.lm\.stall_rest_du: must be ≥ 0"):
        ControllerConfig(lm=LMConfig(stall_rest_du=-1.0)).validate()
    with pytest.raises(
        ConfigError, match=r"controller\.lm\.stall_rest_du: must be 0 when controller\.correction"
    ):
        ControllerConfig(correction=False, lm=LMConfig(stall_rest_du=REST)).validate()
    with pytest.raises(
        ConfigError, match=r"stall_rest_du: must be 0 when controller\.lm\.stall_patience = 0"
    ):
        ControllerConfig(lm=LMConfig(stall_patience=0, stall_rest_du=REST)).validate()
    cfg = RKNNConfig(
        controller=ControllerConfig(lm=LMConfig(stall_patience=20, stall_rest_du=REST), weight_scale=0.05)
    )

    def make():
        return closed_loop("three_tank", Case(), Constant((0.2, 0.15)), cfg, batch=2)

    a = make()
    a.run(340)  # measured: environment 1's stall run at rest under way, its stall at step 349
    state = a.state_dict()
    before = a.counters()["lm_rest_stalls"].clone()
    saved_du = a.controller.lm_state.stall_du.clone()
    rest_a = a.run(30)
    b = make()
    b.load_state_dict(state)
    assert torch.equal(b.controller.lm_state.stall_du, saved_du) and bool((saved_du > 0).any())
    assert torch.equal(b.counters()["lm_rest_stalls"], before)
    rest_b = b.run(30)
    assert int(a.counters()["lm_rest_stalls"].sum()) > int(before.sum()), "a stall at rest after the save too"
    assert torch.equal(rest_b.theta, rest_a.theta)
    torch.testing.assert_close(b.counters()["lm_rest_stalls"], a.counters()["lm_rest_stalls"])
    # a state saved without the option lacks the stall run's |δu|: refused, naming it
    c = make()
    legacy = c.controller.state_dict()
    del legacy["lm_state"]["stall_du"]
    with pytest.raises(ValueError, match=r"controller\.lm_state\.stall_du"):
        c.controller.load_state_dict(legacy)

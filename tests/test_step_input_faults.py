"""The step interface under bad input a running loop can meet: a failed actuator readback, a
non-finite or malformed reference, values that are not numbers, and ``load_state_dict`` with a
state no controller saved. Each is compared with a twin controller given the clean input (the
behaviour the docs promise), not with the code's own earlier output."""

from __future__ import annotations

import pytest
import torch

import rknn_torch as rk

DT = torch.float64
Y = torch.tensor([[0.2, 0.15], [0.21, 0.15]], dtype=DT)
R = [0.22, 0.16]


def twins(**kw) -> tuple[rk.RKNNController, rk.RKNNController]:
    return rk.RKNNController("three_tank", batch=2, **kw), rk.RKNNController("three_tank", batch=2, **kw)


def test_a_non_finite_readback_is_a_failed_readback_the_last_input_stands_for():
    a, b = twins()
    for _ in range(3):
        torch.testing.assert_close(a.step(Y, R), b.step(Y, R), rtol=0, atol=0)
    bad = a.info.u.clone()
    bad[1, 0] = float("nan")
    good = bad.clone()
    good[1] = b.info.u[1]  # environment 1's readback failed: its last returned input stands for it
    for _ in range(3):  # the same on the next steps
        u_a, u_b = a.step(Y, R, u_applied=bad), b.step(Y, R, u_applied=good)
        torch.testing.assert_close(u_a, u_b, rtol=0, atol=0)
        bad, good = u_a.clone(), u_b.clone()
        bad[1, 0] = float("nan")
    assert a.counters()["measurement_faults"].tolist() == [0, 3]
    assert b.counters()["measurement_faults"].tolist() == [0, 0]
    assert torch.isfinite(a.info.u).all()


def test_a_non_finite_future_set_point_is_held_at_the_current_one_and_counted():
    a, b = twins()
    window = torch.tensor([R] * 6, dtype=DT).expand(2, 6, 2).clone()
    window[:, 2:, 0] = 0.3
    held = window.clone()
    window[0, 3:, 0] = float("nan")  # environment 0's preview of y1 is missing from k = 3 on
    held[0, 3:, 0] = window[0, 0, 0]
    for _ in range(4):
        torch.testing.assert_close(a.step(Y, window), b.step(Y, held), rtol=0, atol=0)
    assert a.counters()["reference_faults"].tolist() == [4, 0]
    assert b.counters()["reference_faults"].tolist() == [0, 0]


def test_a_missing_set_point_holds_the_loop_and_keeps_the_network():
    """r[n] itself NaN: the law holds at the output the loop is at. Before, the NaN entered the
    error history, the objective turned non-finite and the network restarted (its weights lost)."""
    ctrl = rk.RKNNController("three_tank", batch=2)
    for _ in range(20):
        ctrl.step(Y, R)
    theta = ctrl.theta.clone()
    for _ in range(8):
        u = ctrl.step(Y, [[float("nan"), 0.16], [0.22, 0.16]])
        assert torch.isfinite(u).all()
    c = ctrl.counters()
    assert c["reference_faults"].tolist() == [8, 0]
    assert c["recoveries"].tolist() == [0, 0] and c["lm_resets"].tolist() == [0, 0]
    assert c["nonfinite_steps"].tolist() == [0, 0]
    assert torch.isfinite(ctrl.e_hist).all()
    assert not torch.equal(ctrl.theta[0], torch.zeros_like(theta[0])), "the network was not restarted"


def test_a_callable_reference_must_return_one_row_per_time():
    ctrl = rk.RKNNController("three_tank")
    y = Y[:1]
    with pytest.raises(
        ValueError, match=r"reference: a callable must return \(H, Q\) or \(B, H, Q\) for its H = 6"
    ):
        ctrl.step(y, lambda t: torch.full((t.shape[0] - 1, 2), 0.2, dtype=DT))
    with pytest.raises(ValueError, match=r"got \(2,\)"):
        ctrl.step(y, lambda t: torch.tensor([0.2, 0.2], dtype=DT))
    assert ctrl.n == 0, "a refused step changes nothing"
    ctrl.step(y, lambda t: torch.full((t.shape[0], 2), 0.2, dtype=DT))


@pytest.mark.parametrize(
    ("kw", "says"),
    [
        ({"y": None}, r"y: expected numbers \(a tensor, an array or a sequence\), got NoneType"),
        ({"r": "abc"}, r"reference: expected numbers .*got str"),
        ({"r": None}, r"reference: expected numbers .*got NoneType"),
        ({"r": lambda t: "abc"}, r"reference: the callable's value: expected numbers .*got str"),
        ({"u_applied": "abc"}, r"u_applied: expected numbers .*got str"),
    ],
)
def test_a_value_that_is_not_numbers_is_named(kw, says):
    ctrl = rk.RKNNController("three_tank")
    args = {"y": Y[:1], "r": R, **kw}
    with pytest.raises(TypeError, match=says):
        ctrl.step(args.pop("y"), args.pop("r"), **args)


def test_the_terminal_rows_warm_start_is_part_of_the_state():
    cfg = rk.RKNNConfig(controller=rk.ControllerConfig(terminal_weight=1.0))
    a = rk.RKNNController("three_tank", cfg, batch=2)
    for _ in range(5):
        a.step(Y, R)
    assert a.x_ss is not None
    b = rk.RKNNController("three_tank", cfg, batch=2)
    b.load_state_dict(a.state_dict())
    for _ in range(3):
        torch.testing.assert_close(a.step(Y, R), b.step(Y, R), rtol=0, atol=0)
    torch.testing.assert_close(a.theta, b.theta, rtol=0, atol=0)


def test_a_state_of_another_dtype_or_with_a_non_finite_belief_is_refused_and_nothing_changes():
    a, b = twins()
    for c in (a, b):
        c.step(Y, R)
    f32 = rk.RKNNController("three_tank", batch=2, dtype=torch.float32)
    f32.step(Y.float(), R)
    with pytest.raises(ValueError, match=r"expected dtype torch.float64, got torch.float32"):
        a.load_state_dict(f32.state_dict())
    state = b.state_dict()
    state["observer"]["ekf"]["x"][0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"observer.ekf.x holds non-finite entries"):
        a.load_state_dict(state)
    state = b.state_dict()
    state["theta"][1, 0] = float("inf")
    with pytest.raises(ValueError, match=r"controller.theta holds non-finite entries"):
        a.load_state_dict(state)
    torch.testing.assert_close(a.step(Y, R), b.step(Y, R), rtol=0, atol=0)


def test_a_state_saved_before_the_reference_counter_loads_with_it_at_zero():
    a, b = twins()
    a.step(Y, R)
    state = a.state_dict()
    del state["ref_faults"], state["x_ss"]
    b.load_state_dict(state)
    assert b.counters()["reference_faults"].tolist() == [0, 0]
    torch.testing.assert_close(a.step(Y, R), b.step(Y, R), rtol=0, atol=0)


def test_a_warm_start_of_the_wrong_shape_or_dtype_is_refused_though_the_controller_has_none_yet():
    cfg = rk.RKNNConfig(controller=rk.ControllerConfig(terminal_weight=1.0))
    a = rk.RKNNController("three_tank", cfg, batch=2)
    for _ in range(2):
        a.step(Y, R)
    b = rk.RKNNController("three_tank", cfg, batch=2)
    assert b.x_ss is None  # nothing to compare a loaded one with but the expected shape
    for bad, what in (
        (a.x_ss[:1], r"controller.x_ss expected shape \(2, 3\), got \(1, 3\)"),
        (a.x_ss.float(), r"controller.x_ss expected dtype torch.float64, got torch.float32"),
        ("x", r"controller.x_ss expected shape \(2, 3\), got str"),
    ):
        state = a.state_dict()
        state["x_ss"] = bad
        with pytest.raises(ValueError, match=what):
            b.load_state_dict(state)
        assert b.x_ss is None and int(b.n) == 0  # refused whole: nothing half-loaded

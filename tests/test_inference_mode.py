"""The eager step runs under ``torch.inference_mode`` (``ControllerBase.inference_mode``).

The reference is the same step with autograd's bookkeeping (``inference_mode = False``, the
step as it was): every recorded tensor must be equal bit for bit, on the paper's scenarios with
the analytic and the torch.func derivatives, for the RK-NN controller and the baselines, and for
a plant without hand partials (its compiled torch.func Jacobians are called inside the mode).
The state the step leaves is usable the way the API documents: read, replaced, saved and loaded.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import rknn_torch as rk
from rknn_torch.config import ModelConfig

FIELDS = ("y", "y_meas", "u", "u_nn", "du", "theta", "theta_hat", "mu", "F", "x", "x_hat")


def _run(make, scenario: str, inference: bool, steps: int) -> rk.Trajectory:
    sc = rk.paper(scenario)
    ctrl = make(sc)
    ctrl.inference_mode = inference
    traj = sc.simulate(ctrl, seed=0).run(steps)
    x = ctrl.x_hat if ctrl.x_hat is not None else ctrl.u_prev
    assert x.is_inference() == inference, "the switch must decide the mode"
    return traj


def _same(a: rk.Trajectory, b: rk.Trajectory) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert torch.equal(x.nan_to_num(7.0), y.nan_to_num(7.0)), f"{f} differs under inference_mode"
    assert {k: v.tolist() for k, v in a.counters.items()} == {k: v.tolist() for k, v in b.counters.items()}


@pytest.mark.parametrize(
    ("scenario", "derivatives"),
    [
        ("tts_noise_staircase", "analytic"),
        ("tts_uncertain", "analytic"),
        ("vdv_nominal_staircase", "analytic"),
        ("vdv_uncertain", "autograd"),
    ],
)
def test_the_rknn_step_under_inference_mode_is_bit_identical(scenario, derivatives):
    def make(sc):
        cfg = rk.RKNNConfig(model=ModelConfig(derivatives=derivatives))
        return sc.controller(cfg, batch=2)

    _same(_run(make, scenario, True, 30), _run(make, scenario, False, 30))


@pytest.mark.parametrize("kind", ["nmpc", "pid"])
def test_the_baselines_under_inference_mode_are_bit_identical(kind):
    def make(sc):
        if kind == "nmpc":
            return rk.NMPCController(sc.plant, batch=2, noise_std=tuple(sc.case.noise_std))
        return rk.PIDController(sc.plant, batch=2, noise_std=tuple(sc.case.noise_std))

    _same(_run(make, "tts_noise_staircase", True, 15), _run(make, "tts_noise_staircase", False, 15))


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a fallback to eager torch.func would hide a failure
def test_a_plant_without_hand_partials_steps_the_same_under_inference_mode():
    # the documented torch.func path: f_jac comes from a compiled torch.func graph
    class NoPartials(type(rk.make_plant("three_tank"))):
        f_jac = rk.Plant.f_jac

    def make(sc):
        return rk.RKNNController(NoPartials(), batch=2, noise_std=tuple(sc.case.noise_std))

    _same(_run(make, "tts_noise_staircase", True, 8), _run(make, "tts_noise_staircase", False, 8))


def test_the_state_a_step_leaves_can_be_read_replaced_saved_and_loaded():
    sc = rk.paper("tts_nominal_staircase")
    a = sc.controller(batch=2)
    assert a.inference_mode  # the default
    r = [0.25, 0.2]
    y = torch.tensor([[0.2, 0.18], [0.21, 0.19]], dtype=torch.float64)
    for _ in range(3):
        a.step(y, r)
    assert a.theta.is_inference()  # the documented consequence of the mode
    assert torch.isfinite(a.theta.sum() + a.x_hat.sum())  # reading is fine
    with pytest.raises(RuntimeError, match="[Ii]nference"):
        a.theta[0, 0] = 0.0  # an in-place edit outside the mode is torch's error …
    a.theta = a.theta.clone()  # … a replacement is the way, and the next step takes it
    a.theta[0, 0] = a.theta[0, 0] + 0.0
    a.step(y, r)
    state = a.state_dict()
    assert not state["theta"].is_inference()  # state_dict clones into normal tensors
    b = sc.controller(batch=2)
    b.load_state_dict(state)
    ua, ub = a.step(y, r), b.step(y, r)
    assert torch.equal(ua, ub)
    assert not ua.is_inference()  # what step returns is a normal tensor
    info = dataclasses.asdict(a.info)
    assert torch.isfinite(info["u"]).all()
    for name in ("tts_uncertain", "vdv_noise_staircase"):  # the mode may change between steps
        other = rk.paper(name)
        ctrl = other.controller(batch=2)
        sim = other.simulate(ctrl)
        for mode in (True, False, True):
            ctrl.inference_mode = mode
            assert torch.isfinite(sim.run(3).u).all()
    c = sc.controller(batch=2)
    c.inference_mode = False  # the step as it was: normal tensors, in-place edits allowed
    c.step(y, r)
    c.theta[0, 0] = 0.0
    assert not c.theta.is_inference()


def test_a_compiled_controller_steps_its_first_step_outside_inference_mode(monkeypatch):
    # the compiled graph's inputs (the state step 0 leaves) must be normal tensors
    sc = rk.paper("tts_nominal_staircase")
    ctrl = sc.controller(batch=1)
    seen = []
    ctrl._compiled_core = lambda *args: seen.append(torch.is_inference_mode_enabled()) or ctrl._core(*args)
    core = ctrl._core

    def spy(*args, **kw):
        seen.append(torch.is_inference_mode_enabled())
        return core(*args, **kw)

    monkeypatch.setattr(ctrl, "_core", spy)
    y = torch.tensor([0.2, 0.18], dtype=torch.float64)
    for _ in range(2):
        ctrl.step(y, [0.25, 0.2])
    assert seen[0] is False and not ctrl.theta.is_inference()
    plain = sc.controller(batch=1)
    plain.step(y, [0.25, 0.2])
    assert plain.theta.is_inference()  # the eager step, for contrast


def test_the_run_key_sets_the_controllers_mode_and_the_ab_script_reports_both(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    from rknn_torch.app.compose import compose_config
    from rknn_torch.app.runner import build_simulation

    for value in (True, False):
        sim, _, _ = build_simulation(compose_config(["logger=none", f"inference_mode={str(value).lower()}"]))
        assert sim.controller.inference_mode is value
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "ab.json"
    cmd = [sys.executable, "scripts/bench_ab.py", "--a", "inference_mode=true", "--b", "inference_mode=false"]
    cmd += ["--blocks", "2", "--block-steps", "2", "--warmup", "1", "--out", str(out)]
    subprocess.run(cmd, cwd=root, check=True, capture_output=True, timeout=300)
    res = json.loads(out.read_text())
    assert res["a"] == ["inference_mode=true"] and res["b"] == ["inference_mode=false"]
    assert res["total_ms_a"] > 0 and res["total_ms_b"] > 0
    assert res["total_ratio_b_over_a"] == res["total_ms_b"] / res["total_ms_a"]

"""From ``ops.ONE_BY_ONE_BATCH`` environments on, an eager step evaluates its candidate sets — δu's
box faces, the steady-state target's line-search fractions — one candidate at a time (less memory
at large B). Here the threshold is lowered to 1 so that a small batch takes those paths: every
recorded tensor and counter must equal the batched paths' bit for bit, on the paper's scenarios
(the Van de Vusse staircase runs the reactor's steady-state target, ``controller.retarget``)."""

from __future__ import annotations

import pytest
import torch

import rknn_torch as rk
import rknn_torch.ops as ops

FIELDS = ("y", "y_meas", "u", "u_nn", "du", "theta", "theta_hat", "mu", "F", "x", "x_hat")


@pytest.mark.parametrize("scenario", ["tts_noise_staircase", "vdv_noise_staircase", "vdv_uncertain"])
def test_the_one_candidate_at_a_time_paths_step_the_same_bit_for_bit(scenario, monkeypatch):
    sc = rk.paper(scenario)
    runs = []
    for threshold in (10**9, 1):
        monkeypatch.setattr(ops, "ONE_BY_ONE_BATCH", threshold)
        ctrl = sc.controller(batch=3)
        runs.append(sc.simulate(ctrl, seed=0).run(40))
    if scenario.startswith("vdv"):
        assert sc.controller(batch=1).retarget is not None, (
            "the reactor's runs should use the steady-state target"
        )
    a, b = runs
    for f in FIELDS:
        assert torch.equal(getattr(a, f).nan_to_num(7.0), getattr(b, f).nan_to_num(7.0)), f"{f} differs"
    assert {k: v.tolist() for k, v in a.counters.items()} == {k: v.tolist() for k, v in b.counters.items()}
    assert bool((a.du != 0).any()), "δu should act in the sample"

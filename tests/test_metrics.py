"""Metrics on hand-built trajectories, against plain numpy sums written out here."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import synthetic_trajectory

from rknn_torch.plants import make_plant
from rknn_torch.sim import slice_trajectory
from rknn_torch.sim.metrics import compute_metrics

DT = torch.float64


def test_ise_per_stretch_and_the_early_unsaturated_du_share():
    plant = make_plant("three_tank")  # T_s = 1 s; u in [0, 1e-4] m³/s
    g = np.random.default_rng(3)
    B, T = 2, 50
    y = torch.tensor(g.uniform(0.1, 0.3, (B, T, 2)))
    r = torch.tensor(g.uniform(0.1, 0.3, (B, T, 2)))
    u = torch.tensor(g.uniform(1e-5, 9e-5, (B, T, 2)))
    u[0, 3, 1] = 1e-4  # env 0, step 3: u2 at its upper bound
    u[1, 5, 0] = 0.0  # env 1, step 5: u1 at its lower bound
    u_nn = torch.tensor(g.uniform(1e-5, 9e-5, (B, T, 2)))
    du = torch.tensor(g.uniform(-2e-5, 2e-5, (B, T, 2)))
    stretches = [(0, 20), (20, 35), (35, 50)]
    m = compute_metrics(synthetic_trajectory(y, r, u, u_nn, du), plant, stretches)
    e = (r - y).numpy()
    for q, name in enumerate(("y1", "y2")):
        per = m["outputs"][name]["ise_per_stretch"]
        for k, (a, b) in enumerate(stretches):
            ref = [float(np.sum(e[i, a:b, q] ** 2) * plant.T_s) for i in range(B)]
            assert abs(per["mean"][k] - np.mean(ref)) < 1e-15 and abs(per["worst"][k] - max(ref)) < 1e-15
    early = T // 5  # 10 steps
    for j, name in enumerate(("u1", "u2")):
        refs = []
        for i in range(B):
            skip = {0: 3, 1: 5}[i]  # the saturated step is left out for every input
            vals = [
                abs(du[i, n, j].item()) / (abs(u_nn[i, n, j].item()) + abs(du[i, n, j].item()))
                for n in range(early)
                if n != skip
            ]
            refs.append(sum(vals) / len(vals))
        got = m["inputs"][name]["du_share_early_unsaturated"]
        assert abs(got["mean"] - np.mean(refs)) < 1e-14 and abs(got["worst"] - max(refs)) < 1e-14


def test_the_per_change_ise_of_all_outputs_is_the_scaled_error_vectors():
    plant = make_plant("cstr")  # y_scale (0.1, 1.0): the two outputs weigh differently
    g = np.random.default_rng(5)
    B, T = 3, 40
    y = torch.tensor(g.uniform(0.5, 1.5, (B, T, 2)))
    r = torch.tensor(g.uniform(0.5, 1.5, (B, T, 2)))
    u = torch.tensor(g.uniform(0.2, 0.8, (B, T, 2)))
    stretches = [(0, 10), (10, 25), (25, 40)]
    m = compute_metrics(synthetic_trajectory(y, r, u, u, u), plant, stretches)
    e = (r - y).numpy() / np.array([0.1, 1.0])
    got = m["ise_per_stretch_scaled"]
    for k, (a, b) in enumerate(stretches):
        ref = [sum(float(np.dot(e[i, n], e[i, n])) for n in range(a, b)) * plant.T_s for i in range(B)]
        assert abs(got["mean"][k] - np.mean(ref)) < 1e-12 * max(ref)
        assert abs(got["worst"][k] - max(ref)) < 1e-12 * max(ref)
    # with equal scales its mean over the environments is the per-output means summed (÷ 0.1²)
    tts = make_plant("three_tank")
    mt = compute_metrics(synthetic_trajectory(y * 0.2, r * 0.2, u * 1e-4, u, u), tts, stretches)
    per = mt["outputs"]
    for k in range(len(stretches)):
        assert mt["ise_per_stretch_scaled"]["mean"][k] == pytest.approx(
            (per["y1"]["ise_per_stretch"]["mean"][k] + per["y2"]["ise_per_stretch"]["mean"][k]) / 0.01,
            rel=1e-12,
        )


def test_no_stretch_means_no_per_stretch_ise_and_an_all_saturated_start_gives_share_0():
    plant = make_plant("three_tank")
    B, T = 1, 10
    y = torch.full((B, T, 2), 0.2, dtype=DT)
    u = torch.full((B, T, 2), 1e-4, dtype=DT)  # every step at the bound
    m = compute_metrics(synthetic_trajectory(y, y + 0.01, u, u, u), plant)
    assert "ise_per_stretch" not in m["outputs"]["y1"] and "ise_per_stretch_scaled" not in m
    assert m["inputs"]["u1"]["du_share_early_unsaturated"] == {"mean": 0.0, "worst": 0.0}


def test_slice_trajectory_takes_one_environment_or_a_range():
    g = torch.Generator().manual_seed(0)
    y, r, u, u_nn, du = (torch.rand(4, 6, 2, generator=g, dtype=DT) for _ in range(5))
    tr = synthetic_trajectory(y, r, u, u_nn, du)
    tr.counters["nonfinite_steps"] = torch.tensor([0, 3, 1, 2])
    part = slice_trajectory(tr, 1, 3)
    assert part.batch == 2 and torch.equal(part.y, y[1:3]) and torch.equal(part.du, du[1:3])
    assert part.counters["nonfinite_steps"].tolist() == [3, 1] and torch.equal(part.t, tr.t)
    one = slice_trajectory(tr, 2)
    assert (
        one.batch == 1
        and torch.equal(one.u_nn, u_nn[2:3])
        and one.counters["nonfinite_steps"].tolist() == [1]
    )
    last = slice_trajectory(tr, -1)  # as y[-1]: the last environment, not an empty slice
    assert (
        last.batch == 1 and torch.equal(last.y, y[3:4]) and last.counters["nonfinite_steps"].tolist() == [2]
    )
    for bad in (4, -5):
        with pytest.raises(IndexError, match=f"environment {bad} of a batch of 4"):
            slice_trajectory(tr, bad)

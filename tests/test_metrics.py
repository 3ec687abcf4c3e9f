"""Metrics on hand-built trajectories, against plain numpy sums written out here."""

from __future__ import annotations

import numpy as np
import torch

from rknn_torch.control.protocol import OPERATIONS
from rknn_torch.plants import make_plant
from rknn_torch.sim import Trajectory, slice_trajectory
from rknn_torch.sim.metrics import compute_metrics

DT = torch.float64


def trajectory(y, r, u, u_nn, du) -> Trajectory:
    B, T, Q = y.shape
    z = torch.zeros(B, T, 0, dtype=DT)
    return Trajectory(
        t=torch.arange(T, dtype=DT),
        y=y,
        y_meas=y,
        r=r,
        u=u,
        u_nn=u_nn,
        du=du,
        theta_hat=z,
        theta_true=z,
        F=torch.zeros(B, T, dtype=DT),
        mu=torch.zeros(B, T, dtype=DT),
        theta=torch.zeros(B, T, 1, dtype=DT),
        x=torch.zeros(B, T, 3, dtype=DT),
        x_hat=torch.zeros(B, T, 3, dtype=DT),
        times_ms={k: torch.zeros(T, dtype=DT) for k in (*OPERATIONS, "plant")},
        counters={"nonfinite_steps": torch.zeros(B, dtype=torch.long)},
    )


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
    m = compute_metrics(trajectory(y, r, u, u_nn, du), plant, stretches)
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


def test_no_stretch_means_no_per_stretch_ise_and_an_all_saturated_start_gives_share_0():
    plant = make_plant("three_tank")
    B, T = 1, 10
    y = torch.full((B, T, 2), 0.2, dtype=DT)
    u = torch.full((B, T, 2), 1e-4, dtype=DT)  # every step at the bound
    m = compute_metrics(trajectory(y, y + 0.01, u, u, u), plant)
    assert "ise_per_stretch" not in m["outputs"]["y1"]
    assert m["inputs"]["u1"]["du_share_early_unsaturated"] == {"mean": 0.0, "worst": 0.0}


def test_slice_trajectory_takes_one_environment_or_a_range():
    g = torch.Generator().manual_seed(0)
    y, r, u, u_nn, du = (torch.rand(4, 6, 2, generator=g, dtype=DT) for _ in range(5))
    tr = trajectory(y, r, u, u_nn, du)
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

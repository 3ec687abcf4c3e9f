"""The stress study's draws (scripts/stress.py): feasible, B-independent, reachable.

References: the draws' steady states are checked with scipy's fsolve on the plant's right-hand
side (not the package's Newton), the hold against the eigenvalues of a finite-difference ∂f/∂x,
and reachability by applying each set-point's steady input open loop on the true plant.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import fsolve

from rknn_torch.plants import make_plant

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("stress", ROOT / "scripts" / "stress.py")
stress = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stress)

PLANTS = ("three_tank", "van_de_vusse", "cstr")


@pytest.mark.parametrize("plant_name", PLANTS)
def test_every_drawn_set_point_is_a_steady_state_with_its_inputs_inside_the_margin(plant_name):
    plant = make_plant(plant_name)
    ids = torch.arange(6)
    y, x, u = stress.feasible_levels(plant, ids, 1, 0.05, seed=0)
    lo, hi = np.array(plant.u_min), np.array(plant.u_max)
    us = (u.numpy() - lo) / (hi - lo)
    assert (us >= 0.05 - 1e-12).all() and (us <= 0.95 + 1e-12).all()
    rng = np.array(plant.output_range())
    assert ((y.numpy() >= rng[:, 0]) & (y.numpy() <= rng[:, 1])).all()
    p = plant.nominal_params(1, torch.float64)
    for b in range(6):
        ub = u[b : b + 1]

        def rhs(xv, ub=ub):
            return plant.f(torch.tensor(xv).unsqueeze(0), ub, p)[0].numpy()

        x_ref = fsolve(rhs, x[b].numpy(), xtol=1e-12)
        np.testing.assert_allclose(x[b].numpy(), x_ref, rtol=1e-7, atol=1e-9)
        y_ref = plant.g(torch.tensor(x_ref).unsqueeze(0), ub)[0].numpy()
        np.testing.assert_allclose(y[b].numpy(), y_ref, rtol=1e-7)


def test_an_environments_draws_do_not_depend_on_the_batch():
    plant = make_plant("van_de_vusse")
    small = stress.feasible_levels(plant, torch.arange(3), 2, 0.05, seed=4)
    large = stress.feasible_levels(plant, torch.arange(7), 2, 0.05, seed=4)
    assert torch.equal(small[0], large[0][:3]), "the set-points are counter-based draws: bit-identical"
    for a, b in zip(small[1:], large[1:], strict=True):  # their steady states: a batched Newton solve
        torch.testing.assert_close(a, b[:3], rtol=1e-12, atol=0)


def test_the_hold_covers_four_slowest_open_loop_time_constants():
    plant = make_plant("three_tank")
    x0, u0, ref, holds, hold, tau, u_levels = stress.scenario(plant, 4, 2, 0.05, 4.0, 0, min_hold=10)
    # reference time constant: finite-difference ∂f/∂x at every operating point
    p = plant.nominal_params(1, torch.float64)
    slowest = 0.0
    for b in range(4):
        h = 1e-7
        A = np.zeros((plant.n_x, plant.n_x))
        for i in range(plant.n_x):
            xp, xm = x0[b : b + 1].clone(), x0[b : b + 1].clone()
            xp[0, i] += h
            xm[0, i] -= h
            A[:, i] = ((plant.f(xp, u0[b : b + 1], p) - plant.f(xm, u0[b : b + 1], p)) / (2 * h))[0].numpy()
        slowest = max(slowest, 1.0 / np.abs(np.linalg.eigvals(A).real).min())
    assert tau == pytest.approx(slowest, rel=1e-4)
    assert hold == int(np.ceil(4.0 * slowest / plant.T_s))
    assert ref.shape == (4, 3 * hold, plant.n_y) and holds[-1] == (2 * hold, 3 * hold)
    assert torch.equal(ref[:, 0], plant.g(x0, u0)) or torch.allclose(ref[:, 0], plant.g(x0, u0), rtol=1e-9)
    assert u_levels.shape == (3, 4, plant.n_u) and torch.equal(u_levels[0], u0)


def test_the_feedforward_check_reaches_every_van_de_vusse_set_point(tmp_path):
    """The study's Van de Vusse set-points can be reached in their hold: the steady inputs applied
    open loop take the true plant there (what makes the closed-loop failures the controller's)."""
    rows = stress.main(
        ["--plants", "van_de_vusse", "--cases", "nominal", "--batch", "8", "--controller", "feedforward"]
        + ["--out", str(tmp_path)]
    )
    assert rows[0]["reach_all"] == 1.0 and rows[0]["permanent_failures"] == 0
    assert (tmp_path / "stress.md").read_text().count("| feedforward | van_de_vusse | nominal | 8 |") == 1

"""The selection's held-output veto (``pretrain.validate_held``): staircases that hold one output at
its initial level while the others step, and no candidate holding it worse than the cold start.

Checked against the plant's own equations (every level of a held staircase is a steady state with
its inputs inside their bounds, found here by scipy, independent of the pretraining's Newton
solve), against the excess written out by hand, and through the selection with the veto forced.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares
from test_pretrain import compose_cfg, plain
from test_pretrain_shift import TINY  # the CSTR at toy sizes

import rknn_torch.app.pretrain as pt
from rknn_torch.app.pretrain import select
from rknn_torch.app.runner import ConfigError
from rknn_torch.plants import make_plant


def _held_scenario(plant_name: str, n: int = 6, steps: int = 400):
    cfg = plain(compose_cfg("pretrain", [f"plant={plant_name}", "logger=none"]))
    st = pt.settings_of({**cfg, "pretrain": {**cfg["pretrain"], "hold_min": 20, "hold_max": 60}})
    plant = make_plant(plant_name)
    lo, hi = pt.operating_range(plant, cfg["plant"], st.range_margin)
    ids = torch.arange(n) + select.HELD_ENV_OFFSET
    held = torch.arange(n) % plant.n_y
    return plant, st, pt.random_scenario(plant, lo, hi, steps, 1, ids, st, held), held


@pytest.mark.parametrize("plant_name", ["three_tank", "cstr"])
def test_a_held_staircase_keeps_one_output_at_its_initial_level_and_steps_the_others(plant_name):
    plant, _, scen, held = _held_scenario(plant_name)
    y0 = plant.g(scen.x0, plant.unscale_u(scen.u0))  # the initial steady state's output
    for b in range(scen.reference.shape[0]):
        q = int(held[b])
        ref = scen.reference[b]
        assert torch.allclose(ref[:, q], y0[b, q].expand(ref.shape[0]), rtol=0, atol=1e-12)
        others = [j for j in range(plant.n_y) if j != q]
        assert bool((ref[1:, others] != ref[:-1, others]).any()), "the other outputs never step"


def test_every_level_of_a_held_staircase_is_a_feasible_steady_state():
    """scipy's least squares on f(x, u) = 0, g(x) = r from the documented steady state: a solution
    with the inputs inside their bounds (2 % margin), for every distinct level."""
    plant, st, scen, _ = _held_scenario("three_tank", n=4)
    p = plant.nominal_params(1, torch.float64)
    x_ss, u_ss = plant.steady_state(1, torch.float64)
    lo_u, hi_u = np.array(plant.u_min), np.array(plant.u_max)
    m = st.u_margin * (hi_u - lo_u)
    for b in range(scen.reference.shape[0]):
        for r in torch.unique(scen.reference[b], dim=0):

            def fun(z, r=r):
                x = torch.as_tensor(z[: plant.n_x])[None]
                u = torch.as_tensor(z[plant.n_x :])[None]
                return torch.cat([plant.f(x, u, p)[0], plant.g(x, u)[0] - r]).numpy()

            z0 = np.concatenate([x_ss[0].numpy(), u_ss[0].numpy()])
            lb = np.concatenate([np.full(plant.n_x, -np.inf), lo_u + m])
            ub = np.concatenate([np.full(plant.n_x, np.inf), hi_u - m])
            sol = least_squares(
                fun, np.clip(z0, lb + 1e-12, ub - 1e-12), bounds=(lb, ub), xtol=1e-15, ftol=1e-15, gtol=1e-15
            )
            assert np.abs(sol.fun).max() < 1e-6, (b, r, sol.fun)


def test_without_held_outputs_the_staircases_are_unchanged():
    cfg = plain(compose_cfg("pretrain", ["plant=cstr", "logger=none"]))
    st = pt.settings_of(cfg)
    plant = make_plant("cstr")
    lo, hi = pt.operating_range(plant, cfg["plant"], st.range_margin)
    ids = torch.arange(5) + select.VALIDATION_ENV_OFFSET
    a = pt.random_scenario(plant, lo, hi, 200, 1, ids, st)
    b = pt.random_scenario(plant, lo, hi, 200, 1, ids, st, torch.full((5,), -1))
    assert torch.equal(a.reference, b.reference) and torch.equal(a.x0, b.x0) and torch.equal(a.u0, b.u0)


def test_the_held_excess_compares_the_held_output_alone():
    # (C = 3 candidates, n = 4 environments, Q = 2 outputs); environments 0, 1, 3 hold 0, 1, 1
    full = torch.tensor(
        [
            [[1.0, 9.0], [5.0, 2.0], [7.0, 7.0], [3.0, 4.0]],  # the cold start
            [[1.5, 90.0], [5.0, 2.0], [700.0, 700.0], [3.0, 4.0]],  # worse in a stepping output only
            [[1.0, 9.0], [5.0, 5.0], [7.0, 7.0], [3.0, 3.0]],  # worse in environment 1's held y2
        ],
        dtype=torch.float64,
    )
    held = torch.tensor([0, 1, -1, 1])
    # the cold start's ISE of each held output, mean over the environments holding that output
    mean_y1, mean_y2 = 1.0, (2.0 + 4.0) / 2
    expected = [
        0.0,
        max((1.5 - 1.0) / (1.0 + mean_y1), 0.0, 0.0),
        max(0.0, (5.0 - 2.0) / (2.0 + mean_y2), (3.0 - 4.0) / (4.0 + mean_y2)),
    ]
    assert torch.allclose(pt.held_excess(full, held), torch.tensor(expected, dtype=torch.float64))
    assert torch.equal(pt.held_excess(full, torch.full((4,), -1)), torch.zeros(3, dtype=torch.float64))


def test_the_veto_refuses_a_candidate_that_holds_an_output_worse(tmp_path, monkeypatch):
    calls = []

    def worse(full, held):  # every candidate but the cold start holds an output 10 % worse
        calls.append((full.shape, held.clone()))
        out = torch.full((full.shape[0],), 0.10, dtype=full.dtype)
        out[0] = 0.0
        return out

    monkeypatch.setattr(select, "held_excess", worse)
    pt.pretrain(
        compose_cfg("pretrain", [*TINY, "pretrain.validate_held=3", "pretrain.select_min_gain=0"]),
        tmp_path,
        quiet=True,
    )
    ((shape, held),) = calls
    assert shape[1] == 3 and held.tolist() == [0, 1, 0]  # three staircases, the outputs in turn
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["warm_equals_cold"] is True
    rows = summary["validation"]["candidates"]
    assert all(r["held_excess"] == pytest.approx(0.10) for r in rows[1:])
    assert all("holds an output worse by more than 5 % while the others step" in r["why"] for r in rows[1:])


def test_with_no_held_staircases_the_veto_does_not_run(tmp_path, monkeypatch):
    def boom(*_):
        raise AssertionError("held_excess ran with validate_held=0")

    monkeypatch.setattr(select, "held_excess", boom)
    pt.pretrain(compose_cfg("pretrain", [*TINY, "pretrain.validate_held=0"]), tmp_path, quiet=True)
    rows = json.loads((tmp_path / "summary.json").read_text())["validation"]["candidates"]
    assert all("held_excess" not in r for r in rows)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["pretrain.validate_held=-1"], r"pretrain\.validate_held: must be a count ≥ 0"),
    ],
)
def test_a_bad_held_count_is_refused_before_work(tmp_path, overrides, message):
    with pytest.raises(ConfigError, match=message):
        pt.pretrain(compose_cfg("pretrain", [*TINY, *overrides]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()


def test_the_printed_summary_writes_a_huge_held_excess_with_an_exponent(tmp_path):
    # a cold start that holds the output exactly (ISE 0 in every environment holding it): the
    # excess is divided by the smallest float, and a fixed-point percentage would run to 300 digits
    row = {"fitness": 0.5, "ise_ratio": [1.0], "eligible": False, "ise": [1e-3], "du_share": [0.1]}
    rows = [
        {**row, "candidate": "cold", "eligible": True, "worst_excess": 0.0, "held_excess": 0.0},
        {**row, "candidate": "fit, W x 1", "worst_excess": 0.104, "held_excess": 1.95e300, "why": "held"},
    ]
    summary = {
        "plant": "cstr",
        "wall_s": 1.0,
        "rounds": [],
        "validation": {"candidates": rows, "chosen": "cold"},
    }
    text = pt.format_summary(summary, tmp_path / "controller.pt")
    assert "held output +1.95e+302 %" in text and "worst environment +10 %" in text
    assert "held output +0 %" in text and max(len(line) for line in text.splitlines()) < 300

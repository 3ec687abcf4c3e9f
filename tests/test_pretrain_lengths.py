"""The pretraining's run lengths: ``pretrain.steps``, ``validate_steps``, ``hold_min``, ``hold_max``,
each set in the section, else by the plant (``plant.pretrain_steps``, ``plant.pretrain_hold``),
else the generic defaults; and the summary's note when every hold is shorter than the plant's
slowest open-loop time constant (docs/pretraining.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_pretrain import compose_cfg, plain

import rknn_torch.app.pretrain as pt
from rknn_torch.app.pretrain import run
from rknn_torch.app.runner import ConfigError
from rknn_torch.plants import make_plant
from rknn_torch.plants.steady import slowest_time_constant

GENERIC = {"steps": 300, "validate_steps": 240, "hold_min": 40, "hold_max": 100}
TINY = [
    "logger=none",
    "pretrain.batch=4",
    "pretrain.fit_samples=64",
    "pretrain.fit_iterations=1",
    "pretrain.validate_batch=2",
]


def lengths(*overrides: str) -> dict:
    st = pt.settings_of(plain(compose_cfg("pretrain", list(overrides))))
    return {k: getattr(st, k) for k in GENERIC}


def test_the_plant_sets_what_the_section_leaves_null_and_the_section_wins():
    assert pt.RUN_LENGTHS == GENERIC
    # the CSTR and the reactor set nothing: the generic lengths
    assert lengths("plant=cstr") == GENERIC and lengths("plant=van_de_vusse") == GENERIC
    # the three tanks (conf/plant/three_tank.yaml): holds of 40–800 steps in runs of 900
    assert lengths("plant=three_tank") == {
        "steps": 900,
        "validate_steps": 900,
        "hold_min": 40,
        "hold_max": 800,
    }
    assert lengths("plant=three_tank", "pretrain.hold_max=200", "pretrain.validate_steps=50") == {
        "steps": 900,
        "validate_steps": 50,
        "hold_min": 40,
        "hold_max": 200,
    }
    assert lengths("plant=three_tank", "plant.pretrain_hold=null", "plant.pretrain_steps=null") == GENERIC
    assert lengths("plant=cstr", "plant.pretrain_hold=[5,9]", "plant.pretrain_steps=77") == {
        "steps": 77,
        "validate_steps": 77,
        "hold_min": 5,
        "hold_max": 9,
    }


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["plant.pretrain_hold=[50,10]"], r"plant\.pretrain_hold: must be null or \[min, max\] steps"),
        (["plant.pretrain_hold=[0,10]"], r"plant\.pretrain_hold: .* got \[0, 10\]"),
        (["plant.pretrain_hold=[10]"], r"plant\.pretrain_hold: .* got \[10\]"),
        (["plant.pretrain_steps=0"], r"plant\.pretrain_steps: must be null or ≥ 1 steps, got 0"),
        # a plant's holds the section's hold_min contradicts: the message says whose value is whose
        (
            ["plant.pretrain_hold=[5,9]", "pretrain.hold_min=20"],
            r"pretrain\.hold_min: must be in \[1, hold_max = 9 \(from plant\.pretrain_hold\)\], got 20$",
        ),
        (
            ["plant=three_tank", "pretrain.hold_max=30"],
            r"pretrain\.hold_min: must be in \[1, hold_max = 30\], got 40 \(from plant\.pretrain_hold\)$",
        ),
        (
            ["pretrain.hold_max=0"],
            r"pretrain\.hold_min: must be in \[1, hold_max = 0\], got 40 \(from the default\)$",
        ),
    ],
)
def test_malformed_lengths_are_refused_before_any_work(overrides, message, tmp_path):
    with pytest.raises(ConfigError, match=message):
        pt.pretrain(compose_cfg("pretrain", ["plant=cstr", *TINY, *overrides]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()


def test_plant_values_from_python_are_checked_as_counts():
    """Through Hydra the schema types them; a plant configuration built in Python is checked too."""
    ok = pt.resolve_run_lengths({}, {"pretrain_hold": (np.int64(5), 9), "pretrain_steps": np.int64(70)})
    assert ok == {"steps": 70, "validate_steps": 70, "hold_min": 5, "hold_max": 9}
    assert all(type(v) is int for v in ok.values())
    for bad in (
        {"pretrain_steps": True},
        {"pretrain_hold": (True, True)},
        {"pretrain_hold": 40},
        {"pretrain_hold": [4.0, 9]},
    ):
        with pytest.raises(ConfigError, match=r"plant\.pretrain_(steps|hold): must be null"):
            pt.resolve_run_lengths({}, bad)


def test_unresolved_settings_are_refused_by_the_scenario_sampler():
    plant = make_plant("cstr")
    with pytest.raises(ValueError, match=r"hold_min / hold_max are null; resolve them with settings_of"):
        pt.random_scenario(plant, [0.6, 137.0], [0.9, 140.0], 10, 1, torch.arange(2), pt.PretrainSettings())


def test_the_checkpoint_records_the_lengths_it_ran_with(tmp_path):
    cfg = compose_cfg(
        "pretrain", ["plant=three_tank", *TINY, "pretrain.steps=30", "pretrain.validate_steps=12"]
    )
    pt.pretrain(cfg, tmp_path, quiet=True)
    saved = torch.load(tmp_path / "controller.pt", weights_only=False)["config"]["pretrain"]
    assert {k: saved[k] for k in GENERIC} == {
        "steps": 30,
        "validate_steps": 12,
        "hold_min": 40,
        "hold_max": 800,
    }
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "hold_note" not in summary  # 800 steps are longer than the tanks' time constant


def test_the_summary_says_when_every_hold_is_shorter_than_the_slowest_time_constant(tmp_path):
    plant = make_plant("three_tank")
    tau = slowest_time_constant(plant, *plant.steady_state(1, torch.float64)) / plant.T_s  # ≈ 169 steps
    cfg = compose_cfg(
        "pretrain",
        [
            "plant=three_tank",
            *TINY,
            "pretrain.steps=30",
            "pretrain.validate_steps=12",
            "pretrain.hold_max=100",
        ],
    )
    path = pt.pretrain(cfg, tmp_path, quiet=True)
    summary = json.loads((tmp_path / "summary.json").read_text())
    note = summary["hold_note"]
    assert "at most pretrain.hold_max = 100 steps" in note and f"({tau:.0f} steps" in note
    assert f"\n  {note}\n" in pt.format_summary(summary, path)  # the printed summary
    # the CSTR's slowest time constant, 0.063 h = 12.6 steps of 0.005 h, is shorter than its
    # 100-step holds, longer than 10-step ones: the note counts in steps, not in hours
    cstr = make_plant("cstr")
    assert run._hold_note(cstr, pt.settings_of(plain(compose_cfg("pretrain", ["plant=cstr"])))) is None
    short = run._hold_note(
        cstr, pt.settings_of(plain(compose_cfg("pretrain", ["plant=cstr", "pretrain.hold_max=10"])))
    )
    assert short is not None and "(13 steps at its documented steady state)" in short


@pytest.mark.parametrize("name", ["three_tank", "cstr", "van_de_vusse"])
def test_the_slowest_time_constant_is_that_of_the_finite_difference_jacobian(name):
    """Against numpy's eigenvalues of ∂f/∂x by central differences of the plant's own f."""
    plant = make_plant(name)
    x, u = plant.steady_state(1, torch.float64)
    p = plant.nominal_params(1, torch.float64, "cpu")
    n = plant.n_x
    a = np.zeros((n, n))
    for j in range(n):
        h = 1e-6 * max(1.0, abs(float(x[0, j])))
        xp, xm = x.clone(), x.clone()
        xp[0, j] += h
        xm[0, j] -= h
        a[:, j] = ((plant.f(xp, u, p) - plant.f(xm, u, p))[0] / (2 * h)).numpy()
    ref = 1.0 / np.abs(np.linalg.eigvals(a).real).min()
    assert slowest_time_constant(plant, x, u) == pytest.approx(ref, rel=1e-6)

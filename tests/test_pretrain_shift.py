"""The selection's parameter-shift veto (rknn_torch.app.pretrain: ``pretrain.validate_param_shift``).

A fitted network learns where the nominal model's inputs rest; with the veto, a candidate must
also be no worse than the cold start on the validation staircases with the truth's uncertain
parameters shifted toward both ends of their documented range (to the ends at shift 1). Checked: the shifted truth holds the values
written out here, the loops that use it run the plant's estimator and no other loop does, and
the veto (not the nominal ranking) decides where the two disagree.
"""

from __future__ import annotations

import json

import pytest
import torch
from helpers import spy_pretrain_loops
from test_pretrain import compose_cfg

import rknn_torch.app.pretrain as pt
from rknn_torch.app.pretrain import select
from rknn_torch.app.runner import ConfigError
from rknn_torch.checkpoint import read_controller
from rknn_torch.plants import make_plant

TINY = [
    "logger=none",
    "plant=cstr",
    "pretrain.batch=4",
    "pretrain.steps=20",
    "pretrain.fit_samples=40",
    "pretrain.fit_iterations=2",
    "pretrain.validate_batch=4",
    "pretrain.validate_steps=20",
    "pretrain.select_scales=[0,1]",
]


def test_shifted_params_hold_each_uncertain_parameter_on_both_sides_of_its_range_centre():
    plant = make_plant("cstr")
    laws = {"beta": {"offset": 1.0, "amplitude": 0.1, "period": 2.0}}
    p = pt.shifted_params(plant, laws, 0.5, torch.tensor([0, 1, 2, 7]))
    j = plant.param_names.index("beta")
    assert p[:, j].tolist() == pytest.approx([1.05, 0.95, 1.05, 0.95], abs=1e-15)
    others = [i for i in range(plant.n_p) if i != j]
    assert torch.equal(p[:, others], plant.nominal_params(4, torch.float64)[:, others])


def test_the_shifted_validation_runs_the_candidates_on_the_shifted_truth_with_the_estimator(
    tmp_path, monkeypatch
):
    calls = []
    make_loop = pt.make_loop

    def spy(plain, plant, scen, ids, theta0, params=None, known=False, prior=None):
        loop = make_loop(plain, plant, scen, ids, theta0, params, known, prior)
        calls.append((ids.clone(), params, list(plain["case"]["estimate"]), loop, theta0))
        return loop

    spy_pretrain_loops(monkeypatch, spy)
    pt.pretrain(compose_cfg("pretrain", [*TINY, "pretrain.validate_param_shift=0.5"]), tmp_path, quiet=True)
    j = make_plant("cstr").param_names.index("beta")
    shifted = [c for c in calls if c[1] is not None]
    plain = [c for c in calls if c[1] is None]
    # the candidates' loop and the configured network's cold start (a loop of its own), shifted
    assert len(shifted) == 2, [c[0].shape for c in calls]
    # … with the same candidates (Θ0, row for row) as the nominal validation's two loops
    nominal_val = [  # (not the held-output staircases' loops, pretrain.validate_held)
        c
        for c in plain
        if c[4] is not None
        and bool(((c[0] >= select.VALIDATION_ENV_OFFSET) & (c[0] < select.HELD_ENV_OFFSET)).all())
    ]
    assert len(nominal_val) == 2
    for (ids_s, _, _, _, th_s), (ids_n, _, _, _, th_n) in zip(shifted, nominal_val, strict=True):
        assert torch.equal(ids_s, ids_n) and torch.equal(th_s, th_n)
    for ids, _, est, loop, _ in shifted:
        assert est == ["beta"] and loop.controller.estimated == ("beta",)
        expect = torch.tensor([1.05 if i % 2 == 0 else 0.95 for i in ids.tolist()], dtype=torch.float64)
        torch.testing.assert_close(loop.sim.params[:, j], expect, rtol=0, atol=1e-15)
    for _, _, est, loop, _ in plain:  # collection and the nominal validation: nominal truth, no estimator
        assert est == [] and loop.controller.estimated == ()
        assert bool((loop.sim.params[:, j] == 1.0).all())
    summary = json.loads((tmp_path / "summary.json").read_text())
    rows = summary["validation"]["candidates"]
    assert all(len(r["shifted_ise_ratio"]) == 2 for r in rows)
    assert "parameters shifted: ISE ÷ cold" in pt.format_summary(summary, tmp_path / "controller.pt")


def test_without_the_setting_no_loop_is_shifted(tmp_path, monkeypatch):
    seen = []
    make_loop = pt.make_loop

    def spy(plain, plant, scen, ids, theta0, params=None, known=False, prior=None):
        seen.append(params)
        return make_loop(plain, plant, scen, ids, theta0, params, known, prior)

    spy_pretrain_loops(monkeypatch, spy)
    pt.pretrain(compose_cfg("pretrain", TINY), tmp_path, quiet=True)
    assert seen and all(p is None for p in seen)
    rows = json.loads((tmp_path / "summary.json").read_text())["validation"]["candidates"]
    assert not any("shifted_ise_ratio" in r for r in rows)


@pytest.mark.parametrize("worse", [False, True])
def test_the_veto_refuses_a_candidate_that_is_worse_with_the_parameters_shifted(tmp_path, monkeypatch, worse):
    """Every candidate ties with the cold start but the last halves the δu share: it wins, unless
    its ISE doubles with the parameters shifted."""
    run = select._run_candidates

    def fake(plain, plant, scen, ids, cands, st, tick, base_plain=None, params=None, base_cold=None):
        ise, share, full, base = run(plain, plant, scen, ids, cands, st, tick, base_plain, params, base_cold)
        ise, share, full = (
            ise[:1].expand_as(ise).clone(),
            share[:1].expand_as(share).clone(),
            full[:1].expand_as(full).clone(),
        )
        share[-1] *= 0.5
        if params is not None and worse:
            ise[-1] *= 2.0
            full[-1] *= 2.0
        return ise, share, full, base

    monkeypatch.setattr(select, "_run_candidates", fake)
    pt.pretrain(compose_cfg("pretrain", [*TINY, "pretrain.validate_param_shift=1"]), tmp_path, quiet=True)
    v = json.loads((tmp_path / "summary.json").read_text())["validation"]
    last = v["candidates"][-1]
    assert last["candidate"] == "fit from pi, W x 1"
    assert v["chosen"] == ("cold" if worse else last["candidate"]), v["chosen"]
    assert last["eligible"] is not worse
    shifted_why = (
        "with the uncertain parameters shifted, early ISE above the cold start's; "
        "with the uncertain parameters shifted, worse in one environment by more than 5 %"
    )
    assert last["why"] == (shifted_why if worse else ""), last["why"]
    if worse:
        assert last["shifted_ise_ratio"] == pytest.approx([2.0, 2.0])


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ["pretrain.validate_param_shift=-0.1"],
            r"pretrain\.validate_param_shift: must be in \[0, 1\], got -0\.1",
        ),
        (
            ["pretrain.validate_param_shift=1.5"],
            r"pretrain\.validate_param_shift: must be in \[0, 1\], got 1\.5",
        ),
        (
            ["pretrain.validate_param_shift=0.5", "plant.uncertain_estimate=[]"],
            r"plant 'cstr' names no parameters to estimate \(plant\.uncertain_estimate\)",
        ),
        (
            ["pretrain.validate_param_shift=0.5", "pretrain.validate_batch=1"],
            r"pretrain\.validate_batch: must be ≥ 2 with validate_param_shift > 0",
        ),
        (
            ["pretrain.validate_param_shift=0.5", "+plant.uncertain.nope={offset: 1.0, amplitude: 0.1}"],
            r"'nope' \(plant\.uncertain\) is not a parameter of plant 'cstr'",
        ),
        (
            ["pretrain.validate_param_shift=0.5", "plant.uncertain_estimate=[k0_ab]"],
            r"plant\.uncertain_estimate: parameter 'k0_ab' of plant 'cstr' is not estimable",
        ),
        (
            ["pretrain.validate_param_shift=0.5", "+plant.uncertain.beta.kind=wave"],
            r"plant\.uncertain\.beta: parameter law: kind must be one of",
        ),
        (["estimator.params=[beta]"], r"estimator\.params: pretraining runs on the nominal model"),
    ],
)
def test_a_bad_shift_setting_is_refused_before_work(tmp_path, overrides, message):
    with pytest.raises(ConfigError, match=message):
        pt.pretrain(compose_cfg("pretrain", [*TINY, *overrides]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()


@pytest.mark.parametrize(
    "law, centre, half",
    [
        ({"offset": 0.52, "amplitude": 0.28, "period": 150.0}, 0.52, 0.28),  # sinusoid: offset ± |a|
        ({"offset": 1.0, "amplitude": -0.2, "kind": "sinusoid"}, 1.0, 0.2),
        ({"offset": 5.0, "amplitude": 0.5, "kind": "step", "start": 3.0}, 5.25, 0.25),  # [5, 5.5]
        ({"offset": 1.0, "amplitude": -0.1, "kind": "ramp", "duration": 2.0}, 0.95, 0.05),  # [0.9, 1]
    ],
)
def test_a_laws_range_is_the_span_of_the_values_it_takes(law, centre, half):
    from rknn_torch.scenarios.cases import ParameterLaw

    c, h = pt.law_range(law)
    assert (c, h) == pytest.approx((centre, half), abs=1e-15)
    lw = ParameterLaw(**law)  # the law itself, sampled densely, spans [c − h, c + h]
    values = [lw(0.002 * k) for k in range(200_001)]  # t in [0, 400]
    assert min(values) == pytest.approx(c - h, abs=1e-5) and max(values) == pytest.approx(c + h, abs=1e-5)


def test_a_shift_on_a_plant_without_uncertain_parameters_is_refused():
    """A plant of one's own need not document any (a built-in plant's laws cannot be removed by
    an override, so the check is called on the composed configuration directly)."""
    from test_pretrain import plain

    cfg = plain(compose_cfg("pretrain", [*TINY, "pretrain.validate_param_shift=0.5"]))
    cfg["plant"]["uncertain"] = {}
    with pytest.raises(
        ConfigError, match=r"plant 'cstr' documents no uncertain parameters \(plant\.uncertain\)"
    ):
        pt.validate_pretrain(cfg)


def test_the_veto_leaves_the_nominal_selection_as_it_was(tmp_path, monkeypatch):
    """With a shifted pass that every candidate passes, the nominal rows and the checkpoint are
    those of a pretraining without the setting, to the bit."""
    run = select._run_candidates

    def passing(*args, params=None, **kwargs):
        ise, share, full, base = run(*args, **kwargs)  # the nominal loops again: every ratio 1 or better …
        if params is not None:  # … but as the shifted pass, with every candidate the cold start's equal
            ise, share, full = (t[:1].expand_as(t).clone() for t in (ise, share, full))
        return ise, share, full, base

    monkeypatch.setattr(select, "_run_candidates", passing)
    out = {}
    for shift in (0.0, 0.5):
        d = tmp_path / f"s{shift}"
        pt.pretrain(compose_cfg("pretrain", [*TINY, f"pretrain.validate_param_shift={shift}"]), d, quiet=True)
        out[shift] = (
            json.loads((d / "summary.json").read_text())["validation"],
            read_controller(d / "controller.pt"),
        )
    keys = ("candidate", "fitness", "ise_ratio", "eligible", "ise", "worst_excess", "why", "du_share")
    assert [{k: r[k] for k in keys} for r in out[0.0][0]["candidates"]] == [
        {k: r[k] for k in keys} for r in out[0.5][0]["candidates"]
    ]
    assert out[0.0][0]["chosen"] == out[0.5][0]["chosen"]
    assert torch.equal(out[0.0][1]["theta"], out[0.5][1]["theta"])

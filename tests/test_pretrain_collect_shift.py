"""Pretraining across the documented parameter range (``pretrain.collect_param_shift``) and the
parameter-estimate features ``th_<name>`` that let the network tell the draws apart.

Checked against references written out here or computed independently: the draws are uniform on
the range (a Kolmogorov–Smirnov test), the collecting loop's truth and model both hold them, the
recorded samples reproduce the loop's own objective with them (so the fit sees each draw's
model, not the nominal one), the feature is θ̂ relative to its nominal value, and a setting
that is left at 0 changes nothing.
"""

from __future__ import annotations

import json

import pytest
import torch
from helpers import spy_pretrain_loops
from scipy import stats
from test_pretrain import compose_cfg, plain
from test_pretrain_shift import TINY  # the CSTR at toy sizes

import rknn_torch.app.pretrain as pt
from rknn_torch.app.pretrain import collecting, select
from rknn_torch.app.runner import ConfigError
from rknn_torch.checkpoint import read_controller
from rknn_torch.control.features import FeatureSpec, relative_params
from rknn_torch.control.objective import objective
from rknn_torch.estimation.observer import Observer
from rknn_torch.plants import make_plant

BETA = {"beta": {"offset": 1.0, "amplitude": 0.1, "period": 2.0}}


def test_the_draws_are_uniform_on_the_scaled_range_and_independent_of_the_batch():
    plant = make_plant("cstr")
    j = plant.param_names.index("beta")
    ids = torch.arange(4000)
    p = pt.collected_params(plant, BETA, 0.5, 1, ids)
    beta = p[:, j]
    assert float(beta.min()) >= 0.95 and float(beta.max()) <= 1.05
    # uniform on [0.95, 1.05]: Kolmogorov–Smirnov against scipy's uniform law
    assert stats.kstest(beta.numpy(), stats.uniform(loc=0.95, scale=0.1).cdf).pvalue > 1e-3
    others = [i for i in range(plant.n_p) if i != j]
    assert torch.equal(p[:, others], plant.nominal_params(4000, torch.float64)[:, others])
    # environment i's draw does not depend on how many environments there are
    assert torch.equal(pt.collected_params(plant, BETA, 0.5, 1, ids[7:12]), p[7:12])
    # another seed, other draws; shift 0, the nominal value
    assert not torch.equal(pt.collected_params(plant, BETA, 0.5, 2, ids[:8]), p[:8])
    assert bool((pt.collected_params(plant, BETA, 0.0, 1, ids[:8])[:, j] == 1.0).all())


def _spy_loops(monkeypatch) -> list:
    calls = []
    make_loop = pt.make_loop

    def spy(plain_cfg, plant, scen, ids, theta0, params=None, known=False, prior=None):
        loop = make_loop(plain_cfg, plant, scen, ids, theta0, params, known, prior)
        calls.append((ids.clone(), params, known, loop))
        return loop

    spy_pretrain_loops(monkeypatch, spy)
    return calls


def test_the_collecting_loop_runs_the_drawn_parameters_and_its_model_knows_them(tmp_path, monkeypatch):
    calls = _spy_loops(monkeypatch)
    pt.pretrain(compose_cfg("pretrain", [*TINY, "pretrain.collect_param_shift=1"]), tmp_path, quiet=True)
    plant = make_plant("cstr")
    j = plant.param_names.index("beta")
    collected = [c for c in calls if bool((c[0] < select.VALIDATION_ENV_OFFSET).all())]
    assert len(collected) == 1
    ids, params, known, loop = collected[0]
    expect = pt.collected_params(plant, BETA, 1.0, 1, ids)  # seed 1, round 0
    assert known and torch.equal(params, expect)
    assert torch.equal(loop.sim.params, expect)  # the truth …
    assert torch.equal(loop.controller.p_hat, expect)  # … and the model's θ̂, without an estimator
    assert loop.controller.estimated == ()
    assert float(expect[:, j].min()) < 0.97 and float(expect[:, j].max()) > 1.03  # spread over the range
    for v_ids, v_params, _, v_loop in calls:  # the validation: the nominal model
        if bool((v_ids >= select.VALIDATION_ENV_OFFSET).all()):
            assert v_params is None and bool((v_loop.sim.params[:, j] == 1.0).all())
    summary = json.loads((tmp_path / "summary.json").read_text())
    # the PI start's network reads the drawn parameter (its fits are the candidates)
    assert "th_beta" in loop.controller.features.names and "th_beta" in summary["network_note"]
    note = summary["param_note"]
    assert note.startswith("collected with the uncertain parameters drawn in centre ± 1·half-width")
    # … and says whether the saved network (here: whichever the selection kept) reads the draws
    saved = read_controller(tmp_path / "controller.pt")["features"]
    assert ("th_beta" in saved) == note.endswith("the saved network reads them as th_beta"), (saved, note)
    assert note in pt.format_summary(summary, tmp_path / "controller.pt")


@pytest.mark.parametrize(
    "overrides, reads",
    [
        (["pretrain.fit_start=cold", "pretrain.validate_batch=0"], False),  # the configured network
        (["pretrain.validate_batch=0"], True),  # the PI start's fit, kept as is
        (["pretrain.select_min_gain=0.99"], False),  # nothing qualifies: the configured cold start is saved
    ],
)
def test_the_summary_says_whether_the_saved_network_reads_the_draws(tmp_path, overrides, reads):
    pt.pretrain(
        compose_cfg("pretrain", [*TINY, "pretrain.collect_param_shift=1", *overrides]), tmp_path, quiet=True
    )
    note = json.loads((tmp_path / "summary.json").read_text())["param_note"]
    saved = read_controller(tmp_path / "controller.pt")["features"]
    assert ("th_beta" in saved) is reads, saved
    if reads:
        assert note.endswith("the saved network reads them as th_beta")
    else:
        assert note.endswith(
            "the saved network reads none of them (the configured network's cold start, or a fit without "
            "th_<name> features: list them in controller.features, or use pretrain.fit_start=pi)"
        )


def test_the_recorded_samples_reproduce_the_loops_objective_with_the_drawn_parameters():
    """The fit sees each environment's own model: F of a sample at the loop's u⁻ is the loop's F
    with the drawn β, and not the nominal model's."""
    cfg = plain(compose_cfg("pretrain", [*TINY, "controller.features=[y1,y2,e1,e2,th_beta]"]))
    st = pt.settings_of({**cfg, "pretrain": {**cfg["pretrain"], "batch": 3, "steps": 15}})
    plant = make_plant("cstr")
    lo, hi = pt.operating_range(plant, cfg["plant"], st.range_margin)
    ids = torch.arange(3)
    scen = pt.random_scenario(plant, lo, hi, 15, 1, ids, st)
    params = pt.collected_params(plant, BETA, 1.0, 1, ids)
    loop = pt.make_loop(cfg, plant, scen, ids, None, params, known=True)
    traj, samples = pt.collect(loop, 15)
    ctrl = loop.controller
    c = samples.c.reshape(3, 15, -1)
    # the th_beta column is (θ̂ − θ_nom)/|θ_nom| = β − 1 (the nominal β is 1)
    torch.testing.assert_close(
        c[:, :, -1],
        (params[:, plant.param_names.index("beta")] - 1.0)[:, None].expand(3, 15),
        rtol=0,
        atol=1e-15,
    )
    nominal = pt.Samples(c=samples.c, x=samples.x, p=plant.nominal_params(45, torch.float64), r=samples.r)
    for n in (1, 7, 14):
        rows = torch.arange(3) * 15 + n
        u_minus = ctrl.network.control(traj.theta[:, n - 1], c[:, n])
        prob, _ = samples.problem(ctrl, rows)
        torch.testing.assert_close(objective(prob.residual(u_minus)), traj.F[:, n], rtol=1e-10, atol=1e-14)
        prob_nom, _ = nominal.problem(ctrl, rows)
        assert not torch.allclose(objective(prob_nom.residual(u_minus)), traj.F[:, n], rtol=1e-6)


def test_without_a_shift_nothing_is_drawn_and_the_network_reads_no_parameter(tmp_path, monkeypatch):
    calls = _spy_loops(monkeypatch)
    pt.pretrain(compose_cfg("pretrain", TINY), tmp_path, quiet=True)
    assert calls and all(p is None for _, p, _, _ in calls)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "param_note" not in summary
    feats = read_controller(tmp_path / "controller.pt")["features"]
    assert not any(f.startswith("th_") for f in feats)


@pytest.mark.parametrize(
    "overrides, shift",
    [
        (["plant.pretrain_param_shift=0.5"], 0.5),  # the plant's value where the section is null
        (["plant.pretrain_param_shift=0.5", "pretrain.collect_param_shift=0"], 0.0),  # the section wins
        (["pretrain.collect_param_shift=0.25"], 0.25),
    ],
)
def test_the_section_overrides_the_plants_shift(tmp_path, monkeypatch, overrides, shift):
    calls = _spy_loops(monkeypatch)
    pt.pretrain(compose_cfg("pretrain", [*TINY, *overrides]), tmp_path, quiet=True)
    _, params, _, _ = next(c for c in calls if bool((c[0] < select.VALIDATION_ENV_OFFSET).all()))
    plant = make_plant("cstr")
    if shift == 0:
        assert params is None
    else:
        assert torch.equal(params, pt.collected_params(plant, BETA, shift, 1, torch.arange(4)))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ["pretrain.collect_param_shift=1.5"],
            r"pretrain\.collect_param_shift: must be null or in \[0, 1\], got 1\.5",
        ),
        (
            ["pretrain.collect_param_shift=-0.5"],
            r"pretrain\.collect_param_shift: must be null or in \[0, 1\]",
        ),
        (["plant.pretrain_param_shift=2"], r"plant\.pretrain_param_shift: must be in \[0, 1\], got 2"),
        (
            ["pretrain.collect_param_shift=1", "+plant.uncertain.nope={offset: 1.0, amplitude: 0.1}"],
            r"pretrain\.collect_param_shift: 'nope' \(plant\.uncertain\) is not a parameter of plant 'cstr'",
        ),
        (
            ["plant.pretrain_param_shift=1", "+plant.uncertain.beta.kind=wave"],
            r"plant\.uncertain\.beta: parameter law: kind must be one of",
        ),
    ],
)
def test_a_bad_collect_shift_is_refused_before_work(tmp_path, overrides, message):
    with pytest.raises(ConfigError, match=message):
        pt.pretrain(compose_cfg("pretrain", [*TINY, *overrides]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()


def test_a_collect_shift_on_a_plant_without_uncertain_parameters_is_refused():
    cfg = plain(compose_cfg("pretrain", [*TINY, "plant.pretrain_param_shift=0.5"]))
    cfg["plant"]["uncertain"] = {}
    with pytest.raises(
        ConfigError, match=r"plant\.pretrain_param_shift: plant 'cstr' documents no uncertain"
    ):
        pt.validate_pretrain(cfg)


# ---- the th_<name> features and the observer's prior -----------------------------------------------
def test_the_parameter_feature_is_the_estimate_relative_to_its_nominal_value():
    plant = make_plant("cstr")
    spec = FeatureSpec(("e1", "th_beta", "th_k0_ab"), n_y=2, n_u=2, params=tuple(plant.param_names))
    assert spec.reads_params and spec.n_features == 5
    p = plant.nominal_params(2, torch.float64).clone()
    jb, jk = plant.param_names.index("beta"), plant.param_names.index("k0_ab")
    p[0, jb], p[1, jb] = 1.08, 0.9
    p[1, jk] *= 1.5
    p_rel = relative_params(plant, p)
    u = torch.tensor([[0.3, 0.7], [0.1, 0.2]], dtype=torch.float64)
    y = torch.zeros(2, 2, dtype=torch.float64)
    e_hist = torch.full((2, 3, 2), 0.25, dtype=torch.float64)
    c = spec.build(u, y, y, e_hist, p_rel=p_rel)
    expect = torch.tensor([[0.3, 0.7, 0.25, 0.08, 0.0], [0.1, 0.2, 0.25, -0.1, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(c, expect, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="read the parameter estimate; given none"):
        spec.build(u, y, y, e_hist)
    with pytest.raises(ValueError, match=r"'nope' is not a parameter of the plant"):
        FeatureSpec(("th_nope",), n_y=2, n_u=2, params=tuple(plant.param_names))
    with pytest.raises(ValueError, match=r"reads a parameter estimate, but no parameter names were given"):
        FeatureSpec(("th_beta",), n_y=2, n_u=2)
    # a negative nominal value (the CSTR's reaction enthalpy dH_bc = −11 kJ/mol): a larger
    # magnitude is a negative deviation, a smaller one positive — the sign of θ̂ − θ_nom
    jd = plant.param_names.index("dH_bc")
    q = plant.nominal_params(2, torch.float64).clone()
    q[0, jd], q[1, jd] = -12.1, -9.9
    torch.testing.assert_close(
        relative_params(plant, q)[:, jd], torch.tensor([-0.1, 0.1], dtype=torch.float64), rtol=0, atol=1e-14
    )

    # a parameter whose nominal value is 0 is taken absolutely
    class Zero:
        def nominal_params(self, b, dtype, device=None):
            return torch.tensor([[0.0, 2.0]], dtype=dtype)

    torch.testing.assert_close(
        relative_params(Zero(), torch.tensor([[0.3, 3.0]], dtype=torch.float64)),
        torch.tensor([[0.3, 0.5]], dtype=torch.float64),
    )


def test_an_unknown_parameter_feature_is_refused_by_the_configuration(tmp_path):
    from rknn_torch.app.runner import run

    cfg = compose_cfg("config", ["logger=none", "plant=cstr", "steps=2", "controller.features=[e1,th_nope]"])
    with pytest.raises(
        ConfigError, match=r"controller\.features: feature 'th_nope': 'nope' is not a parameter"
    ):
        run(cfg, tmp_path)


def test_in_a_run_the_network_reads_the_estimators_theta_hat():
    """The uncertain case estimates β; each step's th_beta feature is that step's θ̂ − 1."""
    from rknn_torch.app.runner import build_simulation

    cfg = plain(
        compose_cfg(
            "config",
            [
                "logger=none",
                "plant=cstr",
                "case=uncertain",
                "batch=2",
                "controller.features=[y1,y2,e1,e2,th_beta]",
            ],
        )
    )
    loop, _, _ = build_simulation(cfg)
    rec = collecting._FeatureRecorder(loop.controller.features)
    loop.controller.features = rec
    traj = loop.run(30)
    seen = torch.stack(rec.log, dim=1)[:, :, -1]  # (B, T) the th_beta column
    assert traj.estimated == ("beta",)
    torch.testing.assert_close(seen, traj.theta_hat[:, :, 0] - 1.0, rtol=0, atol=1e-15)
    assert float(seen.abs().max()) > 0  # the estimator moved θ̂


def test_the_observer_starts_from_its_prior_and_refuses_a_wrong_shape():
    from rknn_torch.config import EKFConfig, EstimatorConfig
    from rknn_torch.model import RKModel

    plant = make_plant("cstr")
    x, _ = plant.steady_state(3, torch.float64)
    obs = Observer(
        RKModel(plant),
        EKFConfig(),
        EstimatorConfig(),
        x,
        batch=3,
        dtype=torch.float64,
        device=torch.device("cpu"),
    )
    obs.reset(x)
    assert torch.equal(obs.p_hat, plant.nominal_params(3, torch.float64))
    prior = plant.nominal_params(3, torch.float64) * torch.tensor([[1.1], [1.0], [0.9]], dtype=torch.float64)
    obs.p_prior = prior
    obs.reset(x)
    assert torch.equal(obs.p_hat, prior) and obs.p_hat is not prior
    obs.p_prior = prior[:2]
    with pytest.raises(ValueError, match=r"Observer\.p_prior: expected shape \(3, \d+\), got \(2, \d+\)"):
        obs.reset(x)


def test_a_run_warm_started_from_such_a_checkpoint_reads_its_estimate(tmp_path):
    """The checkpoint carries th_beta among its features; the uncertain case warm-started from it
    builds that network and feeds it the estimator's θ̂."""
    from rknn_torch.app.runner import adopt_init_network, build_simulation, run

    ck = pt.pretrain(
        compose_cfg("pretrain", [*TINY, "pretrain.collect_param_shift=1", "pretrain.validate_batch=0"]),
        tmp_path / "pre",
        quiet=True,
    )
    assert "th_beta" in read_controller(ck)["features"]
    overrides = ["logger=none", "plant=cstr", "case=uncertain", "steps=5", f"controller.init={ck}"]
    cfg = plain(compose_cfg("config", overrides))
    adopt_init_network(cfg)
    loop, _, _ = build_simulation(cfg)
    assert "th_beta" in loop.controller.features.names and loop.controller.features.reads_params
    run(compose_cfg("config", overrides), tmp_path / "run", quiet=True)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["nonfinite_steps"]["worst"] == 0


def test_the_feature_gap_script_refuses_a_collecting_shift_it_would_not_measure(capsys):
    import feature_gap

    with pytest.raises(SystemExit) as exc:
        feature_gap.main(
            ["--plants", "cstr", "--batch", "2", "--steps", "5", "pretrain.collect_param_shift=1"]
        )
    assert exc.value.code == 2
    assert "pretrain.collect_param_shift / plant.pretrain_param_shift = 1) is not measured here" in (
        capsys.readouterr().err
    )

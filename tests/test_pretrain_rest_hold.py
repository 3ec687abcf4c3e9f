"""The pretraining fit's rest-hold term (rknn_torch.app.pretrain: ``RestHold``, ``rest_features``,
``pretrain.fit_rest_hold``).

References independent of the code under test: the rest point's features written out here by
name (the outputs at the reference, every error zero, θ̂ relative to the nominal value), the rest
gain (:func:`rknn_torch.control.diagnostics.rest_gain`, itself checked against finite differences
in test_diagnostics.py). The fit's normal equations with the term are checked against torch.func
in test_pretrain_imitation.py.
"""

from __future__ import annotations

import pytest
import torch
from test_pretrain import compose_cfg
from test_pretrain_imitation import TINY, pretrain_spying_on_fits

import rknn_torch.app.pretrain as pt
from rknn_torch.app.runner import ConfigError, build_simulation
from rknn_torch.control import RKNNController
from rknn_torch.control.diagnostics import rest_gain
from rknn_torch.control.features import FeatureSpec, preview_features
from rknn_torch.plants import make_plant

DT = torch.float64


def test_the_rest_features_are_each_samples_input_with_the_outputs_at_its_reference():
    plant = make_plant("cstr")
    names = [*plant.controller_features(), "r2", *preview_features(plant.n_y, 3), "th_beta"]
    spec = FeatureSpec(tuple(names), plant.n_y, plant.n_u, tuple(plant.param_names))
    gen = torch.Generator().manual_seed(5)
    M, K = 6, 3
    c = torch.rand(M, plant.n_u + len(names), generator=gen, dtype=DT)  # only the inputs are read
    r = torch.rand(M, K, plant.n_y, generator=gen, dtype=DT)
    nom = plant.nominal_params(1, DT)
    p = nom * (1 + 0.1 * torch.randn(M, nom.shape[1], generator=gen, dtype=DT))
    got = pt.rest_features(spec, plant, c, r, p)
    beta = plant.param_names.index("beta")
    for m in range(M):
        want = [*c[m, : plant.n_u].tolist()]
        for name in names:
            if name[0] in "yr":  # y<q>, r<q>: the output at its reference, r[n+1]
                want.append(float(r[m, 0, int(name[1:]) - 1]))
            elif name.startswith("th_"):
                want.append(float((p[m, beta] - nom[0, beta]) / nom[0, beta].abs()))
            else:  # e, de, d2e, pe: zero at rest
                want.append(0.0)
        torch.testing.assert_close(got[m], torch.tensor(want, dtype=DT), rtol=1e-15, atol=1e-15)


@pytest.fixture(scope="module")
def tank_samples():
    """Samples of the three-tank staircase's first 40 steps (a set-point step at the start)."""
    from rknn_torch.app.compose import compose_config

    loop, _, _ = build_simulation(compose_config(["experiment=tts_nominal_staircase", "logger=none"]))
    _, smp = pt.collect(loop, 40)
    return loop.controller, smp


def test_a_strong_rest_hold_term_takes_the_fits_pull_toward_u_ss_away(tank_samples):
    """The point of the term: the pooled K-step fit learns the nominal model's optimum, whose rest
    gain is about −1 (test_diagnostics.py); with γ = 100 the fitted network's rest gain is far
    nearer 0, and its K-step loss is higher — the trade the term makes."""
    ctrl, smp = tank_samples
    problem, c = smp.problem(ctrl)
    net, theta0 = ctrl.network, ctrl.theta[:1].clone()
    rest = pt.RestHold(
        pt.rest_features(ctrl.features, ctrl.plant, c, smp.r, smp.p), c[:, : ctrl.plant.n_u], 100.0
    )
    gain, k_loss = {}, {}
    for gamma, term in ((0.0, None), (100.0, rest)):
        fit = pt.pooled_lm(net, problem, c, theta0, 40, rest=term)
        gain[gamma] = float(rest_gain(RKNNController(ctrl.plant, ctrl.config, theta0=fit.theta)).abs().max())
        k_loss[gamma] = float(pt.pooled_loss(net, problem, c, fit.theta)[0])
    assert gain[0.0] > 0.1, f"the K-step fit alone should pull toward u_ss (rest gain {gain[0.0]:.3g})"
    assert gain[100.0] < 0.2 * gain[0.0], (
        f"rest gain with the term {gain[100.0]:.3g}, without {gain[0.0]:.3g}"
    )
    assert k_loss[100.0] > k_loss[0.0], k_loss


@pytest.mark.parametrize(
    "overrides, gamma", [(["plant=three_tank"], 0.0), (["plant=cstr", "pretrain.fit_rest_hold=20"], 20.0)]
)
def test_the_setting_reaches_every_fit_and_the_summary_records_it(tmp_path, monkeypatch, overrides, gamma):
    """The γ in force reaches every fit (its rows the samples' rest features), and the summary
    records it."""

    def check(term, problem, c):
        torch.testing.assert_close(term.u_prev, c[:, : term.u_prev.shape[1]], rtol=0, atol=0)
        assert term.c.shape == c.shape

    seen, summary, printed = pretrain_spying_on_fits(tmp_path, monkeypatch, overrides, "rest", check)
    assert all((0.0 if h is None else h.gamma) == gamma for h in seen), [h and h.gamma for h in seen]
    assert summary["rounds"][0]["fit_rest_hold"] == gamma
    assert (f"the rest-hold term γ = {gamma:g}" in printed) is (gamma > 0), printed


@pytest.mark.parametrize("bad", ["-1", "inf", "nan"])
def test_a_negative_or_infinite_gamma_is_refused_before_work(tmp_path, bad):
    with pytest.raises(ConfigError, match=rf"pretrain\.fit_rest_hold: must be a finite γ ≥ 0, got {bad}"):
        pt.pretrain(compose_cfg("pretrain", [f"pretrain.fit_rest_hold={bad}", *TINY]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()

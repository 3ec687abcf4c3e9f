"""The frozen offset-free prior law (rknn_torch.control.prior, ``controller.prior``,
``pretrain.prior``) and its network (``RKNNNetwork(rest_map=)``, ``FeatureSpec.rest_map``).

References independent of the code under test: the rest point's features written by name
(``FeatureSpec.at_rest``, itself checked by name in test_pretrain_rest_hold.py), an RK4 step of
the slope N(C) − N(C°) written out here with the plain RBF subnet (``rbf_forward``), ∂u/∂Θ by
``torch.func`` and by finite differences (``gradcheck``), the cold run without a prior (a prior
with W = 0 must equal it bit for bit), and one step of the loop recomputed by hand from its parts.
"""

from __future__ import annotations

import json

import pytest
import torch
from test_pretrain import compose_cfg
from test_pretrain_imitation import TINY
from test_rbf_controller import random_theta

import rknn_torch.app.pretrain as pt
from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import ConfigError, adopt_init_network, build_simulation
from rknn_torch.checkpoint import read_controller, save_controller
from rknn_torch.control import RKNNController
from rknn_torch.control.diagnostics import rest_gain
from rknn_torch.control.features import FeatureSpec, preview_features
from rknn_torch.control.network import RKNNNetwork
from rknn_torch.control.prior import PriorLaw
from rknn_torch.control.rbf import rbf_forward
from rknn_torch.plants import make_plant

DT = torch.float64
NAMES = ("y1", "y2", "de1", "e1", "d2e1", "de2", "e2", "d2e2", "r2", *preview_features(2, 3))


def spec_and_omega(batch: int, seed: int, names=NAMES) -> tuple[FeatureSpec, torch.Tensor, torch.Tensor]:
    """A two-output spec, random features of a loop *not* at rest (``c (B, N)``) and its r ``(B, 2)``."""
    spec = FeatureSpec(tuple(names), 2, 2)
    g = torch.Generator().manual_seed(seed)
    y, r, u = (torch.rand(batch, 2, generator=g, dtype=DT) for _ in range(3))
    e_hist = torch.rand(batch, 3, 2, generator=g, dtype=DT)
    e_hist[:, 0] = r - y  # e[n] = r[n] − y[n], as the loop forms it
    ahead = torch.rand(batch, 3, 2, generator=g, dtype=DT)
    return spec, spec.build(u, y, r, e_hist, ahead), r


@pytest.mark.parametrize("names", [NAMES, ("y1", "r1", "y2", "e2", "de2"), ("e1", "e2", "de1")])
def test_the_rest_map_gives_the_rest_features_of_the_reference(names):
    """Ω° = Ω Pᵀ is what ``at_rest`` writes by name for the same u[n−1] and r: y at r (from r<q> or
    as y + e), every error, difference and preview error 0, r unchanged."""
    spec, c, r = spec_and_omega(5, 1, names)
    P = spec.rest_map()
    want = spec.at_rest(c[:, :2], r)
    torch.testing.assert_close(c[:, 2:] @ P.T, want[:, 2:], rtol=0, atol=1e-15)


def test_the_rest_map_refuses_an_output_whose_reference_the_features_do_not_show():
    spec = FeatureSpec(("y1", "de1", "d2e1", "y2", "e2"), 2, 2)  # the reactor's pattern for y1
    with pytest.raises(ValueError, match=r"feature y1 needs r1 or e1 beside it"):
        spec.rest_map()


def rk4_of_difference(theta, c, c_rest, S, T_c):
    """u[n] by eqs. (62)–(63) with the slope N([u; Ω]) − N([u; Ω°]), each N the plain subnet."""
    R = 2
    layout = RKNNNetwork(R, c.shape[1], S).layout

    def slope(u):
        return rbf_forward(layout, torch.cat([u, c[:, R:]], 1), theta) - rbf_forward(
            layout, torch.cat([u, c_rest[:, R:]], 1), theta
        )

    u0 = c[:, :R]
    k1 = slope(u0)
    k2 = slope(u0 + 0.5 * T_c * k1)
    k3 = slope(u0 + 0.5 * T_c * k2)
    k4 = slope(u0 + T_c * k3)
    return u0 + T_c / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@pytest.mark.parametrize("T_c", [1.0, "per-env"])
def test_the_offset_free_law_is_rk4_of_the_slopes_difference_and_holds_at_rest(T_c):
    spec, c, r = spec_and_omega(4, 2)
    S = 3
    tc = torch.tensor([[0.5], [1.0], [1.5], [2.0]], dtype=DT) if T_c == "per-env" else T_c
    net = RKNNNetwork(2, spec.n_features, S, T_c=tc, rest_map=spec.rest_map())
    theta = random_theta(net.layout, 4, 3, w_scale=1.0)
    c_rest = spec.at_rest(c[:, :2], r)
    want = rk4_of_difference(theta, c, c_rest, S, tc)
    torch.testing.assert_close(net(theta, c), want, rtol=1e-13, atol=1e-14)
    paper = RKNNNetwork(2, spec.n_features, S, T_c=tc)
    assert (net(theta, c) - paper(theta, c)).abs().max() > 1e-3, "the rest map should change the law"
    # at rest the step is exactly zero whatever Θ: the input is held
    assert torch.equal(net(theta, c_rest), c_rest[:, :2])


@pytest.mark.parametrize("T_c", [1.0, "per-env"])
def test_the_offset_free_jacobian_matches_torch_func_and_finite_differences(T_c):
    spec, c, _ = spec_and_omega(3, 4)
    tc = torch.tensor([[0.7], [1.0], [1.3]], dtype=DT) if T_c == "per-env" else T_c
    net = RKNNNetwork(2, spec.n_features, 3, T_c=tc, rest_map=spec.rest_map())
    theta = random_theta(net.layout, 3, 5, w_scale=1.0)
    u, g = net.control_jacobian(theta, c)
    u_ref, g_ref = net.control_jacobian(theta, c, "autograd")
    assert torch.equal(u, net.control(theta, c)), "the G pass must give control()'s u bit for bit"
    torch.testing.assert_close(u, u_ref, rtol=0, atol=0)
    torch.testing.assert_close(g, g_ref, rtol=1e-12, atol=1e-13)
    assert torch.autograd.gradcheck(lambda th: net.control(th, c), (theta.clone().requires_grad_(),))


NAMES_CSTR = (*make_plant("cstr").controller_features(), *preview_features(2, 5))


# ---- the prior law in the loop ---------------------------------------------------------------
def cstr_prior(theta_scale: float, seed: int = 3, batch: int = 1) -> PriorLaw:
    """A prior of the CSTR's PI-start network (its features and the preview errors), random Θ_p
    with output weights scaled by ``theta_scale``."""
    plant = make_plant("cstr")
    names = (*plant.controller_features(), *preview_features(plant.n_y, 5))
    S = 4
    layout = RKNNNetwork(plant.n_u, plant.n_u + len(names), S).layout
    theta = random_theta(layout, batch, seed, w_scale=1.0)
    theta[:, : layout.R * S] *= theta_scale
    return PriorLaw.build(plant, names, S, theta)


def run(overrides: list[str], prior: PriorLaw | None, steps: int, tmp_path):
    """The CSTR noise staircase, two environments; with ``prior``, its checkpoint as
    ``controller.prior``."""
    more = [] if prior is None else [f"controller.prior={save_prior(tmp_path, prior)}"]
    cfg = compose_config(["experiment=cstr_noise_staircase", "logger=none", "batch=2", *overrides, *more])
    return build_simulation(cfg)[0].run(steps)


def test_a_prior_with_zero_output_weights_is_the_cold_start_bit_for_bit(tmp_path):
    cold = run([], None, 30, tmp_path)
    zero = run([], cstr_prior(0.0), 30, tmp_path)
    for name in ("u", "y", "theta", "du", "u_nn"):
        assert torch.equal(getattr(cold, name), getattr(zero, name)), name


def test_the_lm_sees_the_prior_shifted_network_the_same_way_in_its_structured_and_full_paths(tmp_path):
    """The structured step (G and an R × R solve) against the reference that differentiates the
    shifted law by torch.func and solves the Z × Z normal equations (``lm.jacobian=full``)."""
    prior = cstr_prior(1.0)
    a = run([], prior, 25, tmp_path)
    b = run(["controller.lm.jacobian=full"], prior, 25, tmp_path)
    assert (a.u - run([], None, 25, tmp_path).u).abs().max() > 1e-4, "the prior should move the inputs"
    # the two solves differ by round-off, which the closed loop carries on (relative 4e-8 after 25 steps)
    torch.testing.assert_close(a.u, b.u, rtol=1e-6, atol=0.0)
    torch.testing.assert_close(a.theta, b.theta, rtol=1e-5, atol=1e-6)


def test_at_rest_the_prior_holds_the_input_where_the_same_weights_as_a_network_pull_it():
    """The nominal model as the truth, started at its steady state, the reference there, no noise:
    with the prior (large random Θ_p) the inputs stay at u_ss; the same weights as the paper's
    network (Θ0, no prior) move them."""
    plant = make_plant("cstr")
    prior = cstr_prior(5.0)
    cfg = compose_config(["plant=cstr", "case=nominal", "reference=constant", "logger=none", "steps=40"])
    cfg["controller"]["features"] = list(prior.features.names)
    cfg["controller"]["neurons"] = prior.network.layout.S
    free = pt.make_loop(cfg, plant, _rest_scenario(plant, 40), torch.arange(1), None, prior=prior).run(40)
    pulled = pt.make_loop(cfg, plant, _rest_scenario(plant, 40), torch.arange(1), prior.theta).run(40)
    u_ss = plant.steady_state(1, DT)[1]
    assert (free.u - u_ss).abs().max() / u_ss.abs().max() < 1e-6, (free.u - u_ss).abs().max()
    assert (pulled.u - u_ss).abs().max() / u_ss.abs().max() > 1e-3


def _rest_scenario(plant, steps: int):
    x, u = plant.steady_state(1, DT)
    y = plant.g(x, u)  # physical, as the scenario's reference is
    return pt.Scenario(reference=y[:, None].expand(1, steps + 10, -1).clone(), x0=x, u0=plant.scale_u(u))


# ---- checkpoints, controller.init, from_checkpoint ---------------------------------------------
def save_prior(tmp_path, prior: PriorLaw):
    p = prior.network.layout
    return save_controller(
        tmp_path / "prior.pt", prior.theta[:1], "cstr", prior.features.names, 2, p.S, 1.0, prior=True
    )


def test_controller_init_of_a_prior_adds_it_to_the_cold_start_and_says_so(tmp_path):
    prior = cstr_prior(1.0)
    path = save_prior(tmp_path, prior)
    cfg = compose_config(["plant=cstr", "logger=none", f"controller.init={path}"])
    lines = adopt_init_network(cfg)
    assert cfg["controller"]["prior"] == str(path) and cfg["controller"]["init"] is None
    assert cfg["controller"]["neurons"] == 2, "the configured network stays"
    assert len(lines) == 1 and "frozen offset-free prior law" in lines[0], lines
    ctrl = build_simulation(cfg)[0].controller
    cold = build_simulation(compose_config(["plant=cstr", "logger=none"]))[0].controller
    assert torch.equal(ctrl.theta, cold.theta), "the network's own cold start"
    assert ctrl.prior is not None and torch.equal(ctrl.prior.theta, prior.theta)
    again = RKNNController.from_checkpoint(path)
    assert again.prior is not None and torch.equal(again.theta, RKNNController("cstr").theta)


def test_a_run_with_controller_init_of_a_prior_logs_it_and_records_it(tmp_path):
    from rknn_torch.app.runner import run as run_job

    path = save_prior(tmp_path, cstr_prior(1.0))
    out = tmp_path / "run"
    run_job(
        compose_cfg("config", ["plant=cstr", "logger=none", "steps=3", f"controller.init={path}"]),
        out,
        quiet=True,
    )
    assert "holds a frozen offset-free prior law" in (out / "run.log").read_text()
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["controller"]["prior"] == str(path) and cfg["controller"]["init"] is None


def test_weights_adapted_with_a_prior_bring_it_back(tmp_path):
    """A run's checkpoint of a controller with a prior records it; controller.init and
    from_checkpoint add it again (and say so), load_weights without it refuses."""
    prior = save_prior(tmp_path, cstr_prior(1.0))
    cfg = compose_config(["plant=cstr", "logger=none", f"controller.prior={prior}"])
    sim = build_simulation(cfg)[0]
    sim.run(3)
    path = sim.controller.save_weights(tmp_path / "adapted.pt")
    assert read_controller(path)["with_prior"] == str(prior)
    cfg = compose_config(["plant=cstr", "logger=none", f"controller.init={path}"])
    lines = adopt_init_network(cfg)
    assert cfg["controller"]["prior"] == str(prior) and any(
        "adapted with the prior law" in ln for ln in lines
    )
    again = build_simulation(cfg)[0].controller
    assert again.prior is not None and torch.equal(again.theta, sim.controller.theta)
    assert RKNNController.from_checkpoint(path).prior is not None
    with pytest.raises(ValueError, match=r"holds weights adapted with a prior law added"):
        RKNNController("cstr").load_weights(path)


def test_a_prior_previewing_past_the_horizon_is_refused_before_work(tmp_path):
    from rknn_torch.app.runner import validate

    path = save_prior(tmp_path, cstr_prior(1.0))  # pe<q>_5
    cfg = compose_config(["plant=cstr", "logger=none", f"controller.prior={path}", "controller.horizon=3"])
    with pytest.raises(
        ConfigError, match=r"controller\.prior: the prior's features .* preview 5 steps, beyond"
    ):
        validate(cfg)


def test_controller_init_of_a_prior_refuses_another_plant_and_a_second_prior(tmp_path):
    path = save_prior(tmp_path, cstr_prior(1.0))
    cfg = compose_config(["plant=three_tank", "logger=none", f"controller.init={path}"])
    with pytest.raises(ConfigError, match=r"controller\.init: checkpoint .* plant 'cstr' ≠ 'three_tank'"):
        adopt_init_network(cfg)
    theta = cstr_prior(1.0, seed=4).theta
    other = save_controller(tmp_path / "b.pt", theta, "cstr", NAMES_CSTR, 2, 4, 1.0, prior=True)
    cfg = compose_config(
        ["plant=cstr", "logger=none", f"controller.init={path}", f"controller.prior={other}"]
    )
    with pytest.raises(ConfigError, match=r"holds a prior law, and controller\.prior = .* names another"):
        adopt_init_network(cfg)


def test_a_prior_is_not_loaded_as_weights_nor_weights_as_a_prior(tmp_path):
    path = save_prior(tmp_path, cstr_prior(1.0))
    with pytest.raises(
        ConfigError, match=r"controller\.init: checkpoint .* holds a frozen prior law's weights"
    ):
        RKNNController("cstr").load_weights(path)
    weights = RKNNController("cstr").save_weights(tmp_path / "w.pt")
    cfg = compose_config(["plant=cstr", "logger=none", f"controller.prior={weights}"])
    with pytest.raises(ConfigError, match=r"controller\.prior: checkpoint .* holds a network's weights"):
        build_simulation(cfg)
    cfg = compose_config(["plant=cstr", "logger=none", f"controller.prior={tmp_path / 'none.pt'}"])
    with pytest.raises(FileNotFoundError, match=r"controller\.prior: no checkpoint at"):
        build_simulation(cfg)
    cfg = compose_config(["plant=three_tank", "logger=none", f"controller.prior={path}"])
    with pytest.raises(
        ConfigError, match=r"controller\.prior: checkpoint .* does not fit this run: plant 'cstr'"
    ):
        build_simulation(cfg)


@pytest.mark.parametrize("weight_scale", [0.0, 0.3])
def test_pretraining_a_prior_selects_against_the_same_cold_start_as_without_it(tmp_path, weight_scale):
    """``pretrain.prior``: the selection's reference row is the cold start a pretraining without
    the prior runs (the same metrics, to the bit), and so is every candidate with W·0 — also when
    the cold start's own W is not 0 (``controller.weight_scale``)."""
    over = ["plant=cstr", *[o for o in TINY if not o.startswith("pretrain.validate_batch")]]
    over += ["pretrain.validate_batch=2", "pretrain.validate_steps=20", "pretrain.validate_held=2"]
    over += [f"controller.weight_scale={weight_scale}"]
    pt.pretrain(compose_cfg("pretrain", [*over, "pretrain.prior=true"]), tmp_path / "p", quiet=True)
    pt.pretrain(compose_cfg("pretrain", over), tmp_path / "n", quiet=True)
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    rows = {r["candidate"]: r for r in summary["validation"]["candidates"]}
    plain_rows = json.loads((tmp_path / "n" / "summary.json").read_text())["validation"]["candidates"]
    cold = next(r for r in plain_rows if r["candidate"] == "cold")
    for name in ("cold", *[n for n in rows if n.endswith("W x 0")]):
        assert rows[name]["ise"] == cold["ise"] and rows[name]["du_share"] == cold["du_share"], name
        assert rows[name]["held_excess"] == 0.0 and rows[name]["worst_excess"] == 0.0, name
    ck = read_controller(tmp_path / "p" / "controller.pt")
    assert ck["prior"] is (not summary["warm_equals_cold"])


def test_a_prior_kept_without_selection_is_the_fit(tmp_path):
    pt.pretrain(compose_cfg("pretrain", ["plant=cstr", "pretrain.prior=true", *TINY]), tmp_path, quiet=True)
    ck = read_controller(tmp_path / "controller.pt")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert ck["prior"] and summary["prior"] and summary["network"]["prior"]
    assert float(ck["theta"][0, : 2 * ck["neurons"]].abs().max()) > 0, "a fit, not W = 0"
    assert all(v == 0 for row in summary["rest_gain"] for v in row), summary["rest_gain"]
    ctrl = RKNNController.from_checkpoint(tmp_path / "controller.pt")
    assert ctrl.prior is not None and ctrl.network.layout.S == 2


def test_the_rest_gain_counts_the_prior():
    """An offset-free prior adds nothing to the rest gain; the same prior with its rest map taken
    away (so that it pulls) does: ``rest_gain`` reads the prior, not the network alone."""
    ctrl = RKNNController("cstr", prior=cstr_prior(1.0))
    assert torch.equal(rest_gain(ctrl), torch.zeros(2, 2, dtype=DT))
    ctrl.prior.network.rest_map = None  # the same weights, no longer offset-free
    assert rest_gain(ctrl).abs().max() > 1e-3


@pytest.mark.parametrize(
    "extra, key",
    [
        (["pretrain.fit_start=cold"], r"pretrain\.fit_start: must be pi with pretrain\.prior"),
        (["pretrain.rounds=2"], r"pretrain\.rounds: must be 1 with pretrain\.prior"),
    ],
)
def test_pretrain_prior_refuses_what_it_cannot_do(tmp_path, extra, key):
    with pytest.raises(ConfigError, match=key):
        pt.pretrain(compose_cfg("pretrain", ["pretrain.prior=true", *extra, *TINY]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()


def test_pretrain_prior_refuses_a_warm_start_to_collect_from(tmp_path):
    weights = RKNNController("cstr").save_weights(tmp_path / "w.pt")
    over = ["plant=cstr", "pretrain.prior=true", f"controller.init={weights}", *TINY]
    with pytest.raises(
        ConfigError, match=r"pretrain\.prior: fits a prior for the cold start; leave controller\.init null"
    ):
        pt.pretrain(compose_cfg("pretrain", over), tmp_path / "o")
    assert not (tmp_path / "o" / "controller.pt").exists()


@pytest.mark.parametrize("key", ["controller.prior", "controller.init"])
def test_pretraining_refuses_a_configured_prior(tmp_path, key):
    path = save_prior(tmp_path, cstr_prior(1.0))
    with pytest.raises(ConfigError, match=rf"{key}: .* holds a prior law; pretraining collects and selects"):
        pt.pretrain(compose_cfg("pretrain", ["plant=cstr", f"{key}={path}", *TINY]), tmp_path / "o")
    assert not (tmp_path / "o" / "controller.pt").exists()


def test_the_compare_script_runs_a_prior_from_the_cold_draw(tmp_path):
    import warmstart_compare as wc

    path = save_prior(tmp_path, cstr_prior(1.0))
    out = tmp_path / "p.md"
    wc.main(
        [
            "--plants",
            "cstr",
            "--checkpoint",
            f"cstr={path}",
            "--steps",
            "20",
            "--no-limit",
            "--experiments",
            "--out",
            str(out),
        ]
    )
    text = out.read_text()
    rows = [r for r in text.splitlines() if r.startswith("| cstr")]
    assert len(rows) == 1 and "held-out staircase" in rows[0]
    assert (
        "frozen network" in text
        and "rest gain of the warm network" in text
        and "[[0.00, 0.00], [0.00, 0.00]]" in text
    )

"""The pretraining fit's imitation term (rknn_torch.app.pretrain: ``Imitation``, ``pretrain.fit_imitation``).

The pooled K-step loss weighs the error of the network's u⁻ in the norm of A = J_mᵀJ_m; the
imitation term β·mean ‖u⁻ − u_box‖² weighs every input direction alike. Checked here against
references independent of the code under test: scipy's box-constrained least squares for the
target u_box (the K-step optimum over the input box), torch.func's Jacobian of the stacked
residual for the fit's normal equations.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import one_sample
from scipy.optimize import least_squares
from test_pretrain import compose_cfg

import rknn_torch.app.pretrain as pt
from rknn_torch.app.pretrain import run
from rknn_torch.app.runner import ConfigError, build_simulation
from rknn_torch.control.objective import objective, stationary_point

STEPS = 40  # the three-tank staircase's first 40 s: a set-point step with the pumps at a bound


@pytest.fixture(scope="module")
def samples():
    from benchlib import case_config

    loop, _, _ = build_simulation(case_config("three_tank", "nominal"))
    traj, smp = pt.collect(loop, STEPS)
    return loop.controller, traj, smp


def test_the_imitation_target_is_scipys_optimum_over_the_input_box(samples):
    ctrl, _, smp = samples
    problem, _ = smp.problem(ctrl)
    u_box = pt.imitation_targets(problem)
    ref = []
    for m in range(len(smp)):
        one = one_sample(problem, m)

        def fun(v, one=one):
            return one.residual(torch.as_tensor(v, dtype=torch.float64)[None])[0].numpy()

        x0 = np.clip(problem.u_prev[m].numpy(), 1e-9, 1 - 1e-9)
        sol = least_squares(fun, x0, bounds=(0.0, 1.0), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        ref.append(sol.x)
    ref = torch.as_tensor(np.stack(ref))
    at_bound = ((ref < 1e-9) | (ref > 1 - 1e-9)).any(-1)
    assert int(at_bound.sum()) >= 3, "the staircase's opening step should put the optimum on a bound"
    assert int((~at_bound).sum()) >= 3, "… and leave it inside the box on the other steps"
    # scipy's trust-region reflective stops on its ftol up to ~1e-7 from the point (measured
    # 1.4e-7, where the bounded Gauss–Newton's objective is the lower of the two)
    torch.testing.assert_close(u_box, ref, rtol=0, atol=1e-6)
    f_gn, f_ref = objective(problem.residual(u_box)), objective(problem.residual(ref))
    worse = float((f_gn - f_ref).max())
    assert worse <= 1e-14, f"the target's objective above scipy's by {worse:.2e}"
    # the unbounded stationary point leaves the box where the bound is active: the box matters
    free = stationary_point(problem, problem.u_prev)
    assert float((free[at_bound] - ref[at_bound]).abs().max()) > 1e-3


@pytest.mark.parametrize(
    "beta, gamma, subset",
    [(30.0, 0.0, False), (0.0, 0.0, False), (0.5, 0.0, True), (0.0, 20.0, False), (3.0, 5.0, True)],
)
def test_the_fits_normal_equations_are_gauss_newtons_of_the_stacked_residual(samples, beta, gamma, subset):
    """L, H and g of the pooled loss (with the imitation term when β > 0, the rest-hold term when
    γ > 0; in a subset of Θ's entries), against torch.func on the residual
    [ê_s; √β(u⁻_s − u_box,s); √γ(u°_s − u_s[n−1])]_s / √M (u° the network at the rest features):
    L = ‖ρ‖², H = JᵀJ, g = Jᵀρ (J = ∂ρ/∂Θ_free)."""
    ctrl, _, smp = samples
    idx = torch.arange(0, STEPS, 3)
    problem, c = smp.problem(ctrl, idx)
    c_rest = pt.rest_features(ctrl.features, ctrl.plant, c, smp.r[idx], smp.p[idx])
    rest = pt.RestHold(c_rest, c[:, : ctrl.plant.n_u], gamma) if gamma else None
    net = ctrl.network
    gen = torch.Generator().manual_seed(3)
    theta = ctrl.theta[:1].clone()
    w = slice(0, net.layout.R * net.layout.S)
    theta[:, w] = 0.05 * torch.randn(1, w.stop - w.start, generator=gen, dtype=torch.float64)
    u_box = pt.imitation_targets(problem) + 0.01  # any target: the identity does not need the optimum
    imitation = pt.Imitation(u_box, beta) if beta else None
    Z = theta.shape[-1]
    free = torch.arange(0, Z, 2) if subset else torch.arange(Z)  # every other entry: W, ρ and σ
    M = c.shape[0]

    def rho(t_free: torch.Tensor) -> torch.Tensor:
        t = theta.clone()
        t[:, free] = t_free
        u = net.control(t.expand(M, -1), c)
        rows = [problem.residual(u)] + ([beta**0.5 * (u - u_box)] if beta else [])
        if gamma:
            rows.append(gamma**0.5 * (net.control(t.expand(M, -1), c_rest) - c[:, : ctrl.plant.n_u]))
        return torch.cat(rows, 1).reshape(-1) / M**0.5

    loss, H, g = pt.pooled_normal_equations(net, problem, c, theta, free, imitation, rest)
    J = torch.func.jacrev(rho)(theta[:, free])[:, 0]  # (rows, Z_free)
    r = rho(theta[:, free])
    torch.testing.assert_close(loss, (r * r).sum(), rtol=1e-12, atol=0)
    torch.testing.assert_close(H, J.T @ J, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(g, J.T @ r, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(
        pt.pooled_loss(net, problem, c, theta, imitation, rest)[0], loss, rtol=1e-12, atol=0
    )


def test_the_imitation_term_brings_the_fitted_u_nearer_the_optimum(samples):
    """The point of the term: the pooled fit from the cold start, with β = 100, leaves the network's
    u⁻ nearer u_box in |·| than the K-step fit alone does, on the samples it is fitted to (whether
    that carries over to other references is what scripts/feature_gap.py measures)."""
    ctrl, _, smp = samples
    problem, c = smp.problem(ctrl)
    u_box = pt.imitation_targets(problem)
    net, theta0 = ctrl.network, ctrl.theta[:1].clone()
    dist = {}
    for beta in (0.0, 100.0):
        imitation = pt.Imitation(u_box, beta) if beta else None
        fit = pt.pooled_lm(net, problem, c, theta0, 40, imitation=imitation)
        dist[beta] = float((net.control(fit.theta.expand(len(smp), -1), c) - u_box).abs().mean())
    hold = float((problem.u_prev - u_box).abs().mean())
    assert dist[100.0] < 0.9 * dist[0.0], f"|u⁻ − u_box|: imitation {dist[100.0]:.4g}, K-step {dist[0.0]:.4g}"
    assert dist[100.0] < hold, f"|u⁻ − u_box| {dist[100.0]:.4g} ≥ holding u's {hold:.4g}"


TINY = [
    "logger=none",
    "pretrain.batch=4",
    "pretrain.steps=20",
    "pretrain.fit_samples=40",
    "pretrain.fit_iterations=2",
    "pretrain.validate_batch=0",
]


@pytest.mark.parametrize(
    "overrides, beta",
    [
        (["plant=three_tank"], 0.0),
        (["plant=three_tank", "plant.pretrain_imitation=5"], 5.0),
        (["plant=three_tank", "plant.pretrain_imitation=5", "pretrain.fit_imitation=0"], 0.0),
        (["plant=cstr", "pretrain.fit_imitation=20"], 20.0),
    ],
)
def test_the_setting_takes_the_plants_beta_unless_given_and_the_summary_records_it(
    tmp_path, monkeypatch, overrides, beta
):
    """The β in force reaches every fit (and its targets are the samples' box optima), and the
    summary records it."""

    def check(term, problem, c):
        torch.testing.assert_close(term.u_box, pt.imitation_targets(problem), rtol=0, atol=0)

    seen, summary, printed = pretrain_spying_on_fits(tmp_path, monkeypatch, overrides, "imitation", check)
    assert all((0.0 if i is None else i.beta) == beta for i in seen), [i and i.beta for i in seen]
    assert summary["rounds"][0]["fit_imitation"] == beta
    assert (f"losses with the imitation term β = {beta:g}" in printed) is (beta > 0), printed


def pretrain_spying_on_fits(tmp_path, monkeypatch, overrides, term: str, check):
    """Pretrain at toy sizes (``TINY``), recording the keyword ``term`` (``"imitation"``,
    ``"rest"``) of every pooled fit and calling ``check(term, problem, c)`` where it is set;
    returns ``(terms, summary, printed summary)``."""
    seen = []
    fit = pt.pooled_lm

    def spy(controller, problem, c, theta, *args, **kwargs):
        seen.append(kwargs.get(term))
        if seen[-1] is not None:
            check(seen[-1], problem, c)
        return fit(controller, problem, c, theta, *args, **kwargs)

    monkeypatch.setattr(run, "pooled_lm", spy)
    pt.pretrain(compose_cfg("pretrain", [*overrides, *TINY]), tmp_path, quiet=True)
    assert seen, "no fit ran"
    summary = json.loads((tmp_path / "summary.json").read_text())
    return seen, summary, pt.format_summary(summary, tmp_path / "controller.pt")


def test_a_negative_beta_is_refused_before_work(tmp_path):
    with pytest.raises(ConfigError, match=r"pretrain\.fit_imitation: must be null or a finite β ≥ 0, got -1"):
        pt.pretrain(compose_cfg("pretrain", ["pretrain.fit_imitation=-1", *TINY]), tmp_path)
    with pytest.raises(
        ConfigError, match=r"pretrain\.fit_imitation: must be null or a finite β ≥ 0, got inf"
    ):
        pt.pretrain(compose_cfg("pretrain", ["pretrain.fit_imitation=inf", *TINY]), tmp_path)
    with pytest.raises(ConfigError, match=r"plant\.pretrain_imitation: must be a finite β ≥ 0"):
        pt.pretrain(compose_cfg("pretrain", ["plant.pretrain_imitation=-2", *TINY]), tmp_path)
    assert not (tmp_path / "controller.pt").exists()

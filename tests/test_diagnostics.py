"""The rest gain of a network's weights and of the K-step optimum (rknn_torch/control/diagnostics.py).

References: central finite differences of the network's step (eqs. 62–63) built here from the
features of the rest point, and two networks whose step is zero at rest whatever u[n−1] is — the
cold start (W = 0) and the embedded PI law (its antisymmetric pairs cancel where e = Δe = 0). For
the optimum: the implicit-function theorem on the stacked residual, its Jacobians by torch.func.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from test_pretrain import compose_cfg

import rknn_torch.app.pretrain as pt
from rknn_torch.config import ControllerConfig, RKNNConfig
from rknn_torch.control import RKNNController
from rknn_torch.control.diagnostics import optimum_rest_gain, rest_gain
from rknn_torch.control.features import preview_features
from rknn_torch.control.pid_embedding import embed_pi, features_for_pi
from rknn_torch.plants import make_plant

DT = torch.float64


def _controller(plant, features, neurons, theta0=None, batch=1):
    cc = dataclasses.replace(ControllerConfig(), neurons=neurons, features=list(features))
    return RKNNController(plant, RKNNConfig(controller=cc), batch=batch, theta0=theta0)


def _step_at_rest(ctrl, u_s, env=0):
    """u⁻ − u[n−1] at the rest point's features, written out here: C = [u; y_ss…; 0…; pe = 0]."""
    plant = ctrl.plant
    x, u = plant.steady_state(1, DT)
    y_s = plant.scale_y(plant.g(x, u))
    cols = [u_s]
    for name in ctrl.features.names:
        if name.startswith("y"):
            cols.append(y_s[:, int(name[1:]) - 1 :][:, :1])
        elif name.startswith("r"):
            cols.append(y_s[:, int(name[1:]) - 1 :][:, :1])
        else:  # e, de, d2e, pe: every error is zero at rest
            cols.append(torch.zeros(1, 1, dtype=DT))
    c = torch.cat(cols, 1)
    return ctrl.network.control(ctrl.theta[env : env + 1], c) - u_s


@pytest.mark.parametrize("plant_name", ["three_tank", "cstr"])
def test_the_rest_gain_is_the_derivative_of_the_networks_step(plant_name):
    plant = make_plant(plant_name)
    names = [*plant.controller_features(), *preview_features(plant.n_y, 3)]
    ctrl = _controller(plant, names, 3, batch=2)
    g = torch.Generator().manual_seed(3)
    lay = ctrl.network.layout
    theta = ctrl.theta.clone()
    theta[:, : lay.R * lay.S] = 0.5 * torch.randn(2, lay.R * lay.S, generator=g, dtype=DT)  # W ≠ 0
    ctrl.theta = theta
    x, u = plant.steady_state(1, DT)
    u_ss = plant.scale_u(u)
    for env in (0, 1):
        gain = rest_gain(ctrl, env=env)
        assert gain.shape == (plant.n_u, plant.n_u)
        h = 1e-6
        fd = torch.stack(
            [
                (_step_at_rest(ctrl, u_ss + h * e, env) - _step_at_rest(ctrl, u_ss - h * e, env))[0] / (2 * h)
                for e in torch.eye(plant.n_u, dtype=DT)
            ],
            dim=1,
        )
        assert float(fd.abs().max()) > 1e-3, "random output weights must give a gain to compare"
        torch.testing.assert_close(gain, fd, rtol=1e-6, atol=1e-9)
    assert not torch.allclose(rest_gain(ctrl, env=0), rest_gain(ctrl, env=1)), "env selects the weights"


@pytest.mark.parametrize("plant_name", ["three_tank", "van_de_vusse", "cstr"])
def test_networks_that_hold_every_rest_point_have_no_rest_gain(plant_name):
    plant = make_plant(plant_name)
    cold = RKNNController(plant, batch=1)  # W = 0: the network holds u[n−1]
    assert float(rest_gain(cold).abs().max()) == 0.0
    names = features_for_pi(plant)
    S = 2 * plant.n_y
    pi = _controller(plant, names, S, theta0=embed_pi(plant, names, S))
    assert float(rest_gain(pi).abs().max()) < 1e-10


@pytest.mark.parametrize("plant_name", ["three_tank", "van_de_vusse", "cstr"])
def test_the_k_step_optimums_rest_gain_is_the_implicit_function_theorems(plant_name):
    """At the rest point the residual ρ(u, u[n−1]) of the loop's K-step objective is 0 at
    u = u[n−1] = u_ss, so its minimiser moves as du_opt = −(JᵀJ)⁻¹JᵀP du[n−1] (J = ∂ρ/∂u,
    P = ∂ρ/∂u[n−1], both by torch.func here): the optimum's step has gain that minus I. Near −I
    on the built-in plants (λ small beside the tracking rows): a network imitating the optimum
    pulls as hard."""
    plant = make_plant(plant_name)
    one = RKNNController(plant, batch=1)
    x, u = plant.steady_state(1, DT)
    u_ss = plant.scale_u(u)
    r = plant.scale_y(plant.g(x, u))[:, None].expand(1, one.config.controller.horizon, -1)

    def rho(v: torch.Tensor, v_prev: torch.Tensor) -> torch.Tensor:
        return one.prediction_problem(x, r, v_prev[None]).residual(v[None])[0]

    # 0 up to the documented steady state's rounding (the three tanks: 1.3e-6, scaled)
    assert float(rho(u_ss[0], u_ss[0]).abs().max()) < 1e-5, "the residual vanishes at rest"
    J, P = torch.func.jacrev(rho, argnums=(0, 1))(u_ss[0], u_ss[0])
    want = -torch.linalg.solve(J.T @ J, J.T @ P) - torch.eye(plant.n_u, dtype=DT)
    got = optimum_rest_gain(one)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-8)
    assert float((got + torch.eye(plant.n_u, dtype=DT)).abs().max()) < 0.06, got
    # environment 1 of a sweep over λ is the controller of its λ alone
    lam = one.config.controller.lam_values(plant.n_u)[0]
    swept = RKNNController(plant, batch=2, per_env={"lam": torch.tensor([lam, 30.0 * lam], dtype=DT)})
    cc = dataclasses.replace(ControllerConfig(), lam=30.0 * lam)
    alone = RKNNController(plant, RKNNConfig(controller=cc), batch=1)
    torch.testing.assert_close(optimum_rest_gain(swept, env=0), got, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(
        optimum_rest_gain(swept, env=1), optimum_rest_gain(alone), rtol=1e-9, atol=1e-12
    )
    assert float((optimum_rest_gain(alone) - got).abs().max()) > 1e-3, "λ must matter"


def test_each_environment_keeps_its_own_step_size():
    """With T_c per environment (a sweep), environment i's gain is that of a controller with its
    T_c and its weights alone."""
    plant = make_plant("cstr")
    T_c = torch.tensor([1.0, 3.0], dtype=DT)
    swept = RKNNController(plant, batch=2, per_env={"T_c": T_c})
    lay = swept.network.layout
    theta = swept.theta.clone()
    theta[:, : lay.R * lay.S] = 0.3  # the same non-zero W in both environments
    theta[1] = theta[0]
    swept.theta = theta
    for i in range(2):
        cc = dataclasses.replace(ControllerConfig(), T_c=float(T_c[i]))
        alone = RKNNController(plant, RKNNConfig(controller=cc), batch=1, theta0=theta[i : i + 1])
        torch.testing.assert_close(rest_gain(swept, env=i), rest_gain(alone), rtol=1e-12, atol=1e-14)
    assert not torch.allclose(rest_gain(swept, env=0), rest_gain(swept, env=1)), "T_c must matter"


@pytest.mark.parametrize("validate_batch", [0, 2])
def test_the_pretraining_summary_reports_the_saved_networks_rest_gain(tmp_path, validate_batch):
    """summary.json and the printed summary carry the rest gain of the checkpoint's network and
    weights: those of the fit itself (validate_batch = 0 keeps it) or of whatever the selection saved."""
    over = [
        "plant=cstr",
        "logger=none",
        "pretrain.batch=4",
        "pretrain.steps=20",
        "pretrain.fit_samples=40",
        "pretrain.fit_iterations=3",
        f"pretrain.validate_batch={validate_batch}",
        "pretrain.validate_steps=20",
    ]
    path = pt.pretrain(compose_cfg("pretrain", over), tmp_path, quiet=True)
    summary = json.loads((tmp_path / "summary.json").read_text())
    expect = rest_gain(RKNNController.from_checkpoint(path, batch=1))
    torch.testing.assert_close(torch.tensor(summary["rest_gain"], dtype=DT), expect, rtol=0, atol=0)
    if validate_batch == 0:
        assert float(expect.abs().max()) > 1e-6, "a fit's weights pull at rest"
    elif summary["warm_equals_cold"]:
        assert float(expect.abs().max()) == 0.0
    assert "rest gain [[" in pt.format_summary(summary, path)

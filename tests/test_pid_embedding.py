"""The PI law written into the RK-NN's weights (rknn_torch/control/pid_embedding.py).

References: the PI increment s_q (k_p Δe + k_i e) computed here from tune_pid's gains, the
closed-form zero of an antisymmetric pair, and the plant's own closed loop (steady-state error).
"""

from __future__ import annotations

import re

import pytest
import torch

import rknn_torch as rk
from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import build_reference
from rknn_torch.baselines.pid_rule import tune_pid
from rknn_torch.config import ControllerConfig, LMConfig, RetargetConfig, RKNNConfig
from rknn_torch.control.features import FeatureSpec
from rknn_torch.control.network import RKNNNetwork
from rknn_torch.control.pid_embedding import embed_pi, features_for_pi
from rknn_torch.scenarios.presets import Scenario

PLANTS = ("three_tank", "van_de_vusse", "cstr")
DT = torch.float64


def features_at(plant, names, u_s, y_s, e, de):
    """C = [u; Ω] for the named features (scaled), e and de per output."""
    table = {"y": y_s, "r": y_s + e, "e": e, "de": de, "d2e": torch.zeros_like(e)}
    cols = [u_s]
    for n in names:
        kind, q = re.fullmatch(r"(y|r|e|de|d2e)(\d+)", n).groups()
        cols.append(table[kind][:, int(q) - 1 : int(q)])
    return torch.cat(cols, 1)


@pytest.mark.parametrize("plant_name", PLANTS)
def test_the_networks_increment_is_the_pi_law_for_small_errors_and_zero_at_rest(plant_name):
    plant = rk.make_plant(plant_name)
    names = features_for_pi(plant)
    S = 2 * plant.n_y
    theta = embed_pi(plant, names, S)
    net = RKNNNetwork(plant.n_u, FeatureSpec(names, plant.n_y, plant.n_u).n_features, S)
    x0, u0 = plant.steady_state(1, DT)
    tun = tune_pid(plant, x0, u0)
    u_s, y_s = plant.scale_u(u0), plant.scale_y(plant.g(x0, u0))
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        e = 1e-3 * torch.randn(1, plant.n_y, generator=g, dtype=DT)
        de = 1e-3 * torch.randn(1, plant.n_y, generator=g, dtype=DT)
        du = net(theta, features_at(plant, names, u_s, y_s, e, de)) - u_s
        ref = torch.zeros(1, plant.n_u, dtype=DT)
        for q in range(plant.n_y):
            ref[0, tun.pairing[q]] = tun.signs[q] * (tun.kp[q] * de[0, q] + tun.ki[q] * e[0, q])
        err = float((du - ref).abs().max() / ref.abs().max())
        assert err < 0.02, f"{plant_name}: increment {du.tolist()} vs PI {ref.tolist()} ({err:.1%})"
    # at rest (e = Δe = 0) the increment is zero wherever u and y are
    for _ in range(5):
        u_any = torch.rand(1, plant.n_u, generator=g, dtype=DT)
        y_any = torch.rand(1, plant.n_y, generator=g, dtype=DT)
        zero = torch.zeros(1, plant.n_y, dtype=DT)
        du = net(theta, features_at(plant, names, u_any, y_any, zero, zero)) - u_any
        assert float(du.abs().max()) < 1e-12


def test_the_embedding_refuses_a_network_that_cannot_hold_it():
    plant = rk.make_plant("van_de_vusse")
    with pytest.raises(ValueError, match="needs ≥ 4 neurons"):
        embed_pi(plant, features_for_pi(plant), 2)
    with pytest.raises(ValueError, match="must include 'e1'"):
        embed_pi(plant, plant.controller_features(), 4)  # the paper's list has no e<q>
    assert features_for_pi(plant)[: len(plant.controller_features())] == plant.controller_features()


@pytest.mark.slow  # the reactor's 5 000-step staircase ~1 min, the others 6–8 s each (CI runs them)
@pytest.mark.parametrize("plant_name", PLANTS)
def test_the_network_alone_tracks_the_nominal_staircase(plant_name):
    """The frozen-network test: online LM and δu both off (ε = ∞ skips both, correction off), the
    embedded network alone on the plant's nominal staircase: bounded and ≤ 2 % steady-state error."""
    plant = rk.make_plant(plant_name)
    names = features_for_pi(plant)
    S = 2 * plant.n_y
    ref = compose_config([f"plant={plant_name}", "reference=staircase", "logger=none"])["reference"]
    sc = Scenario(
        name="frozen",
        plant=plant_name,
        case=rk.Case(name="nominal"),
        reference=build_reference(ref),
        steps=int(ref["steps"]),
        param_amplitude={},
    )
    cc = ControllerConfig(  # the network alone: no LM step, no δu, no retarget
        neurons=S,
        features=list(names),
        correction=False,
        lm=LMConfig(epsilon=float("inf")),
        retarget=RetargetConfig(patience=0),
    )
    ctrl = sc.controller(RKNNConfig(controller=cc), theta0=embed_pi(plant, names, S))
    tr = sc.simulate(ctrl).run(sc.steps)
    assert bool(torch.isfinite(tr.y).all()) and bool(torch.isfinite(tr.u).all())
    m = sc.metrics(tr)
    for name, v in m["outputs"].items():
        assert v["steady_state_rel_error"]["worst"] <= 0.02, (
            f"{plant_name} {name}: {v['steady_state_rel_error']}"
        )
    assert float((tr.du.abs()).max()) == 0.0, "δu is off"

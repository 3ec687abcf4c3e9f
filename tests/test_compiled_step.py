"""The compiled step (:meth:`rknn_torch.control.ControllerBase.compile`): one graph for observer,
law and guard, against the eager step of the same scenario — the eager step is the reference,
itself checked against the paper's recursions, finite differences and scipy elsewhere.

Compiling with inductor takes up to a minute on a CPU and even ``aot_eager`` (the same graph, no
code generation) 6–11 s, so every compiled run of a step is marked slow and CI runs them
(``.ci/run``); the default run keeps the traced Jacobian, the eager fallback of a step whose backend
refuses it (dynamo traces the step first) and the ``compile`` run key."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch

import rknn_torch as rk
from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import ConfigError, build_simulation
from rknn_torch.control.network import RKNNNetwork
from rknn_torch.control.rbf import RBFLayout
from rknn_torch.plants import make_plant
from rknn_torch.sim import PlantSimulator

DT = torch.float64
STEPS = 25


def scenario_controller(name: str, horizon: int, batch: int = 2):
    sc = rk.paper(name)
    ctrl = sc.controller(batch=batch)
    cfg = dataclasses.replace(
        ctrl.config, controller=dataclasses.replace(ctrl.config.controller, horizon=horizon)
    )
    return sc, sc.controller(batch=batch, config=cfg)


def run(sc, ctrl):
    return sc.simulate(ctrl).run(STEPS)


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs() / b.abs().clamp_min(1e-12)).max())


def test_the_traced_branch_of_theta_gradient_equals_the_in_place_one(monkeypatch):
    # under torch.compile, G = ∂u/∂Θ is assembled by cat instead of out= into strided views
    net = RKNNNetwork(n_u=2, n_features=10, neurons=3, T_c=0.7)
    lay: RBFLayout = net.layout
    g = torch.Generator().manual_seed(3)
    theta = 0.5 * torch.randn(4, lay.Z, generator=g, dtype=DT)
    c = torch.randn(4, lay.N, generator=g, dtype=DT)
    u_ref, g_ref = net.control_jacobian(theta, c)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    u, g_traced = net.control_jacobian(theta, c)
    torch.testing.assert_close(u, u_ref, rtol=0, atol=0)
    scale = g_ref.abs().amax(dim=(1, 2), keepdim=True)
    assert float(((g_traced - g_ref).abs() / scale).max()) < 1e-14


@pytest.mark.parametrize(
    "backend",
    [
        # one graph, functionalised, without inductor's code generation: 11 s, slow too (the default
        # run's 10-minute budget)
        pytest.param("aot_eager", marks=pytest.mark.slow),
        pytest.param("inductor", marks=pytest.mark.slow),  # the kernels users run: ~1 min cold
    ],
)
def test_a_compiled_step_follows_the_eager_step_with_the_estimator_on(backend):
    # three tanks, parametric uncertainty: EKF, estimator (two parameters, eigh), δu in the box,
    # LM with its restarts — every part of the step inside the one graph
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()  # earlier tests' compilations
    sc, eager = scenario_controller("tts_uncertain", horizon=2)
    ref = run(sc, eager)
    sc, ctrl = scenario_controller("tts_uncertain", horizon=2)
    ctrl.compile(backend=backend)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would warn
        got = run(sc, ctrl)
    assert ctrl._compiled_core is not None, "the compiled step fell back to eager"
    stats = torch._dynamo.utils.counters["stats"]
    assert stats["unique_graphs"] == 1, f"one graph for every step after the first, got {dict(stats)}"
    for name in ("u", "x_hat", "theta_hat", "theta", "F"):
        err = relative_error(getattr(got, name), getattr(ref, name))
        assert err < 1e-9, f"{name}: compiled vs eager, relative error {err:.1e}"
    assert float(ref.theta_hat.sub(ref.theta_hat[:1]).abs().max()) > 0, "the estimator should move"
    # per-operation times are not measured inside a graph: the whole step is under misc
    assert float(got.times_ms["ekf"][5:].abs().max()) == 0.0
    assert float(got.times_ms["misc"][5:].min()) > 0.0


def compiled_against_eager(scenario: str, extra_features: tuple[str, ...], fields: tuple[str, ...]):
    """The three tanks' ``scenario`` with the paper's features plus ``extra_features`` (K = 2, B = 2),
    run eagerly and compiled (aot_eager): the compiled controller, after checking that it compiled
    into one graph and that ``fields`` of both trajectories agree to 1e-9; and the eager trajectory."""

    def controller():
        sc = rk.paper(scenario)
        base = sc.controller(batch=2).config
        paper = base.controller.features or make_plant("three_tank").controller_features()
        cc = dataclasses.replace(base.controller, horizon=2, features=(*paper, *extra_features))
        return sc, sc.controller(batch=2, config=dataclasses.replace(base, controller=cc))

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    sc, eager = controller()
    ref = run(sc, eager)
    sc, ctrl = controller()
    ctrl.compile(backend="aot_eager")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would warn
        got = run(sc, ctrl)
    assert ctrl._compiled_core is not None, "the compiled step fell back to eager"
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1
    for name in fields:
        err = relative_error(getattr(got, name), getattr(ref, name))
        assert err < 1e-9, f"{name}: compiled vs eager, relative error {err:.1e}"
    return ctrl, ref


@pytest.mark.slow  # 6–9 s; CI runs it with the slow compiled-step tests
def test_a_compiled_step_with_preview_error_features_follows_the_eager_step():
    # pe<q>_<k> reads the references ahead inside the graph; a staircase step within the horizon
    ctrl, _ = compiled_against_eager(
        "tts_nominal_staircase", ("pe1_1", "pe1_2"), ("u", "x_hat", "theta", "F")
    )
    assert ctrl.features.preview_steps == 2


@pytest.mark.slow  # 6–9 s; CI runs it with the slow compiled-step tests
def test_a_compiled_step_with_a_parameter_estimate_feature_follows_the_eager_step():
    # th_az13 reads the estimator's θ̂ inside the graph (the three tanks' uncertain case)
    ctrl, ref = compiled_against_eager(
        "tts_uncertain", ("th_az13",), ("u", "x_hat", "theta_hat", "theta", "F")
    )
    assert ctrl.features.reads_params
    assert float(ref.theta_hat.sub(ref.theta_hat[:1]).abs().max()) > 0, "the estimator should move"


def test_a_step_that_fails_to_compile_warns_once_and_runs_eagerly():
    def failing_backend(gm, example_inputs):
        raise RuntimeError("this backend cannot compile")

    sc, eager = scenario_controller("tts_noise_staircase", horizon=2, batch=1)
    ref = run(sc, eager)
    sc, ctrl = scenario_controller("tts_noise_staircase", horizon=2, batch=1)
    ctrl.compile(backend=failing_backend)
    with pytest.warns(RuntimeWarning, match="compiling failed.*stepping eagerly") as rec:
        got = run(sc, ctrl)
    assert sum("compiling failed" in str(w.message) for w in rec) == 1
    for name in ("u", "x_hat", "theta"):
        assert torch.equal(getattr(got, name), getattr(ref, name)), f"{name}: the eager fallback differs"


def test_the_run_config_key_compiles_the_controller_and_the_plant_simulation():
    cfg = compose_config(["compile=true", "reference=constant", "logger=none"])
    loop, _, _ = build_simulation(cfg)
    assert loop.controller._compiled_core is not None and loop.sim._compiled_advance is not None
    cfg = compose_config(["reference=constant", "logger=none"])
    loop = build_simulation(cfg)[0]
    assert loop.controller._compiled_core is None and loop.sim._compiled_advance is None, "off by default"


@pytest.mark.slow  # ~11 s (CI runs it with the slow compiled-step tests)
def test_the_compiled_plant_simulation_follows_the_eager_one():
    plant = make_plant("three_tank", flow_eps=0.0)  # the exact flows of the simulated truth
    x, u = plant.steady_state(3)
    g = torch.Generator().manual_seed(1)
    inputs = u * (1 + 0.3 * (torch.rand(STEPS, *u.shape, generator=g, dtype=DT) - 0.5))
    eager = PlantSimulator(plant, plant.nominal_params(3), substeps=3)  # a small graph: fast to compile
    compiled = PlantSimulator(plant, plant.nominal_params(3), substeps=3).compile()
    xe = xc = x
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would warn
        for n in range(STEPS):
            xe, xc = eager.step(xe, inputs[n], n * plant.T_s), compiled.step(xc, inputs[n], n * plant.T_s)
    assert compiled._compiled_advance is not None
    assert float(xe.sub(x).abs().max()) > 1e-3, "the inputs should move the levels"
    assert relative_error(xc, xe) < 1e-12


@pytest.mark.slow
def test_environment_i_of_a_compiled_batch_equals_a_compiled_run_of_it_alone():
    # two graphs (B = 3 and B = 1): slow. Measured also at B = 64 (docs/performance.md).
    sc = rk.paper("tts_noise_staircase")
    cfg = rk.RKNNConfig()
    cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, horizon=2))

    def compiled_run(ids):
        ids = torch.tensor(ids)
        ctrl = sc.controller(batch=len(ids), env_ids=ids, config=cfg).compile()
        return sc.simulate(ctrl, env_ids=ids).run(STEPS)

    batch, alone = compiled_run([0, 1, 2]), compiled_run([2])
    for name in ("u", "x_hat", "theta", "F"):
        assert torch.equal(getattr(batch, name)[2], getattr(alone, name)[0]), f"{name}: environment 2 differs"


def test_a_controller_that_cannot_be_compiled_says_why():
    class NotTraceable(rk.RKNNController):
        not_compilable_because = "its law calls a C library"

    with pytest.raises(ValueError, match=r"cannot be compiled \(its law calls a C library\)"):
        NotTraceable("three_tank").compile()


def test_the_run_key_refuses_a_controller_that_cannot_be_compiled():
    pytest.importorskip("casadi")
    pytest.importorskip("do_mpc")
    cfg = compose_config(["compile=true", "reference=constant", "logger=none"])
    with pytest.raises(ConfigError, match=r"compile: the 'dompc' controller cannot be compiled \(.*CasADi"):
        build_simulation(cfg, "dompc")


def test_the_parameter_estimate_is_one_tensor_after_reset_and_after_a_load():
    # a compiled step's graph assumes the aliasing of θ̂ it was traced with, at every step
    sc, ctrl = scenario_controller("tts_uncertain", horizon=2)
    obs = ctrl.observer
    assert obs.p_hat is obs.estimator.p
    run(sc, ctrl)
    assert obs.p_hat is obs.estimator.p
    state = ctrl.state_dict()
    ctrl.reset()
    ctrl.load_state_dict(state)
    assert obs.p_hat is obs.estimator.p and torch.equal(obs.p_hat, state["observer"]["p_hat"])


@pytest.mark.slow  # 11 s; CI runs it with the slow compiled-step tests
def test_the_van_de_vusse_step_with_its_retarget_compiles_into_one_graph():
    # the reactor's default controller tracks its steady-state target and may jump (retarget):
    # both inside the one graph (aot_eager: the traced graph without code generation)
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    sc, eager = scenario_controller("vdv_nominal_staircase", horizon=2)
    assert eager.retarget is not None
    ref = run(sc, eager)
    sc, ctrl = scenario_controller("vdv_nominal_staircase", horizon=2)
    ctrl.compile(backend="aot_eager")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        got = run(sc, ctrl)
    assert ctrl._compiled_core is not None, "the compiled step fell back to eager"
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1
    for name in ("u", "x_hat", "theta"):
        err = relative_error(getattr(got, name), getattr(ref, name))
        assert err < 1e-9, f"{name}: compiled vs eager, relative error {err:.1e}"
    torch.testing.assert_close(ctrl.retarget.target.u, eager.retarget.target.u, rtol=1e-9, atol=0)


def test_a_cpu_graph_gets_inductors_cpp_wrapper_and_other_devices_do_not(monkeypatch):
    from rknn_torch import compile_options

    seen = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: seen.append(kw) or fn)
    compile_options.compile_graph(lambda x: x, "cpu")
    compile_options.compile_graph(lambda x: x, None)
    compile_options.compile_graph(lambda x: x, torch.device("cuda", 0))
    compile_options.compile_graph(lambda x: x, "cpu", options={"cpp_wrapper": False})
    compile_options.compile_graph(lambda x: x, "cpu", backend="aot_eager")
    wrapper = [kw.get("options", {}).get("cpp_wrapper") for kw in seen]
    assert wrapper == [True, None, None, False, None]
    assert all(kw["fullgraph"] and kw["dynamic"] is False for kw in seen)
    # the controller and the plant simulation pass their device
    plant = make_plant("three_tank")
    ctrl = rk.RKNNController(plant, batch=1)
    ctrl.compile()
    sim = PlantSimulator(plant, plant.nominal_params()).compile()
    assert [kw.get("options", {}).get("cpp_wrapper") for kw in seen[-2:]] == [True, True]
    assert sim._compiled_advance is not None and ctrl._compiled_core is not None

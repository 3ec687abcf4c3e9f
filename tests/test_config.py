"""One source of defaults (the schema), the YAML files holding only what differs, the paper presets
equal to their YAML, and the config features of the add-a-plant path: an operating point and a
time-varying law for any parameter from the command line."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import torch
import yaml

from rknn_torch.app.compose import compose_config, conf_dir, experiments
from rknn_torch.app.pretrain import PretrainConfig
from rknn_torch.app.runner import ConfigError, build_case, build_reference, build_simulation, validate
from rknn_torch.app.schema import RunConfig
from rknn_torch.plants import make_plant
from rknn_torch.scenarios import PAPER, paper

CONF = conf_dir()
#: groups whose files are settings (a default lives in the schema) — not the plants' data
SETTING_GROUPS = ("controller", "estimator", "logger")


def schema_defaults(cls) -> dict:
    return dataclasses.asdict(cls())


def leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def lookup(d: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return KeyError
        d = d[part]
    return d


# ---- one source of defaults ------------------------------------------------------------------
def test_the_composed_default_run_config_equals_the_schema_defaults():
    cfg = compose_config([])
    want = schema_defaults(RunConfig)
    for section in ("controller", "ekf", "estimator", "model", "sim", "logger", "grid"):
        assert cfg[section] == want[section], f"{section}: composed {cfg[section]} ≠ schema {want[section]}"
    for key in (
        "steps",
        "seed",
        "batch",
        "dtype",
        "device",
        "threads",
        "faults",
        "checkpoint_every",
        "resume",
        "compile",
        "inference_mode",
    ):
        assert cfg[key] == want[key], f"{key}: composed {cfg[key]!r} ≠ schema {want[key]!r}"


def test_the_composed_default_pretraining_config_equals_the_schema_defaults():
    cfg = compose_config([], config_name="pretrain")
    want = schema_defaults(PretrainConfig)
    for section in ("pretrain", "controller", "ekf", "estimator", "model", "logger"):
        assert cfg[section] == want[section], f"{section}: composed ≠ schema"
    assert (cfg["seed"], cfg["threads"]) == (want["seed"], want["threads"]) == (1, 1)


@pytest.mark.parametrize(
    "path",
    [
        *(p for g in SETTING_GROUPS for p in sorted((CONF / g).glob("*.yaml"))),
        CONF / "config.yaml",
        CONF / "pretrain.yaml",
    ],
    ids=lambda p: str(p.relative_to(CONF)),
)
def test_a_settings_file_holds_only_what_differs_from_the_schema(path):
    """No default is written twice: every value a settings file sets differs from the schema's."""
    data = yaml.safe_load(path.read_text()) or {}
    data = {k: v for k, v in data.items() if k not in ("defaults", "hydra")}
    root = PretrainConfig if path.name == "pretrain.yaml" else RunConfig
    group = path.parent.name
    prefix = f"{'ekf' if group == 'ekf' else group}." if group in SETTING_GROUPS else ""
    schema = schema_defaults(root)
    for key, value in leaves(data).items():
        default = lookup(schema, prefix + key)
        assert default is not KeyError, f"{path.name}: {prefix + key} is not a schema key"
        if isinstance(value, str) and "${" in value:
            continue  # an interpolation (the run's name) is not a repeated default
        assert value != default, (
            f"{path.relative_to(CONF)}: {prefix + key} = {value!r} repeats the schema default"
        )


# ---- the paper presets and their YAML ---------------------------------------------------------
def test_every_paper_experiment_has_a_yaml_and_every_paper_yaml_a_preset():
    assert set(PAPER) <= set(experiments())
    for name in experiments():
        if not name.startswith("cstr"):
            assert name in PAPER, f"conf/experiment/{name}.yaml is a paper experiment without a preset"


@pytest.mark.parametrize("name", sorted(PAPER))
def test_a_preset_equals_its_yaml(name):
    sc = paper(name)
    cfg = compose_config([f"experiment={name}"])
    assert cfg["plant"]["name"] == sc.plant and cfg["name"] == name
    case = build_case(cfg["case"])
    assert case.name == sc.case.name and tuple(case.noise_std) == tuple(sc.case.noise_std)
    assert dict(case.param_laws) == dict(sc.case.param_laws), "the true-parameter laws differ"
    assert tuple(case.estimate) == tuple(sc.case.estimate)
    ref = build_reference(cfg["reference"])
    assert type(ref) is type(sc.reference)
    t = torch.arange(sc.steps + 10, dtype=torch.float64) * make_plant(sc.plant).T_s
    assert torch.equal(ref(t), sc.reference(t)), "the references differ on the step grid"
    steps = cfg["steps"] if cfg["steps"] is not None else cfg["reference"]["steps"]
    assert steps == sc.steps


def test_an_unknown_preset_names_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown paper scenario 'tts_foo'.*tts_nominal_staircase"):
        paper("tts_foo")


# ---- the operating point from config --------------------------------------------------------
def test_plant_operating_point_starts_the_run_at_that_steady_state():
    cfg = compose_config(["plant.operating_point=[0.25,0.2]", "reference=constant", "logger=none"])
    sim, plant, _ = build_simulation(cfg)
    assert torch.allclose(plant.g(sim.x, sim.u_applied)[0], torch.tensor([0.25, 0.2], dtype=torch.float64))
    # a steady state of the model: f(x0, u0) = 0 (smoothed flows: within their ε²/(4d²) error)
    dx = plant.f(sim.x, sim.u_applied, plant.nominal_params())
    assert float(dx.abs().max()) < 1e-7, f"expected a steady state, |f| = {float(dx.abs().max()):.2e}"
    # the controller starts from the same point (its belief and u[n−1]) and its centres sit there
    ctrl = sim.controller
    assert torch.equal(ctrl.x_ref, sim.x0) and torch.equal(plant.unscale_u(ctrl.u_prev), sim.u_applied)
    tr = sim.run(40)
    assert float((tr.y[0] - tr.r[0]).abs().max()) < 1e-4, "started at the set-point: it stays there"


@pytest.mark.parametrize(
    ("op", "says"),
    [
        ("[0.9,0.2]", r"plant\.operating_point: .*three_tank.*0\.9"),
        ("[0.2]", r"plant\.operating_point: must be 2 values"),
    ],
)
def test_an_infeasible_operating_point_is_refused_naming_it(op, says):
    cfg = compose_config([f"plant.operating_point={op}", "logger=none"])
    with pytest.raises(ConfigError, match=says):
        validate(cfg)


# ---- a time-varying law for any parameter from the command line --------------------------------
def test_a_law_for_any_parameter_can_be_added_on_the_command_line():
    law = "{kind:ramp,offset:0.55,amplitude:-0.055,start:100,duration:200}"
    cfg = compose_config(["case=uncertain", f"+case.param_laws.az32={law}", "logger=none"])
    sim, plant, _ = build_simulation(cfg)
    i13, i32 = plant.param_index(["az13", "az32"])
    for t, want in ((0.0, 0.55), (100.0, 0.55), (200.0, 0.5225), (300.0, 0.495), (900.0, 0.495)):
        p = sim.sim.params_at(t)[0]
        assert float(p[i32]) == pytest.approx(want), f"az32({t}) = {float(p[i32])}, expected {want}"
    assert float(sim.sim.params_at(37.5)[0, i13]) == pytest.approx(
        0.52 + 0.28 * torch.sin(torch.tensor(0.5 * torch.pi)).item()
    )


@pytest.mark.parametrize(
    ("override", "says"),
    [
        ("+case.param_laws.nope={offset:1}", r"case\.param_laws\.nope: must be one of \['az13'"),
        ("+case.param_laws.az32={offset:1,kind:zigzag}", r"case\.param_laws\.az32: .*kind must be one of"),
        ("+case.param_laws.az32={offst:1}", r"case\.param_laws\.az32: .*offst"),
        ("+case.param_laws.az13=0.5", r"case\.param_laws\.az13: must be a law, a mapping of \['offset'"),
    ],
)
def test_a_bad_law_is_refused_naming_the_parameter(override, says):
    with pytest.raises(ConfigError, match=says):
        validate(compose_config([override, "logger=none"]))


# ---- values that failed inside the run (a traceback after simulating) or ran without effect ---
@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        (
            ["faults=[{kind: nan, start: 5, channel: 7}]"],
            r"faults\[0\]\.channel: must be an output index in \[0, 1\]",
        ),
        (
            ["faults=[{kind: stuck, start: 5, channel: 2}]"],
            r"faults\[0\]\.channel: must be an input index in \[0, 1\]",
        ),
        (
            ["faults=[{kind: nan, start: 1, envs: [2]}]", "batch=2"],
            r"faults\[0\]\.envs: must be environment ids of the run \(\[0, 1\]\), got \[2\]",
        ),
        (  # every grid point is environment 0: an id of 2 would never fire
            ["faults=[{kind: nan, start: 1, envs: [2]}]", "grid.lam=[0.001,0.01,0.1]"],
            r"faults\[0\]\.envs: must be environment ids of the run \(a grid run's, every point: \[0\]\)",
        ),
        (["ekf.r_std=[1e-3,0]"], r"ekf\.r_std: must be > 0 \(R must be positive definite\)"),
        (["ekf.r_floor=0"], r"ekf\.r_floor: must be > 0 where an output has no measurement noise"),
        (["reference=sinusoid", "reference.period=[0,300]"], r"reference\.period: must be > 0 per output"),
        (["reference.levels=[[0.1,0.2],[0.15]]"], r"reference\.levels\[0\]: must be one level per time \(5"),
        (
            ["case=uncertain", "case.estimate=[az13,az13]"],
            r"case\.estimate: must be distinct parameter names",
        ),
        (["threads=0"], r"threads: must be ≥ 1, or null"),
        (["logger.flush_every=0"], r"logger\.flush_every: must be ≥ 1"),
        (["controller.lam=abc"], r"controller\.lam: must be a number or a list of 2 numbers"),
        (["controller.lam=[0.1,abc]"], r"controller\.lam: must be a number or a list of 2 numbers"),
    ],
)
def test_a_value_the_run_would_fail_on_is_refused_before_it(overrides, says):
    with pytest.raises(ConfigError, match=says):
        validate(compose_config([*overrides, "logger=none"]))


def test_a_per_input_setting_takes_any_sequence_of_numbers():
    import numpy as np
    from omegaconf import OmegaConf

    from rknn_torch.config import per_input

    for value in (
        [0.1, 0.2],
        (0.1, 0.2),
        np.array([0.1, 0.2]),
        torch.tensor([0.1, 0.2]),
        OmegaConf.create([0.1, 0.2]),
    ):
        assert per_input(value, 2, "controller.lam", 1e-2) == pytest.approx([0.1, 0.2]), type(value)
    assert per_input(0.3, 2, "controller.lam", 1e-2) == [0.3, 0.3]
    assert per_input("0.3", 2, "controller.lam", 1e-2) == [0.3, 0.3]
    with pytest.raises(ConfigError, match="controller.lam: must be a number or a list of 2 numbers"):
        per_input({"a": 1}, 2, "controller.lam", 1e-2)


def test_the_checks_leave_what_is_valid_alone():
    for ok in (
        ["case=noise", "ekf.r_floor=0"],  # the noise gives R
        ["faults=[{kind: stuck, start: 5, channel: 1, envs: [1]}]", "batch=2"],
        ["reference.levels=[[0.1,0.2,0.1,0.2,0.1],[0.15]]"],  # one output held at a single level
        ["controller.lam=0.05"],
        ["threads=1", "logger.flush_every=1"],
    ):
        validate(compose_config([*ok, "logger=none"]))


def test_the_schema_holds_no_plant_specific_controller_defaults():
    """The paper's feature lists live in the plant classes, not in the controller's config."""
    src = (Path(__file__).resolve().parents[1] / "rknn_torch" / "config.py").read_text()
    assert not re.search(r"three_tank|van_de_vusse", src), "config.py should not name a plant"

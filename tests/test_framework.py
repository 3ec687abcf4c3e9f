"""The Hydra/TensorBoard framework: experiments end to end, run products, validation, reports.

Every run here is short (6 steps, ~0.2–0.3 s of closed loop at B = 1 plus figures and event
files): the point is the plumbing — composition through Hydra's ``compose`` API, the files a
run writes, the TensorBoard tag layout of the README, the errors of bad configurations — not
control quality, which ``test_loop.py`` covers. The eight experiment runs are made once per
module and shared by the tests that read their products.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

import rknn_torch.app.runner as runner
import rknn_torch.app.schema  # noqa: F401  (registers the structured-config schema)
from rknn_torch.app.report import aims_table, report
from rknn_torch.app.runner import ConfigError, build_simulation, run
from rknn_torch.checkpoint import load_controller
from rknn_torch.plants import PLANTS

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
STEPS = 6
TABLE3_OPS = ("ekf", "estimator", "prediction", "lm", "control_law", "misc")
BASE_FIGURES = ("outputs", "controls", "corrections", "duty_share", "weights")
#: the plants' signal names (the TensorBoard tag layout: environment 0, physical units)
SIGNALS = {
    name: {"y": tuple(s.name for s in cls.outputs), "u": tuple(s.name for s in cls.inputs)}
    for name, cls in PLANTS.items()
}
#: size_guidance 0 = keep every event of every kind
ALL_EVENTS = {
    "scalars": 0,
    "images": 0,
    "tensors": 0,
    "histograms": 0,
    "compressedHistograms": 0,
    "audio": 0,
}


def compose_cfg(overrides: list[str]):
    """Compose ``conf/config.yaml`` with ``overrides`` as a test would (no Hydra CLI)."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def plain(cfg) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(cfg, resolve=True)


@pytest.fixture
def no_simulation(monkeypatch):
    """Make building the closed loop fail loudly: an error must come before any simulation."""

    def _refuse(*args, **kwargs):
        raise AssertionError("the closed loop was built: the error should have come before any work")

    monkeypatch.setattr(runner, "Simulation", _refuse)


@pytest.fixture(scope="module")
def experiment_runs(tmp_path_factory):
    """Lazily run each experiment once (``steps=6``, default TensorBoard logger) for the module."""
    cache: dict[str, tuple[Path, dict, dict]] = {}

    def get(name: str) -> tuple[Path, dict, dict]:
        if name not in cache:
            cfg = compose_cfg([f"experiment={name}", f"steps={STEPS}"])
            out = tmp_path_factory.mktemp(name)
            metrics = run(cfg, out, quiet=True)
            cache[name] = (out, metrics, plain(cfg))
        return cache[name]

    return get


# ---- the eight experiments end to end ----------------------------------------------------
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_runs_end_to_end_writing_every_product(name, experiment_runs):
    out, returned, cfg = experiment_runs(name)
    assert cfg["name"] == name, f"experiment={name} should set name={name}, got {cfg['name']!r}"
    plant = cfg["plant"]["name"]
    uncertain = cfg["case"]["name"] == "uncertain"
    sinusoid = cfg["reference"]["kind"] == "sinusoid"

    mf = out / "metrics.json"
    assert mf.is_file(), f"expected {mf}"
    m = json.loads(mf.read_text())
    assert m["steps"] == STEPS and m["batch"] == 1, (
        f"expected steps={STEPS}, batch=1, got {m['steps']}, {m['batch']}"
    )
    assert m["name"] == name
    assert m["outputs"].keys() == set(SIGNALS[plant]["y"])
    assert m["inputs"].keys() == set(SIGNALS[plant]["u"])
    for y, om in m["outputs"].items():
        for key in ("ise", "iae", "rmse_late"):
            assert set(om[key]) == {"mean", "worst"}, f"outputs.{y}.{key} should hold mean and worst"
            assert math.isfinite(om[key]["mean"]) and om[key]["worst"] >= om[key]["mean"] - 1e-15
        # README: steady_state_rel_error is there for constant stretches, absent for sinusoids
        assert ("steady_state_rel_error" in om) is (not sinusoid), (
            f"outputs.{y}.steady_state_rel_error: expected {'absent' if sinusoid else 'present'} "
            f"for reference {cfg['reference']['kind']}"
        )
        if not sinusoid:
            assert set(om["steady_state_rel_error"]) == {"mean", "worst"}
    for u, im in m["inputs"].items():
        share = im["du_share_late"]
        assert set(share) == {"mean", "worst"} and 0.0 <= share["mean"] <= 1.0, f"inputs.{u}.du_share_late"
    for key in ("nonfinite_steps", "bound_violations"):
        assert set(m[key]) == {"mean", "worst"}
        assert m[key]["worst"] == 0, f"{key}: expected 0 in a 6-step run, got {m[key]}"
    assert math.isfinite(m["loop_ms"]["total"]["median"]) and m["loop_ms"]["total"]["median"] > 0
    for op in TABLE3_OPS:
        assert set(m["loop_ms"][op]) >= {"median", "max"}, f"loop_ms.{op}"
    if uncertain:
        est = cfg["case"]["estimate"]
        assert list(m["params"]) == est, f"params: expected {est}, got {list(m.get('params', {}))}"
        for p in est:
            assert set(m["params"][p]["param_rel_rmse_late"]) == {"mean", "worst"}
            assert set(m["params"][p]["rmse_late"]) == {"mean", "worst"}
    else:
        assert "params" not in m, "params: only the uncertain cases estimate parameters"
    # run() returns what it wrote (wall_s etc. included)
    assert json.loads(json.dumps(returned)) == m

    figs = {p.stem for p in (out / "figures").glob("*.png")}
    expected = set(BASE_FIGURES) | ({"params"} if uncertain else set())
    traj_r = torch.load(out / "trajectory.pt", weights_only=False)["traj"]["r"][0]
    if not sinusoid and bool((traj_r[1:] != traj_r[:-1]).any()):
        expected.add("switches")  # a set-point change within the run: its zoomed panel
    assert figs == expected, f"figures: expected {sorted(expected)}, got {sorted(figs)}"
    for f in expected:
        assert (out / "figures" / f"{f}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{f}.png is no PNG"
    assert list((out / "tb").glob("events.out.tfevents.*")), "expected TensorBoard event files under tb/"

    traj = torch.load(out / "trajectory.pt", map_location="cpu", weights_only=False)
    assert traj["meta"]["plant"] == plant
    assert traj["traj"]["y"].shape == (1, STEPS, 2) and traj["traj"]["u"].shape == (1, STEPS, 2)
    assert list(traj["meta"]["estimated"]) == (cfg["case"]["estimate"] if uncertain else [])
    ck = torch.load(out / "controller.pt", map_location="cpu", weights_only=False)
    assert ck["plant"] == plant and ck["theta"].shape[0] == 1
    assert bool(torch.isfinite(ck["theta"]).all())
    cj = json.loads((out / "config.json").read_text())
    assert cj["name"] == name and cj["steps"] == STEPS


# ---- TensorBoard: tags, one event per step, figures, hparams ------------------------------
def _accumulator(tb_dir: Path) -> EventAccumulator:
    ea = EventAccumulator(str(tb_dir), size_guidance=ALL_EVENTS)
    ea.Reload()
    return ea


def _hparams(ea: EventAccumulator) -> tuple[dict, list[str]]:
    """The hparams plugin's session-start hparams and experiment metric tags, decoded."""
    content = ea.PluginTagToContent("hparams")
    assert content, "expected hparams plugin data in the event files"
    hparams: dict = {}
    metric_tags: list[str] = []
    for raw in content.values():
        data = plugin_data_pb2.HParamsPluginData.FromString(raw)
        if data.HasField("session_start_info"):
            for k, v in data.session_start_info.hparams.items():
                hparams[k] = getattr(v, v.WhichOneof("kind"))
        if data.HasField("experiment"):
            metric_tags += [mi.name.tag for mi in data.experiment.metric_infos]
    return hparams, metric_tags


@pytest.mark.parametrize("name", ["tts_uncertain", "vdv_noise_staircase"])
def test_tensorboard_event_files_hold_the_documented_tags_and_hparams(name, experiment_runs):
    out, metrics, cfg = experiment_runs(name)
    plant = cfg["plant"]["name"]
    ea = _accumulator(out / "tb")
    tags = ea.Tags()
    scalars = set(tags["scalars"])

    expected = {"objective/F", "lm/mu"} | {f"time_ms/{op}" for op in TABLE3_OPS}
    for y in SIGNALS[plant]["y"]:
        expected |= {f"output/{y}", f"reference/{y}", f"measured/{y}"}
    for u in SIGNALS[plant]["u"]:
        expected |= {f"control/{u}", f"control_nn/{u}", f"correction/{u}"}
    estimated = cfg["case"]["estimate"]
    for p in estimated:
        expected |= {f"param/{p}", f"param_true/{p}"}
    assert expected <= scalars, f"missing scalar tags: {sorted(expected - scalars)}"
    if not estimated:
        assert not {t for t in scalars if t.startswith("param")}, "param tags only for uncertain cases"
    for tag in expected:
        steps = [e.step for e in ea.Scalars(tag)]
        assert steps == list(range(STEPS)), f"{tag}: expected one event per step 0..{STEPS - 1}, got {steps}"

    # the logged values are the saved trajectory's (environment 0, physical units)
    traj = torch.load(out / "trajectory.pt", map_location="cpu", weights_only=False)["traj"]
    y0 = SIGNALS[plant]["y"][0]
    logged = torch.tensor([e.value for e in ea.Scalars(f"output/{y0}")], dtype=torch.float64)
    torch.testing.assert_close(logged, traj["y"][0, :, 0], rtol=1e-6, atol=0.0)  # float32 events

    figures = set(BASE_FIGURES) | ({"params"} if estimated else set())
    images = set(tags["images"])
    assert {f"figures/{f}" for f in figures} == images, f"image tags: got {sorted(images)}"
    for f in figures:
        img = ea.Images(f"figures/{f}")
        assert len(img) == 1 and img[0].step == STEPS - 1 and img[0].width > 0

    hparams, metric_tags = _hparams(ea)
    assert hparams["controller.horizon"] == cfg["controller"]["horizon"]
    assert hparams["plant.name"] == plant and hparams["name"] == name
    assert hparams["case.name"] == cfg["case"]["name"]
    assert metric_tags and all(t.startswith("metric/") for t in metric_tags), metric_tags[:5]
    for key in ("outputs/" + y0 + "/ise/mean", "nonfinite_steps/worst", "loop_ms/total/median", "steps"):
        assert f"metric/{key}" in metric_tags, f"expected hparams metric metric/{key}"
    if estimated:
        assert f"metric/params/{estimated[0]}/param_rel_rmse_late/mean" in metric_tags
    # the metric values are written next to the hparams, one scalar event each
    ise = ea.Scalars(f"metric/outputs/{y0}/ise/mean")
    assert len(ise) == 1 and ise[0].value == pytest.approx(metrics["outputs"][y0]["ise"]["mean"], rel=1e-6)
    assert not (set(metric_tags) & expected), "hparams metric names must not clash with scalar tags"


# ---- validation: the key in the message, before any work ----------------------------------
BAD_CONFIGS = [
    (["controller.sigma0=-1"], "controller.sigma0"),
    (["controller.sigma0=0"], "controller.sigma0"),
    (["controller.horizon=0"], "controller.horizon"),
    (["controller.neurons=0"], "controller.neurons"),
    (["case.noise_std=[-0.1,0.1]"], "case.noise_std"),
    (["controller.lm.mu_min=10", "controller.lm.mu_max=1"], "controller.lm.mu_min"),
    (["estimator.params=[nope]"], "estimator.params"),
    (["case.estimate=[nope]"], "case.estimate"),
    (["controller.features=[y3]"], "controller.features"),
    (["controller.features=[y1,foo1]"], "controller.features"),
    (["controller.lam=[0.1]"], "controller.lam"),
    (["controller.lam=[0.1,0.1,0.1]"], "controller.lam"),
    (["experiment=vdv_nominal_staircase", "controller.features=[e1,d2e3]"], "controller.features"),
    (["+controller.horizn=3"], "controller.horizn"),  # a "+"-added key gets past Hydra's schema
    (["+controller.lm.mu00=1"], "controller.lm.mu00"),
    (["+foo=1"], "foo"),
    (["logger.log_every=0"], "logger.log_every"),
    (["controller.bound_penalty=-1"], "controller.bound_penalty"),
    (["model.substeps=0"], "model.substeps"),
    (["model.derivatives=numeric"], "model.derivatives"),
    (["controller.lm.stall_patience=-1"], "controller.lm.stall_patience"),
]


@pytest.mark.parametrize(("overrides", "key"), BAD_CONFIGS, ids=[" ".join(o) for o, _ in BAD_CONFIGS])
def test_bad_configuration_fails_before_the_run_naming_the_key(overrides, key, tmp_path, no_simulation):
    cfg = compose_cfg([*overrides, f"steps={STEPS}", "logger=none"])
    with pytest.raises(ConfigError, match=f"^{re.escape(key)}: "):
        run(cfg, tmp_path, quiet=True)
    assert not (tmp_path / "metrics.json").exists(), "a failed validation must not write metrics.json"
    # ConfigError is a ValueError: callers catching ValueError see it too
    with pytest.raises(ValueError, match=re.escape(key)):
        runner.validate(plain(cfg))


def test_the_readme_example_message_for_a_negative_sigma0(tmp_path, no_simulation):
    cfg = compose_cfg(["controller.sigma0=-1", "logger=none"])
    with pytest.raises(ConfigError) as err:
        run(cfg, tmp_path, quiet=True)
    assert str(err.value) == "controller.sigma0: must be > σ_min = 1e-3 (σ₀ > 0), got -1.0"


def test_a_feature_for_an_output_the_plant_lacks_says_which():
    with pytest.raises(ConfigError, match=r"controller\.features: .*'y3'.*output 3.*has 2"):
        runner.validate(plain(compose_cfg(["controller.features=[y3]"])))


# ---- the structured schema: typos and wrong types -----------------------------------------
def test_a_typo_in_a_key_fails_through_the_schema_with_the_full_key():
    with pytest.raises(ConfigCompositionException, match="horizn") as err:
        compose_cfg(["controller.horizn=3"])
    assert "controller.horizn" in str(err.value) + str(err.value.__cause__)


def test_a_typo_in_a_nested_key_names_the_full_key():
    with pytest.raises(ConfigCompositionException, match=r"controller\.lm\.mu00"):
        compose_cfg(["controller.lm.mu00=1"])


@pytest.mark.parametrize(
    ("override", "key"), [("controller.horizon=abc", "controller.horizon"), ("batch=x", "batch")]
)
def test_a_wrong_type_fails_through_the_schema_with_the_full_key(override, key):
    with pytest.raises(ConfigCompositionException) as err:
        compose_cfg([override])
    text = f"{err.value}\n{err.value.__cause__}"
    assert key in text, f"expected the key {key!r} in the error, got {text!r}"
    assert f"full_key: {key}" in str(err.value.__cause__)


# ---- output directory ---------------------------------------------------------------------
@pytest.mark.parametrize("where", ["under_a_file", "is_a_file"])
def test_an_unwritable_output_directory_fails_with_permission_error_before_work(
    where, tmp_path, no_simulation
):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a regular file")
    out = blocker / "run" if where == "under_a_file" else blocker
    with pytest.raises(PermissionError, match="not writable"):
        run(compose_cfg(["logger=none"]), out, quiet=True)
    assert blocker.read_text() == "a regular file"


# ---- report and aims ------------------------------------------------------------------------
def test_report_rebuilds_figures_and_tables_from_two_finished_runs(experiment_runs, tmp_path):
    dir_a, _, _ = experiment_runs("tts_nominal_staircase")
    dir_b, _, _ = experiment_runs("vdv_uncertain")
    out = tmp_path / "report"
    md = report([dir_a, dir_b], out)
    assert md == out / "report.md" and md.is_file() and (out / "report.csv").is_file()
    lines = md.read_text().splitlines()
    rows = [ln for ln in lines[2:] if ln.startswith("| ")]
    assert len(rows) == 2, f"expected two rows in report.md, got {lines}"
    assert rows[0].startswith("| tts_nominal_staircase |") and rows[1].startswith("| vdv_uncertain |"), rows
    header = lines[0]
    assert "outputs/y1/ise/mean" in header and "params/C_A0/param_rel_rmse_late/mean" in header, header
    rebuilt = {p.name: {f.stem for f in p.glob("*.png")} for p in (out / "figures").iterdir()}
    assert rebuilt == {
        f"tts_nominal_staircase_{dir_a.name}": set(BASE_FIGURES),
        f"vdv_uncertain_{dir_b.name}": {*BASE_FIGURES, "params"},
    }, f"figures rebuilt from trajectory.pt: got {rebuilt}"

    aims = aims_table([dir_a, dir_b], out)
    assert aims == out / "aims.md"
    text = aims.read_text()
    assert "| tts_nominal_staircase | steady_state_rel_error y1 |" in text
    assert "| vdv_uncertain | param_rel_rmse_late C_A0 |" in text
    assert "| vdv_uncertain | rmse_late ÷ r T |" in text
    assert text.count("| nonfinite_steps |") == 2


def test_report_refuses_a_directory_without_runs(tmp_path):
    with pytest.raises(FileNotFoundError, match="no run directory"):
        report([tmp_path], tmp_path / "out")


# ---- warm start from a checkpoint -----------------------------------------------------------
def test_a_warm_start_loads_the_saved_weights(experiment_runs, tmp_path):
    prev, _, _ = experiment_runs("tts_nominal_staircase")
    ck = prev / "controller.pt"
    saved = torch.load(ck, map_location="cpu", weights_only=False)["theta"]
    cold_cfg = compose_cfg(["experiment=tts_nominal_staircase", "steps=2", "logger=none"])
    warm_cfg = compose_cfg(
        ["experiment=tts_nominal_staircase", "steps=2", "logger=none", f"controller.init={ck}"]
    )

    warm = build_simulation(plain(warm_cfg))[0].controller
    torch.testing.assert_close(warm.theta, saved.to(warm.theta.dtype), rtol=0, atol=0)
    cold = build_simulation(plain(cold_cfg))[0].controller
    assert not torch.equal(cold.theta, warm.theta), "the previous run should have adapted Θ"

    run(warm_cfg, tmp_path / "warm", quiet=True)
    run(cold_cfg, tmp_path / "cold", quiet=True)
    u_warm = torch.load(tmp_path / "warm" / "trajectory.pt", weights_only=False)["traj"]["u_nn"][0, 0]
    u_cold = torch.load(tmp_path / "cold" / "trajectory.pt", weights_only=False)["traj"]["u_nn"][0, 0]
    assert not torch.allclose(u_warm, u_cold), f"first u_nn should differ: warm {u_warm}, cold {u_cold}"
    assert load_controller(tmp_path / "warm" / "controller.pt", "three_tank", warm.features.names, 2)["plant"]


def test_a_checkpoint_of_the_other_plant_is_refused(experiment_runs, tmp_path, no_simulation):
    prev, _, _ = experiment_runs("tts_nominal_staircase")
    cfg = compose_cfg(
        ["experiment=vdv_nominal_staircase", "logger=none", f"controller.init={prev / 'controller.pt'}"]
    )
    with pytest.raises(ValueError, match=r"controller\.init: .*plant 'three_tank' ≠ 'van_de_vusse'"):
        run(cfg, tmp_path, quiet=True)
    assert not (tmp_path / "metrics.json").exists()


def test_a_missing_checkpoint_is_refused_before_work(tmp_path, no_simulation):
    cfg = compose_cfg(["logger=none", f"controller.init={tmp_path / 'nope.pt'}"])
    with pytest.raises(FileNotFoundError, match=r"controller\.init: no checkpoint"):
        run(cfg, tmp_path / "out", quiet=True)

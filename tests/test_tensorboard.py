"""TensorBoard while a run goes, its HParams columns and chart layout, and the figures a reader of
the paper expects (units, bounds, readings, zoomed switches, overlays)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from rknn_torch.app.compose import compose_config
from rknn_torch.app.report import report
from rknn_torch.app.runner import run
from rknn_torch.app.tensorboard import HEADLINE, RunLogger, hparam_columns


def _scalars(tb: Path) -> dict[str, list]:
    ea = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    ea.Reload()
    return {t: ea.Scalars(t) for t in ea.Tags()["scalars"]}


def _rec(n: int) -> dict:
    z = torch.zeros(1, 2, dtype=torch.float64)
    return {
        "y": z + n,
        "r": z + 1,
        "y_meas": z + n,
        "u": z,
        "u_nn": z,
        "du": z,
        "F": torch.zeros(1),
        "mu": torch.zeros(1),
        "theta_hat": torch.zeros(1, 0),
        "theta_true": torch.zeros(1, 0),
    }


def test_scalars_are_on_disk_while_the_run_goes(tmp_path):
    logger = RunLogger(
        tmp_path, [("y1", "m"), ("y2", "m")], [("u1", "m³/s"), ("u2", "m³/s")], [], flush_every=5
    )
    for n in range(12):
        logger.step(n, _rec(n), {"ekf": 0.1})
    seen = _scalars(tmp_path)  # read before close: what TensorBoard shows during the run
    assert [e.step for e in seen["output/y1"]][:11] == list(range(11)), "flushed every 5 steps"
    logger.close()
    assert [e.value for e in _scalars(tmp_path)["output/y1"]] == [float(n) for n in range(12)]


def test_hparams_columns_are_the_swept_keys_and_the_headline_settings():
    cfg = compose_config(["controller.horizon=3", "case=noise", "grid.sigma0=[2.0,4.0]"])
    cols = hparam_columns(
        cfg, ["controller.horizon=3", "case=noise", "grid.sigma0=[2.0,4.0]", "hydra.run.dir=x"]
    )
    assert set(cols) == {*HEADLINE, "grid.sigma0"}, sorted(cols)
    assert (
        cols["controller.horizon"] == 3
        and cols["case.name"] == "noise"
        and cols["grid.sigma0"] == "[2.0, 4.0]"
    )
    assert len(hparam_columns(cfg, None)) == len(HEADLINE), "not every one of the config's keys"


def test_the_vectorised_sweep_runs_with_the_default_logger(tmp_path):
    """A grid (list-valued keys, a list of per-point rows in the metrics) through TensorBoard's hparams."""
    cfg = compose_config(["experiment=tts_nominal_staircase", "grid.sigma0=[2.0,4.0]", "steps=5"])
    m = run(cfg, tmp_path, quiet=True, overrides=["grid.sigma0=[2.0,4.0]"])
    assert len(m["grid"]) == 2 and list((tmp_path / "tb").glob("events.out.tfevents.*"))
    ea = EventAccumulator(str(tmp_path / "tb"))
    ea.Reload()
    assert "custom_scalars" in ea.PluginTagToContent("custom_scalars") or ea.PluginTagToContent(
        "custom_scalars"
    )


@pytest.mark.slow  # ~8 s (CI runs it)
def test_figures_show_units_bounds_readings_and_zoomed_switches_and_report_overlays(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    base = [
        "experiment=tts_noise_staircase",
        "steps=200",
        "plant.staircase.times=[0,100]",
        "plant.staircase.levels=[[0.2,0.25],[0.15]]",
        "logger.tensorboard=false",
    ]
    run(compose_config(base), a, quiet=True)
    run(compose_config([*base, "controller.horizon=3"]), b, quiet=True)
    figs = {p.stem for p in (a / "figures").glob("*.png")}
    assert {"outputs", "controls", "switches"} <= figs, figs
    from rknn_torch.figures import make_figures

    payload = torch.load(a / "trajectory.pt", weights_only=False)
    f = make_figures(
        payload["traj"], payload["meta"], tmp_path / "again", title="tts_noise_staircase — three_tank"
    )
    ax_u = f["controls"].axes[0]
    assert ax_u.get_ylabel() == "u1 [m³/s]", "units as written in the paper, not as typed"
    lines_at = {round(ln.get_ydata()[0], 12) for ln in ax_u.get_lines() if len(set(ln.get_ydata())) == 1}
    assert {0.0, 1e-4} <= lines_at, "the input bounds are drawn"
    labels = [ln.get_label() for ln in f["outputs"].axes[0].get_lines()]
    assert "reading" in labels, "the noise case shows the readings"
    assert "three_tank" in f["outputs"]._suptitle.get_text()
    md = report([a, b], tmp_path / "report")
    assert (md.parent / "figures" / "overlay_three_tank.png").is_file(), "report overlays runs of one plant"

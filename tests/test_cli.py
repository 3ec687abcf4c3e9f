"""The command line as a user meets it: one ``error:`` line and status 2 for bad input, before any
work; Ctrl-C that keeps the work and says how to resume; run.log; warnings about references."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
import torch
from helpers import ROOT, cli, start_cli, wait_until

from rknn_torch.app.cli import record_failure
from rknn_torch.app.sweep import collect_runs

BAD = [
    (
        ["controller.horizon=-3"],
        "controller.horizon: must be ≥ 2 (K: a one-step horizon cannot steer), got -3",
    ),
    (["batch=0"], "batch: must be ≥ 1, got 0"),
    (["dtype=float16"], "dtype: must be 'float64' or 'float32', got 'float16'"),
    (["controller.init=/no/such/checkpoint.pt"], "controller.init: no checkpoint at /no/such/checkpoint.pt"),
    (["controller.horizn=3"], "controller.horizn: unknown key"),
    (
        ["faults=[{kind: nan, strat: 1}]"],
        "faults: strat: unknown key of a fault (a fault has kind, start, length, channel, value, envs)",
    ),
    (["faults=[{kind: nan, start: 1, channel: 7}]"], "faults[0].channel: must be an output index in [0, 1]"),
    (["reference=constant", "plant.constant.value=[.nan,0.2]"], "reference.value: must be finite numbers"),
    (["reference=constant", "plant.constant.value=[-0.1,0.2]"], "within the physical range of y1"),
    (["resume=/no/such/run"], "resume: no checkpoint at /no/such/run/checkpoint.pt"),
]
if not torch.cuda.is_available():
    BAD.append(
        (["device=cuda"], "device: 'cuda' asked for, but this torch build or machine has no CUDA device")
    )


@pytest.mark.parametrize(("args", "says"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_a_bad_setting_is_one_error_line_with_status_2_and_no_run_directory(args, says, tmp_path):
    out = tmp_path / "run"
    res = cli(*args, "steps=3", "logger=none", f"hydra.run.dir={out}")
    assert res.returncode == 2, f"expected exit status 2, got {res.returncode}\n{res.stderr}"
    assert res.stderr.startswith("error: ") and says in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    assert not out.exists(), "the error must come before the run directory is made"


def test_debug_shows_the_traceback():
    res = cli("batch=0", "--debug")
    assert res.returncode != 0 and "Traceback" in res.stderr and "ConfigError: batch" in res.stderr


def test_an_unwritable_output_directory_names_hydra_run_dir(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    res = cli("steps=3", "logger=none", f"hydra.run.dir={blocker / 'run'}")
    assert (
        res.returncode == 2 and res.stderr.startswith("error: hydra.run.dir: ") and "is a file" in res.stderr
    )


def test_every_sweep_point_is_checked_before_the_first_job(tmp_path):
    sweep = tmp_path / "sweep"
    res = cli("-m", "controller.horizon=3,0", "steps=3", "logger=none", f"hydra.sweep.dir={sweep}")
    assert res.returncode == 2
    assert (
        res.stderr.startswith("error: sweep point 1 (controller.horizon=0")
        and "controller.horizon" in res.stderr
    )
    assert not sweep.exists(), "no job may start when one sweep point is bad"


def test_a_scalar_lambda_is_accepted_for_every_input(tmp_path):
    res = cli("controller.lam=0.1", "steps=3", "logger=none", f"hydra.run.dir={tmp_path / 'run'}")
    assert res.returncode == 0, res.stderr
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["controller"]["lam"] == 0.1


def test_an_unreachable_set_point_is_warned_about_by_name_and_value(tmp_path):
    out = tmp_path / "run"
    res = cli(
        "reference=constant",
        "plant.constant.value=[0.9,0.2]",
        "steps=3",
        "logger=none",
        f"hydra.run.dir={out}",
    )
    assert res.returncode == 0, res.stderr
    assert (
        "WARNING: reference: the set-point (y1 = 0.9 m, y2 = 0.2 m) needs inputs outside their bounds"
        in res.stderr
    )
    m = json.loads((out / "metrics.json").read_text())
    assert m["warnings"] and "y1 = 0.9 m" in m["warnings"][0]
    assert "WARNING: reference: the set-point (y1 = 0.9 m" in res.stdout, "the summary repeats it at the end"
    assert "WARNING: reference" in (out / "run.log").read_text(), "everything printed goes to run.log too"


def test_everything_the_run_prints_goes_to_run_log(tmp_path):
    out = tmp_path / "run"
    res = cli("steps=5", "logger=none", f"hydra.run.dir={out}")
    assert res.returncode == 0
    log = (out / "run.log").read_text()
    assert "run three_tank_nominal_staircase: 5 steps" in log and "files: " in log
    assert "run three_tank_nominal_staircase: 5 steps" in res.stdout


@pytest.mark.slow  # ~45 s of subprocess runs (CI runs it)
def test_ctrl_c_saves_the_step_prints_the_resume_command_and_the_resumed_run_is_exact(tmp_path):
    """SIGINT stops between two steps, writes checkpoint.pt with the trajectory so far, prints the
    exact resume command and exits with status 130; the resumed run, in the same directory, gives
    the trajectory of an uninterrupted run to the last bit."""
    common = ["experiment=tts_noise_staircase", "steps=1500", "logger=none", "checkpoint_every=0"]
    run_dir = tmp_path / "interrupted"
    proc = start_cli(*common, f"hydra.run.dir={run_dir}")
    wait_until((run_dir / "run.log").exists, 120)  # the job has started
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"resume with: python scripts/run.py resume={run_dir}" in err
    assert "Traceback" not in err
    ck = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    n = ck["state"]["n"]
    assert 0 < n < 1500 and ck["traj"]["y"].shape[1] == n, "the checkpoint holds the steps run so far"
    assert not (run_dir / "metrics.json").exists()
    res = cli(f"resume={run_dir}")
    assert res.returncode == 0, res.stderr
    assert f"resuming tts_noise_staircase at step {n} of 1500" in res.stdout
    full = tmp_path / "full"
    assert cli(*common, f"hydra.run.dir={full}").returncode == 0
    a = torch.load(full / "trajectory.pt", weights_only=False)["traj"]
    b = torch.load(run_dir / "trajectory.pt", weights_only=False)["traj"]
    for key in ("y", "u", "u_nn", "du", "x_hat", "theta"):
        assert torch.equal(a[key], b[key]), f"{key}: the resumed run differs from the uninterrupted one"
    stray = [
        p
        for p in (ROOT / "outputs" / "runs").glob("*tts_noise_staircase")
        if p.stat().st_mtime > time.time() - 120
    ]
    assert not stray, f"resume should not make another run directory: {stray}"


BROKEN_PLANT = """
import torch
from rknn_torch.plants import register_plant
from rknn_torch.plants.three_tank import ThreeTank


@register_plant
class BrokenTank(ThreeTank):
    name = "broken_tank"

    def f(self, x, u, p):  # fails in a run of 7 environments, and only there
        if x.shape[0] == 7:
            raise RuntimeError("the plant model broke")
        return super().f(x, u, p)

    def hold(self, u, p):
        if u.shape[0] == 7:
            raise RuntimeError("the plant model broke")
        return super().hold(u, p)
"""


@pytest.mark.slow  # ~13 s of subprocess runs (CI runs it)
def test_a_failed_sweep_job_leaves_its_error_gets_a_summary_row_and_the_sweep_ends_with_status_1(tmp_path):
    """A job that fails while it runs (not a bad setting: those stop the sweep before it starts)
    writes error.txt, the other jobs run, summary.md has its row, and the command exits 1."""
    (tmp_path / "broken_tank.py").write_text(BROKEN_PLANT)
    sweep = tmp_path / "sweep"
    res = cli(
        "-m",
        "plant.module=broken_tank",
        "plant.name=broken_tank",
        "batch=1,7",
        "steps=3",
        "logger=none",
        f"hydra.sweep.dir={sweep}",
        env={"PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"},
    )
    assert res.returncode == 1, res.stderr[-2000:]
    assert "error: 1 of 2 jobs failed" in res.stderr, res.stderr[-2000:]
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name.split("_")[0] for p in jobs] == ["0", "1"]
    assert (jobs[0] / "metrics.json").exists()
    text = (jobs[1] / "error.txt").read_text()
    assert text.startswith("error: the plant model broke") and "Traceback" in text
    assert "the plant model broke" in (jobs[1] / "run.log").read_text()
    rows = collect_runs(jobs)
    assert [r["status"] for r in rows] == ["ok", "error: the plant model broke"]
    summary = (sweep / "summary.md").read_text()
    assert "error: the plant model broke" in summary and summary.count("\n| ") == 2  # one row per job


def test_a_failed_job_in_a_sweep_is_recorded_and_swallowed_a_single_run_re_raises(tmp_path):
    job = tmp_path / "3_controller.horizon=5"
    with record_failure(job, single=False) as rec:
        raise RuntimeError("the plant model broke")
    assert rec.failed
    assert (job / "error.txt").read_text().startswith("error: the plant model broke")
    with pytest.raises(RuntimeError), record_failure(tmp_path / "single", single=True):
        raise RuntimeError("the plant model broke")
    assert (tmp_path / "single" / "error.txt").exists()

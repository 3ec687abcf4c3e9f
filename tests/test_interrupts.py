"""Ctrl-C where a run is not between two steps: after the last step (while the results are
written), in a sweep, and the resume command a sweep job's directory needs; a resume that
rewrites a finished run's products and one that follows a failure."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import time

import pytest
from helpers import ROOT, cli, start_cli, wait_until
from hydra.core.override_parser.overrides_parser import OverridesParser
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import rknn_torch.app.runner as runner_mod
from rknn_torch.app.cli import Interrupted
from rknn_torch.app.compose import compose_config
from rknn_torch.app.runner import run
from rknn_torch.app.sweep import resume_command


@pytest.mark.parametrize(
    "name",
    [
        "plain_run-1",
        "0_controller.horizon=3,case=noise",
        "a dir with spaces",
        "it's $HOME",
        'say "a\\b"',
        "back\\'slash",
        "end\\",
        "home~run",
    ],
)
def test_the_resume_command_gives_hydra_the_directory_as_it_is(tmp_path, name):
    """The printed command, split as a shell splits it and parsed as Hydra parses it, names the
    directory exactly (a sweep job's ``=`` and ``,`` are Hydra syntax unless quoted)."""
    d = tmp_path / name
    words = shlex.split(resume_command(d))
    assert words[:2] == ["python", "scripts/run.py"] and len(words) == 3, words
    (override,) = OverridesParser.create().parse_overrides([words[2]])
    assert override.key_or_group == "resume" and override.value() == str(d)


def test_ctrl_c_while_the_results_are_written_completes_them_then_stops(tmp_path, monkeypatch):
    """The signal arrives after the last step: the run's files are written in full (before, a raw
    KeyboardInterrupt left the figures and run.log unwritten), and then it stops as a Ctrl-C
    does, so that a sweep does not start its next job."""
    original = runner_mod.save_controller

    def signal_then_save(*a, **k):
        os.kill(os.getpid(), signal.SIGINT)
        return original(*a, **k)

    monkeypatch.setattr(runner_mod, "save_controller", signal_then_save)
    cfg = compose_config(["steps=8", "logger.tensorboard=false", "logger.progress=false"])
    with pytest.raises(
        Interrupted, match="SIGINT: arrived after the last step; the run's results are complete"
    ):
        run(cfg, tmp_path, quiet=True)
    for f in ("metrics.json", "trajectory.pt", "controller.pt", "config.json", "figures/outputs.png"):
        assert (tmp_path / f).is_file(), f
    log = (tmp_path / "run.log").read_text()
    assert "run three_tank_nominal_staircase: 8 steps" in log and "arrived after the last step" in log


def test_a_late_ctrl_c_in_a_sweep_stops_it_after_that_job(tmp_path):
    """The sweep's first job is signalled while it writes its results (a sitecustomize hook in
    the subprocess): it completes, the second job does not start, the command exits 130."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        "import os, signal\n"
        "import rknn_torch.app.runner as r\n"
        "_orig = r.save_controller\n"
        "def _late(*a, **k):\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    return _orig(*a, **k)\n"
        "r.save_controller = _late\n"
    )
    sweep = tmp_path / "sweep"
    env = {"PYTHONPATH": os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")])}
    res = cli("-m", "seed=0,1", "steps=4", "logger=none", f"hydra.sweep.dir={sweep}", timeout=300, env=env)
    assert res.returncode == 130, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 1 and (sweep / jobs[0] / "metrics.json").is_file(), jobs
    assert "1 runs" in res.stdout and "interrupted" not in (sweep / "summary.md").read_text()


def test_resuming_a_finished_run_logs_its_figures_and_hparams_once(tmp_path):
    """Its files are written again; its TensorBoard run, complete, is left as it was (before, the
    figures and the HParams row were logged a second time)."""
    common = ["steps=6", "checkpoint_every=3", "logger.progress=false"]
    run(compose_config(common), tmp_path, quiet=True)
    events = {p: p.read_bytes() for p in (tmp_path / "tb").rglob("events.out.tfevents.*")}
    (tmp_path / "error.txt").write_text("error: an earlier failure of this run\n")
    run(compose_config([*common, f"resume={tmp_path}"]), tmp_path / "unused", quiet=True)
    assert not (tmp_path / "error.txt").exists(), "the run succeeded: no error is left beside it"
    after = {p: p.read_bytes() for p in (tmp_path / "tb").rglob("events.out.tfevents.*")}
    assert after == events, "the resume wrote TensorBoard events"
    images = 0
    for path in after:
        ea = EventAccumulator(str(path), size_guidance={"images": 0})
        ea.Reload()
        images += len(ea.Images("figures/outputs")) if "figures/outputs" in ea.Tags()["images"] else 0
    assert images == 1, f"figures/outputs logged {images} times"


def test_a_resume_into_another_directory_is_refused_before_hydra_writes_there(tmp_path):
    run(compose_config(["steps=3", "logger=none"]), tmp_path / "done", quiet=True)
    other = tmp_path / "other"
    res = cli(f"resume={tmp_path / 'done'}", f"hydra.run.dir={other}")
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: hydra.run.dir: a resumed run continues in its own directory")
    assert not other.exists()


@pytest.mark.slow  # ~40 s of subprocess runs (CI runs it)
def test_ctrl_c_in_a_sweep_stops_it_writes_the_summary_and_the_printed_command_resumes(tmp_path):
    """Job 0 is interrupted: the sweep does not go on to jobs 1 and 2 (before, Hydra's basic
    launcher ran them and ended with a traceback and status 1), exits 130, its summary has the
    interrupted job's row, and the resume command printed — a job directory holds ``=`` and
    ``,`` — continues the job to its end."""
    sweep = tmp_path / "sweep"
    common = ["experiment=tts_noise_staircase", "steps=1500", "logger=none", "checkpoint_every=0"]
    proc = start_cli("-m", "controller.horizon=3,5,8", *common, f"hydra.sweep.dir={sweep}")
    wait_until(lambda: any(sweep.glob("0_*/run.log")), 120)  # job 0 has started
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 1 and jobs[0].startswith("0_") and "controller.horizon=3" in jobs[0], jobs
    job = sweep / jobs[0]
    hint = next(ln for ln in err.splitlines() if ln.startswith("resume with: "))[len("resume with: ") :]
    assert hint == resume_command(job), hint
    assert f"interrupted: {resume_command(job)}" in (sweep / "summary.md").read_text()
    res = subprocess.run(shlex.split(hint), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert (job / "metrics.json").is_file()


@pytest.mark.slow  # ~40 s: two joblib workers start and run, then one job is resumed
def test_ctrl_c_at_the_terminal_stops_a_joblib_sweep_and_each_running_job_resumes(tmp_path):
    """``launcher=local`` (joblib): a terminal's Ctrl-C reaches every process of the foreground
    group, the workers among them. The command ends with status 130 and no traceback, the jobs
    not started do not run, and each running job resumes: from the checkpoint it saved on the
    signal or — joblib ends the other workers as soon as one job has stopped, or on its own
    interrupt — from its last periodic one. The signal is sent once both jobs are stepping (each
    has saved a periodic checkpoint)."""
    sweep = tmp_path / "sweep"
    proc = start_cli(
        "-m",
        "launcher=local",
        "controller.lam=0.1,0.2,0.3,0.4",
        "steps=1500",
        "batch=1",
        "logger=none",
        "checkpoint_every=100",
        f"hydra.sweep.dir={sweep}",
        start_new_session=True,  # its own process group, as a terminal's foreground job has
    )
    wait_until(lambda: len(list(sweep.glob("[01]_*/checkpoint.pt"))) >= 2, 180)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C at the terminal does
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "Traceback" not in err + out, err + out
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [j.name[:2] for j in jobs] == ["0_", "1_"], jobs  # jobs 2 and 3 never started
    for job in jobs:
        assert (job / "checkpoint.pt").is_file() and not (job / "metrics.json").exists()
    if (sweep / "summary.md").is_file():  # written by the first job to stop
        summary = (sweep / "summary.md").read_text()
        assert all(f"interrupted: {resume_command(job)}" in summary for job in jobs), summary
    res = subprocess.run(
        shlex.split(resume_command(jobs[0])), cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    assert json.loads((jobs[0] / "metrics.json").read_text())["steps"] == 1500

"""Interrupted runs: periodic checkpoints of the whole loop state and ``resume=<run dir>``.

A resumed run must give exactly the trajectory and metrics of the uninterrupted run, and its
TensorBoard files must hold each step once.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import rknn_torch.app.schema  # noqa: F401
import rknn_torch.sim.harness as harness_mod
from rknn_torch.app.runner import load_checkpoint, run

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
# an uncertain case: the estimator state, the time-varying truth and the LM state all matter
BASE = ["case=uncertain", "reference=uncertain", "steps=45", "checkpoint_every=15", "logger.figures=false"]
FIELDS = ("y", "y_meas", "u", "u_nn", "du", "theta", "theta_hat", "mu", "F", "x", "x_hat")


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=overrides)


def _traj(d: Path) -> dict:
    return torch.load(d / "trajectory.pt", weights_only=False)["traj"]


def _same_metrics(a: dict, b: dict) -> None:
    for key in ("outputs", "inputs", "params", "nonfinite_steps", "bound_violations", "counters", "steps"):
        assert a[key] == b[key], f"metrics[{key!r}] differ after resume: {a[key]} vs {b[key]}"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    m = run(compose_cfg([*BASE, "logger.tensorboard=false"]), d, quiet=True)
    return d, m


def test_a_run_interrupted_in_process_resumes_to_the_same_trajectory(uninterrupted, tmp_path, monkeypatch):
    full_dir, full_metrics = uninterrupted
    original = harness_mod.Simulation.step

    def interrupt_at_32(self, *a, **k):
        if self.n == 32:
            raise KeyboardInterrupt
        return original(self, *a, **k)

    monkeypatch.setattr(harness_mod.Simulation, "step", interrupt_at_32)
    with pytest.raises(KeyboardInterrupt):
        run(compose_cfg(BASE), tmp_path, quiet=True)
    assert load_checkpoint(tmp_path)["state"]["n"] == 30, "the last checkpoint is at step 30"
    assert not (tmp_path / "metrics.json").exists()
    monkeypatch.setattr(harness_mod.Simulation, "step", original)
    resumed = run(compose_cfg([f"resume={tmp_path}"]), tmp_path / "unused", quiet=True)
    a, b = _traj(full_dir), _traj(tmp_path)
    for f in FIELDS:
        assert torch.equal(a[f], b[f]), f"{f} differs between the uninterrupted and the resumed run"
    _same_metrics(full_metrics, resumed)
    assert not (tmp_path / "unused").exists(), "a resumed run writes into its own directory"
    # TensorBoard: written once at the end, every step exactly once
    ea = EventAccumulator(str(tmp_path / "tb"), size_guidance={"scalars": 0})
    ea.Reload()
    steps = [e.step for e in ea.Scalars("output/y1")]
    assert steps == list(range(45)), f"expected steps 0..44 once each, got {steps}"


@pytest.mark.parametrize("kill_after", [1, 2])
def test_a_killed_run_resumes_to_the_same_trajectory(uninterrupted, tmp_path, kill_after):
    """SIGKILL a real `scripts/run.py` process once it has written ``kill_after`` checkpoints."""
    full_dir, full_metrics = uninterrupted
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "run.py"),
        *BASE,
        "steps=60",
        "checkpoint_every=15",
        "logger=none",
        f"hydra.run.dir={run_dir}",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = run_dir / "checkpoint.pt"
    deadline = time.time() + 240
    seen = -1
    while time.time() < deadline:
        if ck.exists():
            try:
                seen = load_checkpoint(run_dir)["state"]["n"]
            except Exception:  # mid-replace; os.replace makes this rare
                seen = -1
            if seen >= 15 * kill_after:
                break
        if proc.poll() is not None:
            pytest.fail("the run finished before it could be killed")
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert seen >= 15 * kill_after, "no checkpoint appeared in time"
    assert not (run_dir / "metrics.json").exists(), "the run was killed before finishing"
    # continue the killed 60-step run to its end; its first 45 steps must equal the 45-step run's
    resumed = run(compose_cfg([f"resume={run_dir}"]), tmp_path / "unused", quiet=True)
    assert resumed["steps"] == 60
    a, b = _traj(full_dir), _traj(run_dir)
    for f in FIELDS:
        assert torch.equal(a[f], b[f][:, :45]), f"{f}: the resumed run's first 45 steps differ"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["nonfinite_steps"]["worst"] == 0


def test_resume_of_a_directory_without_checkpoint_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run(compose_cfg([f"resume={tmp_path}"]), tmp_path / "x", quiet=True)


def test_a_checkpoint_with_a_wrong_shape_is_refused(uninterrupted, tmp_path):
    from rknn_torch.app.runner import build_simulation

    ck = load_checkpoint(uninterrupted[0])
    sim, _, _ = build_simulation(ck["config"])
    bad = ck["state"]
    bad["controller"]["theta"] = bad["controller"]["theta"][:, :3]
    with pytest.raises(ValueError, match="controller.theta expected shape"):
        sim.load_state_dict(bad)


def test_a_checkpoint_of_an_older_format_is_refused_naming_both_versions(uninterrupted, tmp_path):
    from rknn_torch.app.runner import CHECKPOINT_VERSION

    ck = load_checkpoint(uninterrupted[0])
    ck["format_version"] = CHECKPOINT_VERSION - 1
    torch.save(ck, tmp_path / "checkpoint.pt")
    with pytest.raises(
        ValueError, match=rf"format version {CHECKPOINT_VERSION - 1}.*version {CHECKPOINT_VERSION}"
    ):
        load_checkpoint(tmp_path)
    torch.save({"something": "else"}, tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="not an rknn-torch loop checkpoint"):
        load_checkpoint(tmp_path)

"""Sweeps beyond one process, tried and not only configured: Hydra's submitit launcher through its
local executor (the SLURM path without a cluster). Slow (one process per job, ~10 s) and only where
the ``slurm`` extra is installed; docs/configuration.md has the measured times and the Ray run."""

from __future__ import annotations

import csv
import importlib.util
import time

import pytest
from helpers import cli


@pytest.mark.slow
def test_a_sweep_runs_through_submitits_local_executor_and_writes_its_summary(tmp_path):
    if importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        pytest.skip("needs the slurm extra: pip install -e '.[slurm]'")
    sweep = tmp_path / "sweep"
    t0 = time.perf_counter()
    res = cli(
        "-m",
        "hydra/launcher=submitit_local",
        "controller.horizon=3,5",
        "steps=50",
        "logger=none",
        f"hydra.sweep.dir={sweep}",
        timeout=600,
    )
    wall = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr[-3000:]
    with (sweep / "summary.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["overrides"].split()[0] for r in rows) == [
        "controller.horizon=3",
        "controller.horizon=5",
    ], rows
    assert all(r["status"] == "ok" and float(r["outputs/y1/ise/mean"]) > 0 for r in rows)
    assert list(sweep.glob(".submitit/*")), "the jobs went through submitit"
    print(f"submitit_local: 2 jobs of 50 steps in {wall:.1f} s")

"""Sweeps through the Hydra CLI: ``scripts/run.py -m`` and ``scripts/report.py`` as subprocesses.

One 2×2 multirun (horizon 2, 3 × case nominal, noise; 4 steps, logger=none) into a temporary
sweep directory, shared by the tests of this module; it takes ~6–10 s on the 2-core machine.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from rknn_torch.app.report import find_runs
from rknn_torch.app.sweep import SweepSummaryCallback

ROOT = Path(__file__).resolve().parents[1]
JOBS = {  # job number → (horizon, case), in the basic launcher's order
    0: ("2", "nominal"),
    1: ("2", "noise"),
    2: ("3", "nominal"),
    3: ("3", "noise"),
}


def job_dir(j: int) -> str:
    """Hydra's override_dirname (keys sorted; launcher, logger keys and the sweep directory excluded in conf/config.yaml) after the number."""
    horizon, case = JOBS[j]
    return f"{j}_case={case},controller.horizon={horizon},steps=4"


def _run(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert proc.returncode == 0, (
        f"{' '.join(args)} exited with {proc.returncode}\n"
        f"--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
    )
    return proc


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    sweep_dir = tmp_path_factory.mktemp("multirun") / "sweep"
    proc = _run(
        [
            "scripts/run.py",
            "-m",
            "controller.horizon=2,3",
            "case=nominal,noise",
            "steps=4",
            "logger=none",
            "logger.figures=false",  # logger keys stay out of the job directory's name
            f"hydra.sweep.dir={sweep_dir}",
        ]
    )
    return sweep_dir, proc


def test_a_2x2_multirun_writes_four_job_dirs_and_a_summary(sweep):
    sweep_dir, proc = sweep
    jobs = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir())
    # job directories are named by their number and overrides (TensorBoard shows these names)
    assert jobs == [job_dir(j) for j in JOBS], f"expected job dirs named by their overrides, got {jobs}"
    for j in JOBS:
        assert (sweep_dir / job_dir(j) / "metrics.json").is_file(), f"job {j}: no metrics.json"
        assert (sweep_dir / job_dir(j) / ".hydra" / "overrides.yaml").is_file()
        assert not (sweep_dir / job_dir(j) / "tb").exists(), "logger=none writes no TensorBoard files"
    assert "sweep summary (4 runs)" in proc.stdout

    with (sweep_dir / "summary.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4, f"expected 4 data rows in summary.csv, got {len(rows)}"
    for j, row in enumerate(rows):
        horizon, case = JOBS[j]
        assert Path(row["dir"]) == sweep_dir / job_dir(j)
        ov = row["overrides"].split()
        assert f"controller.horizon={horizon}" in ov and f"case={case}" in ov, (j, row["overrides"])
        assert row["run"] == f"three_tank_{case}_staircase"
        assert float(row["outputs/y1/ise/mean"]) > 0
    assert len({r["overrides"] for r in rows}) == 4, "the overrides column should tell the jobs apart"

    md = (sweep_dir / "summary.md").read_text().splitlines()
    table_rows = [ln for ln in md[2:] if ln.startswith("| ")]
    assert md[0].startswith("| run | overrides |") and md[1].startswith("|---|")
    assert len(table_rows) == 4, f"expected 4 table rows in summary.md, got {md}"


def test_report_script_prints_the_table_of_a_sweep(sweep, tmp_path):
    sweep_dir, _ = sweep
    out = tmp_path / "report"
    proc = _run(["scripts/report.py", str(sweep_dir), "--no-figures", "--out", str(out)], timeout=120)
    lines = proc.stdout.splitlines()
    assert any(ln.startswith("| run | overrides |") for ln in lines), proc.stdout
    rows = [ln for ln in lines if ln.startswith("| three_tank_")]
    assert len(rows) == 4, f"expected 4 runs in the printed table, got {rows}"
    assert f"report: {out / 'report.md'}" in proc.stdout
    assert (out / "report.csv").is_file()
    assert not (out / "figures").exists(), "--no-figures should rebuild no figures"


def test_summary_and_report_list_jobs_in_numeric_order_past_ten(tmp_path):
    # fake finished jobs 0..11 (no run needed): job 10 must come after job 9, not after job 1
    for j in range(12):
        (tmp_path / str(j)).mkdir()
        metrics = {"name": f"job{j}", "outputs": {"y1": {"ise": {"mean": float(j), "worst": float(j)}}}}
        (tmp_path / str(j) / "metrics.json").write_text(json.dumps(metrics))
    SweepSummaryCallback().on_multirun_end(OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path)}}}))
    with (tmp_path / "summary.csv").open(newline="") as fh:
        runs = [r["run"] for r in csv.DictReader(fh)]
    assert runs == [f"job{j}" for j in range(12)], f"summary rows out of job order: {runs}"
    assert [p.name for p in find_runs([tmp_path])] == [str(j) for j in range(12)]

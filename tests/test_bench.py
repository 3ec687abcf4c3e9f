"""The benchmark's plumbing: the smoke mode's files and keys, Table 3's layout, the guards.

Speed is reported, never asserted: nothing here compares a time with a bound. The smoke run
(both plants, three cases × 5 steps, B ∈ {1, 8} × 1 step, float64, both LM Jacobian paths, in this
process) takes ~10 s on the loaded 2-core machine; the subprocess worker test ~5 s.
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import benchlib as bench
import pytest

from rknn_torch.control import OPERATIONS

ROOT = Path(__file__).resolve().parents[1]
POINT_KEYS = {
    "plant",
    "case",
    "batch",
    "dtype",
    "jacobian",
    "device",
    "status",
    "step_s",
    "median_step_s",
    "env_steps_per_s",
    "us_per_env_step",
    "ops_median_ms",
    "peak_rss_kib",
}


def load_script():
    spec = importlib.util.spec_from_file_location("bench_script", ROOT / "scripts" / "bench.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert load_script().main(["--smoke", "--out", str(out)]) == 0
    return out


def test_smoke_mode_writes_markdown_and_json_with_the_documented_keys(smoke):
    md, js = smoke / "bench.md", smoke / "bench.json"
    assert md.is_file() and js.is_file(), f"expected bench.md and bench.json in {smoke}"
    res = json.loads(js.read_text())
    assert set(res) == set(bench.RESULT_KEYS), (
        f"expected top-level keys {bench.RESULT_KEYS}, got {sorted(res)}"
    )
    for key in ("platform", "cpu_count", "torch", "torch_threads", "load_average_start", "load_average_end"):
        assert key in res["machine"], f"machine description lacks {key!r}"
    assert res["settings"]["smoke"] is True
    assert res["compile"] is None and res["profile"] is None, "compile/profile are off in smoke mode"

    assert set(res["table3"]) == set(bench.PLANT_NAMES)
    for plant, cases in res["table3"].items():
        assert set(cases) == set(bench.CASES), f"{plant}: expected the cases {bench.CASES}"
        for case, r in cases.items():
            assert set(r["ops"]) == set(OPERATIONS), f"{plant}/{case}: ops {sorted(r['ops'])}"
            assert r["steps"] == 5
            for st in (*r["ops"].values(), r["total"]):
                assert set(st) == {"median", "p99", "max"}
            assert r["paper"] == bench.PAPER_TABLE3_MS[plant][case]
            assert r["ratio_max"]["total"] is not None

    points = res["throughput"]
    assert {(p["plant"], p["jacobian"], p["batch"]) for p in points} == {
        (pl, j, b) for pl in bench.PLANT_NAMES for j in bench.JACOBIANS for b in (1, 8)
    }
    for p in points:
        assert p["status"] == "ok", f"smoke point {p['plant']} B={p['batch']} {p['jacobian']}: {p['status']}"
        assert POINT_KEYS <= set(p), f"point lacks {sorted(POINT_KEYS - set(p))}"
        assert set(p["ops_median_ms"]) == {*OPERATIONS, "plant"}
    assert res["memory"]["method"] and len(res["memory"]["rows"]) == 2 * len(bench.JACOBIANS)

    text = md.read_text()
    for heading in ("## Table 3", "## Throughput", "Full ÷ structured", "## Peak memory per environment"):
        assert heading in text, f"bench.md lacks {heading!r}"
    for label in dict(bench.TABLE3_ROWS).values():
        assert label in text, f"bench.md lacks the Table 3 row {label!r}"
    assert "10.56" in text and "16.26" in text, "bench.md should show the paper's Table 3 totals"


def test_table3_operations_are_the_loops_operations_plus_total():
    keys = [k for k, _ in bench.TABLE3_ROWS]
    assert keys[-1] == "total" and set(keys[:-1]) == set(OPERATIONS), (
        f"Table 3 rows {keys} should be rknn_torch.control.OPERATIONS {OPERATIONS} + total"
    )
    for plant, cases in bench.PAPER_TABLE3_MS.items():
        for case, row in cases.items():
            assert set(row) == set(keys), f"paper table {plant}/{case}: {sorted(row)}"
            assert 8.6 <= row["total"] <= 16.3, (
                f"paper total {plant}/{case} = {row['total']} (text: 8.6–16.3 ms)"
            )
            assert (row["estimator"] is None) == (case != "uncertain"), (
                "the estimator runs in the uncertain case only"
            )


def test_skip_reason_stops_a_row_after_a_failure_or_a_predicted_overrun():
    ok = {"status": "ok", "batch": 1024, "median_step_s": 10.0}
    assert bench.skip_reason(None, 1, 60.0) is None
    assert bench.skip_reason(ok, 4096, 60.0) is None  # predicted 40 s
    assert bench.skip_reason(ok, 16384, 60.0).startswith("skipped: too slow (predicted")
    assert bench.skip_reason(ok, 16384, 0.0) is None, "budget 0 = no budget"
    assert bench.skip_reason({"status": "OOM", "batch": 64}, 1024, 60.0) == "skipped: after OOM at B=64"
    slow = {"status": "skipped: too slow (timed step 70.0 s > budget 60 s)", "batch": 64}
    assert bench.skip_reason(slow, 1024, 60.0).startswith("skipped: too slow (row stopped")


@pytest.fixture(scope="module")
def base_cfg():
    return bench.case_config("three_tank", "nominal")


def _spec(base: dict, batch: int) -> dict:
    return {
        "cfg": bench.point_config(base, batch),
        "plant": "three_tank",
        "case": "nominal",
        "warmup": 0,
        "timed": 1,
        "step_budget_s": 0.0,
    }


@pytest.mark.parametrize(
    ("message", "status"),
    [
        ("DefaultCPUAllocator: can't allocate memory: you tried to allocate 1 bytes", "OOM"),
        ("CUDA out of memory. Tried to allocate 2.00 GiB", "OOM"),
        ("shape mismatch", "error: RuntimeError: shape mismatch"),
    ],
)
def test_measure_point_records_oom_and_errors_instead_of_raising(monkeypatch, base_cfg, message, status):
    def fail(cfg):
        raise RuntimeError(message)

    monkeypatch.setattr(bench, "build_simulation", fail)
    res = bench.measure_point(_spec(base_cfg, 2))
    assert res["status"] == status
    assert res["step_s"] == [] and "median_step_s" not in res


def test_worker_subprocess_reports_its_point_with_the_peak_memory(base_cfg):
    job = {"kind": "row", "specs": [_spec(base_cfg, 2)], "step_budget_s": 0.0, "threads": 1}
    points, ended, tail = bench.run_worker(job, timeout_s=300)
    assert ended is None, f"worker ended early: {ended}\n{tail}"
    assert len(points) == 1 and points[0]["batch"] == 2
    p = points[0]
    assert p["status"] == "ok" and p["threads"] == 1 and p["peak_rss_kib"] >= p["rss_after_build_kib"] > 0


def test_memory_per_environment_is_the_increment_over_the_rows_b1_point():
    pts = [
        {
            "plant": "a",
            "dtype": "float64",
            "jacobian": "full",
            "device": "cpu",
            "batch": b,
            "status": "ok",
            "peak_kib": k,
        }
        for b, k in ((1, 1000.0), (11, 1500.0))
    ]
    pts = [{**p, "peak_rss_kib": p.pop("peak_kib")} for p in pts]
    row = bench.memory_table(pts)["rows"][0]
    assert row["reference_kib"] == 1000.0
    assert [q["kib_per_env"] for q in row["points"]] == [None, 50.0]


def test_the_report_names_the_allocator_settings_it_ran_under(monkeypatch):
    """The resident peak depends on the C allocator's settings (``MALLOC_MMAP_THRESHOLD_`` and
    friends): the machine description and the memory table say which were set, or that none was."""
    for k in [k for k in os.environ if k.startswith("MALLOC_") or k in bench.ALLOCATOR_VARS]:
        monkeypatch.delenv(k)
    assert bench.machine_info()["allocator_env"] == {}
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    machine = bench.machine_info()
    assert machine["allocator_env"] == {"MALLOC_MMAP_THRESHOLD_": "131072"}
    point = {"plant": "a", "dtype": "float64", "jacobian": "structured", "device": "cpu", "status": "ok"}
    mem = bench.memory_table(
        [{**point, "batch": 1, "peak_rss_kib": 1e5}, {**point, "batch": 9, "peak_rss_kib": 2e5}]
    )
    mem["method"] = "fresh subprocess per point, ru_maxrss"
    text = bench.markdown_report({"machine": machine, "settings": {"smoke": False}, "memory": mem})
    assert "Allocator: MALLOC_MMAP_THRESHOLD_=131072 " in text
    text = bench.markdown_report(
        {"machine": {**machine, "allocator_env": {}}, "settings": {"smoke": False}, "memory": mem}
    )
    assert "Allocator: the C library's defaults " in text


def test_options_reject_unknown_values():
    with pytest.raises(ValueError, match="isolate"):
        bench.BenchOptions(isolate="threads").validate()
    with pytest.raises(ValueError, match="plant"):
        bench.BenchOptions(plants=["nope"]).validate()


def test_default_threads_leave_the_busy_cores_to_the_other_processes_and_the_report_warns():
    default_threads, load_warning = bench.default_threads, bench.load_warning
    assert default_threads([0.1, 0.1, 0.1], cpus=2) == 2  # idle: every usable CPU
    assert default_threads([1.1, 1.0, 1.0], cpus=2) == 1  # one core busy
    assert default_threads([3.9, 3.0, 2.0], cpus=2) == 1  # oversubscribed: at least one
    assert default_threads([5.0, 5.0, 5.0], cpus=16) == 11
    assert default_threads(None, cpus=4) >= 1  # the real load average
    busy = {"load_average_start": [1.6, 1.0, 1.0], "cpu_usable": 2}
    assert "not to be trusted" in load_warning(busy, 1)
    assert load_warning({"load_average_start": [0.3, 0.2, 0.2], "cpu_usable": 2}, 1) is None

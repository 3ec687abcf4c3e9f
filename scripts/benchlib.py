"""Benchmark of the RK-NN closed loop: the paper's Table 3, throughput, memory, compile, profiles.

``scripts/bench.py`` is the argparse wrapper; everything here is a plain function.

What is measured (each section independent, all written to ``bench.md`` and ``bench.json``):

- **Table 3** (paper section 5.3): for each plant and case (nominal, noise, uncertain — the paper's
  case settings of ``conf/plant/*.yaml`` through the ``experiment/`` configs) one environment
  runs ``table_steps`` sampling steps; the loop times every operation of
  :data:`rknn_torch.control.OPERATIONS` per step (``times`` of :meth:`Simulation.step`, the same
  numbers ``Trajectory.times_ms`` holds). Reported: median and maximum per operation and for
  the total (the sum of the operations in each step — the true plant's simulation is not part
  of the controller and is reported apart), beside the paper's maxima and the ratio. The first
  ``skip_first`` steps (torch.func's first-call set-up, ~1.6 s) are left out of the statistics
  and reported as ``first_step_ms``.
- **Throughput**: environment-steps per second and µs per environment-step over the batch sizes,
  for each dtype and for two paths measured in the same run, so that their ratio is the figure
  to quote: ``structured`` (the defaults: analytic RK sensitivities, structured LM solve) and
  ``full`` (the plain torch.func path: ``controller.lm.jacobian=full`` and
  ``model.derivatives=autograd`` — J by reverse mode over Θ, every model Jacobian by autograd). A few steps after warm-up are timed
  (``torch.cuda.synchronize`` before every clock read on CUDA). A step over ``step_budget_s``
  stops the row (``"skipped: too slow"``), so does a predicted step time (linear in B from the
  last point) over the budget; a ``RuntimeError``/``MemoryError`` about memory is ``"OOM"``, a
  worker killed by a signal (the Linux OOM killer) ``"OOM (killed by signal 9)"``.
- **Memory per environment**: each point runs in a fresh subprocess (``isolate="point"``) and
  reads its peak RSS (``getrusage(RUSAGE_SELF).ru_maxrss``, KiB on Linux); the per-environment
  figure is ``(peak(B) − peak(1)) / (B − 1)`` against the B = 1 point of the same row (same
  imports, same warm-up, so the fixed cost cancels). ``isolate="row"`` runs a row's points in one
  subprocess in increasing B (the high-water mark is then the largest point's, close to the
  point's own peak); ``"none"`` runs in this process (approximate: an earlier, larger run may hold
  the mark). On CUDA, ``torch.cuda.max_memory_allocated`` per point instead.
- **torch.compile** (optional): the controller's whole step compiled into one graph (the run key
  ``compile=true``, :meth:`rknn_torch.control.ControllerBase.compile`) in a worker process; the
  compile time (the compiled warm-up steps' time less the eager ones'), the steady step time
  against eager in the same process, and a second worker with the same inductor cache
  directory: the second start.
- **Profiles** (optional): one step under ``torch.profiler`` (aten ops by self CPU time) and one
  under ``cProfile`` (Python functions by cumulative time).

Timings on a shared machine are noisy: read ratios measured in the same run, and the load
average recorded with the machine description.
"""

from __future__ import annotations

import copy
import cProfile
import gc
import io
import json
import math
import os
import platform
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from rknn_torch.app.compose import compose_config  # noqa: E402
from rknn_torch.app.runner import build_simulation  # noqa: E402
from rknn_torch.control import OPERATIONS  # noqa: E402

PLANT_NAMES = ("three_tank", "van_de_vusse")
CASES = ("nominal", "noise", "uncertain")
BATCHES = (1, 64, 1024, 16384, 65536)
DTYPES = ("float64", "float32")
JACOBIANS = ("structured", "full")

EXPERIMENTS = {
    ("three_tank", "nominal"): "tts_nominal_staircase",
    ("three_tank", "noise"): "tts_noise_staircase",
    ("three_tank", "uncertain"): "tts_uncertain",
    ("van_de_vusse", "nominal"): "vdv_nominal_staircase",
    ("van_de_vusse", "noise"): "vdv_noise_staircase",
    ("van_de_vusse", "uncertain"): "vdv_uncertain",
}
"""The experiment config behind each (plant, case): the paper's figures' scenarios."""

TABLE3_ROWS = (
    ("ekf", "EKF state estimation"),
    ("prediction", "K-step prediction"),
    ("lm", "RK-NN controller training (LM)"),
    ("control_law", "Controller law"),
    ("estimator", "RK based model parameter estimator"),
    ("misc", "Miscellaneous tasks"),
    ("total", "Total loop time"),
)
"""Table 3's rows in the paper's order: the keys of :data:`rknn_torch.control.OPERATIONS` + total."""

PAPER_TABLE3_MS: dict[str, dict[str, dict[str, float | None]]] = {
    "three_tank": {
        "nominal": {
            "ekf": 2.2313,
            "prediction": 2.8704,
            "lm": 4.8839,
            "control_law": 2.1776,
            "estimator": None,
            "misc": 0.4325,
            "total": 10.5583,
        },
        "noise": {
            "ekf": 0.84626,
            "prediction": 1.6491,
            "lm": 5.3537,
            "control_law": 1.7051,
            "estimator": None,
            "misc": 0.16515,
            "total": 8.6814,
        },
        "uncertain": {
            "ekf": 2.0881,
            "prediction": 3.9,
            "lm": 11.5364,
            "control_law": 0.99181,
            "estimator": 1.4984,
            "misc": 0.31956,
            "total": 16.2589,
        },
    },
    "van_de_vusse": {
        "nominal": {
            "ekf": 1.1238,
            "prediction": 1.5451,
            "lm": 8.5867,
            "control_law": 0.58594,
            "estimator": None,
            "misc": 0.44692,
            "total": 10.9897,
        },
        "noise": {
            "ekf": 1.4159,
            "prediction": 1.8898,
            "lm": 10.456,
            "control_law": 3.1592,
            "estimator": None,
            "misc": 0.47771,
            "total": 16.1442,
        },
        "uncertain": {
            "ekf": 1.1308,
            "prediction": 1.616,
            "lm": 4.5233,
            "control_law": 0.55235,
            "estimator": 0.99741,
            "misc": 0.26218,
            "total": 8.644,
        },
    },
}
"""The paper's Table 3: maximum time per operation per sampling step [ms] (2.2 GHz Core i7,
unoptimised code; None = "–", no estimator in that case). The total is the maximum of the
per-step total, not the sum of the column's maxima."""

RESULT_KEYS = ("machine", "settings", "table3", "throughput", "memory", "compile", "profile", "wall_s")
"""Top-level keys of ``bench.json`` (``compile``/``profile`` are None when not requested)."""

_POINT_PREFIX = "BENCH_POINT "
FIRST_STEP_ALLOWANCE_S = 30.0
"""Extra seconds the step budget allows the first step of a process (torch.func's set-up)."""


# ---- options ----------------------------------------------------------------------------------
@dataclass
class BenchOptions:
    """Every setting of a benchmark run (the CLI's flags; see ``scripts/bench.py --help``)."""

    plants: list[str] = field(default_factory=lambda: list(PLANT_NAMES))
    cases: list[str] = field(default_factory=lambda: list(CASES))
    table_steps: int = 500  # steps per Table 3 case (nominal; and the others unless set below)
    table_steps_other: int | None = None  # steps for the noise/uncertain cases (None: table_steps)
    table_budget_s: float = 0.0  # wall-clock cap per Table 3 case (0 = none); stops early
    skip_first: int = 1  # Table 3: first steps left out of the statistics (first-call overhead)
    batches: list[int] = field(default_factory=lambda: list(BATCHES))
    dtypes: list[str] = field(default_factory=lambda: list(DTYPES))
    jacobians: list[str] = field(default_factory=lambda: list(JACOBIANS))
    throughput_case: str = "nominal"
    warmup: int = 2
    timed: int = 3
    step_budget_s: float = 60.0  # a step longer than this (or predicted so) ends the row
    isolate: str = "point"  # "point" | "row" | "none" (see the module docstring)
    device: str = "cpu"
    threads: int | None = None  # torch.set_num_threads (None: torch's default)
    seed: int = 0
    overrides: list[str] = field(default_factory=list)  # run.py keys, e.g. controller.retarget.patience=0
    compile: bool = False
    compile_batches: list[int] = field(default_factory=lambda: [1])
    compile_plant: str = "three_tank"
    profile: bool = False
    profile_batches: list[int] = field(default_factory=lambda: [1, 16384])
    profile_plant: str = "three_tank"
    profile_top: int = 15
    sections: list[str] = field(default_factory=lambda: ["table3", "throughput"])
    out: str = "outputs/bench"
    smoke: bool = False

    def validate(self) -> None:
        for p in (*self.plants, self.compile_plant, self.profile_plant):
            if p not in PLANT_NAMES:
                raise ValueError(f"plant: expected one of {list(PLANT_NAMES)}, got {p!r}")
        for c in (*self.cases, self.throughput_case):
            if c not in CASES:
                raise ValueError(f"case: expected one of {list(CASES)}, got {c!r}")
        for d in self.dtypes:
            if d not in DTYPES:
                raise ValueError(f"dtype: expected one of {list(DTYPES)}, got {d!r}")
        for j in self.jacobians:
            if j not in JACOBIANS:
                raise ValueError(f"jacobian: expected one of {list(JACOBIANS)}, got {j!r}")
        if self.isolate not in ("point", "row", "none"):
            raise ValueError(f"isolate: expected 'point', 'row' or 'none', got {self.isolate!r}")
        if any(b < 1 for b in (*self.batches, *self.compile_batches, *self.profile_batches)):
            raise ValueError("batch sizes must be ≥ 1")
        if self.table_steps < 1 or self.timed < 1 or self.warmup < 0:
            raise ValueError("table_steps and timed must be ≥ 1, warmup ≥ 0")
        for s in self.sections:
            if s not in ("table3", "throughput"):
                raise ValueError(f"sections: expected 'table3' and/or 'throughput', got {s!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device {self.device!r}: CUDA is not available in this torch build/machine")


def smoke_options(out: str = "outputs/bench_smoke") -> BenchOptions:
    """The CI mode: every section's code path at toy sizes, in this process (a few seconds)."""
    return BenchOptions(
        table_steps=5,
        skip_first=1,
        batches=[1, 8],
        dtypes=["float64"],
        warmup=0,
        timed=1,
        isolate="none",
        out=out,
        smoke=True,
    )


# ---- machine and configs ----------------------------------------------------------------------
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _mem_total_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def load_average() -> list[float] | None:
    """1, 5 and 15-minute load averages (None where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_threads(load: list[float] | None = None, cpus: int | None = None) -> int:
    """Intra-op threads that do not oversubscribe a shared machine: the usable CPUs less the ones
    the other processes keep busy (the 1-minute load average, rounded up), at least 1."""
    cpus = usable_cpus() if cpus is None else cpus
    load = load_average() if load is None else load
    busy = math.ceil(load[0] - 0.25) if load else 0  # a load of 0.2 is an idle machine's noise
    return max(1, min(cpus, cpus - max(0, busy)))


def load_warning(machine: dict, threads: int) -> str | None:
    """A warning when other processes held more CPUs at the start than the benchmark left free."""
    load = machine.get("load_average_start")
    cpus = machine.get("cpu_usable") or 1
    if load and load[0] + threads > cpus + 0.5:
        return (
            f"WARNING: load average {load[0]:.2f} at the start with {threads} thread(s) on {cpus} usable "
            "CPUs: other processes shared the cores, so the absolute times are not to be trusted "
            "(compare ratios measured in this run, or rerun on an idle machine)"
        )
    return None


ALLOCATOR_VARS = ("GLIBC_TUNABLES", "LD_PRELOAD")
"""Environment variables that change the C allocator, reported with the memory (besides ``MALLOC_*``)."""


def allocator_env() -> dict[str, str]:
    """The environment's allocator settings (``MALLOC_*``, ``GLIBC_TUNABLES``, ``LD_PRELOAD``): the
    resident memory of a run depends on them as much as on its tensors (docs/performance.md, Memory)."""
    return {k: v for k, v in sorted(os.environ.items()) if k.startswith("MALLOC_") or k in ALLOCATOR_VARS}


def machine_info(device: str = "cpu") -> dict:
    """Platform, CPU, memory, torch build and threads, load average now."""
    usable = usable_cpus()
    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_usable": usable,
        "mem_total_gib": _mem_total_gib(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cuda_available": torch.cuda.is_available(),
        "device": device,
        "load_average_start": load_average(),
        "allocator_env": allocator_env(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
    }
    if device.startswith("cuda") and torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(torch.device(device))
    return info


def case_config(plant: str, case: str, seed: int = 0, overrides: Sequence[str] = ()) -> dict:
    """The paper's scenario for (plant, case) through its experiment config, without loggers, with
    the Hydra ``overrides`` (``scripts/run.py`` keys) applied."""
    return compose_config(
        [f"experiment={EXPERIMENTS[(plant, case)]}", "logger=none", f"seed={seed}", *overrides]
    )


def point_config(
    base: dict, batch: int, dtype: str = "float64", jacobian: str = "structured", device: str = "cpu"
) -> dict:
    """A copy of the plain config ``base`` with batch, dtype, device and path set.

    ``jacobian="structured"`` keeps the defaults (analytic derivatives, structured LM);
    ``"full"`` is the plain torch.func path (full J over Θ, autograd model derivatives).
    """
    cfg = copy.deepcopy(base)
    cfg["batch"] = int(batch)
    cfg["dtype"] = dtype
    cfg["device"] = device
    cfg["controller"]["lm"]["jacobian"] = jacobian
    if jacobian == "full":
        cfg["model"]["derivatives"] = "autograd"
    return cfg


def sync(device: str | torch.device) -> None:
    """Wait for queued kernels (CUDA) so that a timer read afterwards covers them."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(torch.device(device))


def maxrss_kib() -> int:
    """Peak resident set size of this process so far, KiB (Linux's unit for ``ru_maxrss``)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss // 1024) if sys.platform == "darwin" else int(rss)


def stats_ms(values: Sequence[float]) -> dict[str, float]:
    """Median, 99th percentile and maximum of a list of times (ms); NaN when empty."""
    if len(values) == 0:
        return {"median": math.nan, "p99": math.nan, "max": math.nan}
    t = torch.tensor(list(values), dtype=torch.float64)
    return {
        "median": float(t.median()),
        "p99": float(torch.quantile(t, 0.99)),
        "max": float(t.max()),
    }


# ---- Table 3 --------------------------------------------------------------------------------
def table3_case(
    plant: str,
    case: str,
    steps: int,
    dtype: str = "float64",
    device: str = "cpu",
    skip_first: int = 1,
    budget_s: float = 0.0,
    seed: int = 0,
    overrides: Sequence[str] = (),
) -> dict:
    """Time per Table 3 operation over ``steps`` sampling steps of one environment.

    Returns ``{"plant", "case", "steps", "skip_first", "ops": {op: {median, p99, max}}, "total",
    "plant_sim", "step_wall", "first_step_ms", "paper", "ratio_max"}`` (ms). ``total`` is, per
    step, the sum of :data:`~rknn_torch.control.OPERATIONS`; ``step_wall`` the whole
    :meth:`Simulation.step` with device synchronisation. ``budget_s`` > 0 stops the run early.
    """
    cfg = point_config(case_config(plant, case, seed, overrides), 1, dtype, "structured", device)
    loop, _, _ = build_simulation(cfg)
    r_grid = loop.reference_grid(steps)
    per_op: dict[str, list[float]] = {k: [] for k in (*OPERATIONS, "plant")}
    wall: list[float] = []
    started = time.perf_counter()
    for _ in range(steps):
        tm: dict[str, float] = {}
        sync(device)
        t0 = time.perf_counter()
        loop.step(r_grid, tm)
        sync(device)
        wall.append((time.perf_counter() - t0) * 1e3)
        for k in per_op:
            per_op[k].append(float(tm.get(k, 0.0)))
        if budget_s > 0 and time.perf_counter() - started > budget_s:
            break
    done = len(wall)
    k0 = min(skip_first, max(done - 1, 0))
    totals = [sum(per_op[k][i] for k in OPERATIONS) for i in range(done)]
    ops = {k: stats_ms(per_op[k][k0:]) for k in OPERATIONS}
    total = stats_ms(totals[k0:])
    paper = PAPER_TABLE3_MS[plant][case]
    ratio: dict[str, float | None] = {}
    for key, _ in TABLE3_ROWS:
        ours = total["max"] if key == "total" else ops[key]["max"]
        ratio[key] = ours / paper[key] if paper.get(key) else None
    return {
        "plant": plant,
        "case": case,
        "experiment": EXPERIMENTS[(plant, case)],
        "steps": done,
        "steps_requested": steps,
        "skip_first": k0,
        "ops": ops,
        "total": total,
        "plant_sim": stats_ms(per_op["plant"][k0:]),
        "step_wall": stats_ms(wall[k0:]),
        "first_step_ms": wall[0] if wall else math.nan,
        "paper": paper,
        "ratio_max": ratio,
        "nonfinite_steps": int(loop.counters()["nonfinite_steps"].sum()),
        "wall_s": time.perf_counter() - started,
    }


def table3(opts: BenchOptions, log: Callable[[str], None] = print) -> dict:
    """:func:`table3_case` for every plant and case of ``opts``: ``{plant: {case: result}}``."""
    out: dict[str, dict[str, dict]] = {}
    for plant in opts.plants:
        out[plant] = {}
        for case in opts.cases:
            steps = opts.table_steps if case == "nominal" else (opts.table_steps_other or opts.table_steps)
            res = table3_case(
                plant,
                case,
                steps,
                "float64",
                opts.device,
                opts.skip_first,
                opts.table_budget_s,
                opts.seed,
                opts.overrides,
            )
            out[plant][case] = res
            log(
                f"table3 {plant:12s} {case:9s} {res['steps']:4d} steps: total median "
                f"{res['total']['median']:.2f} ms, max {res['total']['max']:.2f} ms "
                f"(paper {res['paper']['total']:.2f} ms); load {load_average()}"
            )
    return out


# ---- throughput and memory: one point --------------------------------------------------------
def measure_point(spec: dict) -> dict:
    """Build the loop of ``spec["cfg"]``, run ``warmup`` + ``timed`` steps, time them, read memory.

    ``spec``: ``cfg`` (plain config), ``warmup``, ``timed``, ``step_budget_s``, ``threads``,
    ``compile`` (bool) and labels (``plant``, ``case``). Never raises for a run-time failure: the
    result's ``status`` is ``"ok"``, ``"OOM"``, ``"skipped: too slow (…)"`` or ``"error: …"``.
    """
    cfg = spec["cfg"]
    device = cfg["device"]
    B = int(cfg["batch"])
    res: dict[str, Any] = {
        "plant": spec.get("plant", cfg["plant"]["name"]),
        "case": spec.get("case", cfg["case"]["name"]),
        "batch": B,
        "dtype": cfg["dtype"],
        "jacobian": cfg["controller"]["lm"]["jacobian"],
        "device": device,
        "compile": bool(spec.get("compile", False)),
        "threads": torch.get_num_threads(),
        "status": "ok",
    }
    warmup, timed = int(spec["warmup"]), int(spec["timed"])
    budget = float(spec.get("step_budget_s", 0.0) or 0.0)
    is_cuda = torch.device(device).type == "cuda"
    res["rss_start_kib"] = maxrss_kib()
    if is_cuda:
        torch.cuda.reset_peak_memory_stats(torch.device(device))
    if res["compile"]:
        cfg = {**cfg, "compile": True}
    warm_s: list[float] = []
    step_s: list[float] = []
    ops: dict[str, list[float]] = {k: [] for k in (*OPERATIONS, "plant")}
    loop = None
    try:
        t0 = time.perf_counter()
        loop, _, _ = build_simulation(cfg)
        sync(device)
        res["build_s"] = time.perf_counter() - t0
        res["rss_after_build_kib"] = maxrss_kib()
        r_grid = loop.reference_grid(warmup + timed)
        for i in range(warmup + timed):
            tm: dict[str, float] = {}
            sync(device)
            t0 = time.perf_counter()
            loop.step(r_grid, tm)
            sync(device)
            dt = time.perf_counter() - t0
            if i < warmup:
                warm_s.append(dt)
            else:
                step_s.append(dt)
                for k in ops:
                    ops[k].append(float(tm.get(k, 0.0)))
            # the very first step carries one-off set-up (torch.func, ~2 s): it gets an allowance
            if budget > 0 and dt > budget + (FIRST_STEP_ALLOWANCE_S if i == 0 else 0.0):
                kind = "warm-up" if i < warmup else "timed"
                res["status"] = f"skipped: too slow ({kind} step {dt:.1f} s > budget {budget:.0f} s)"
                break
    except (RuntimeError, MemoryError) as err:
        msg = str(err)
        if isinstance(err, MemoryError) or any(
            s in msg.lower() for s in ("out of memory", "can't allocate", "cannot allocate", "alloc")
        ):
            res["status"] = "OOM"
        else:
            res["status"] = f"error: {type(err).__name__}: {msg.splitlines()[0][:200] if msg else ''}"
        res["error"] = msg[:2000]
    finally:
        del loop
        gc.collect()
    res["warmup_s"] = warm_s
    res["step_s"] = step_s
    res["first_step_s"] = warm_s[0] if warm_s else (step_s[0] if step_s else math.nan)
    res["peak_rss_kib"] = maxrss_kib()
    if is_cuda:
        res["cuda_peak_kib"] = torch.cuda.max_memory_allocated(torch.device(device)) / 1024
    if step_s:
        med = float(torch.tensor(step_s, dtype=torch.float64).median())
        res["median_step_s"] = med
        res["env_steps_per_s"] = B / med
        res["us_per_env_step"] = med * 1e6 / B
        res["ops_median_ms"] = {k: stats_ms(v)["median"] for k, v in ops.items()}
    elif res["status"] == "ok":
        res["status"] = "error: no timed step"
    return res


def skip_reason(prev: dict | None, batch: int, budget_s: float) -> str | None:
    """Why the point at ``batch`` is not run after ``prev`` (the row's previous point), or None.

    The row stops after a point that was not ``"ok"``; and when the step time predicted for
    ``batch`` (linear in B from ``prev``: an overestimate, per-environment cost falls with B)
    exceeds ``budget_s`` (0 = no budget).
    """
    if prev is None:
        return None
    status = prev.get("status", "ok")
    if status == "OOM" or status.startswith("OOM"):
        return f"skipped: after OOM at B={prev['batch']}"
    if status.startswith("skipped"):
        return f"skipped: too slow (row stopped at B={prev['batch']})"
    if status != "ok":
        return f"skipped: after an error at B={prev['batch']}"
    if budget_s > 0 and prev.get("median_step_s"):
        predicted = prev["median_step_s"] * batch / prev["batch"]
        if predicted > budget_s:
            return f"skipped: too slow (predicted {predicted:.3g} s/step > budget {budget_s:.3g} s)"
    return None


def _skipped(spec: dict, reason: str) -> dict:
    cfg = spec["cfg"]
    return {
        "plant": spec.get("plant", cfg["plant"]["name"]),
        "case": spec.get("case", cfg["case"]["name"]),
        "batch": int(cfg["batch"]),
        "dtype": cfg["dtype"],
        "jacobian": cfg["controller"]["lm"]["jacobian"],
        "device": cfg["device"],
        "compile": bool(spec.get("compile", False)),
        "status": reason,
    }


def run_row(specs: Sequence[dict], measure: Callable[[dict], dict], budget_s: float, emit=None) -> list[dict]:
    """Points of one row (same plant/dtype/Jacobian) in order of B, with :func:`skip_reason`."""
    out, prev = [], None
    for spec in specs:
        reason = skip_reason(prev, int(spec["cfg"]["batch"]), budget_s)
        res = _skipped(spec, reason) if reason else measure(spec)
        if not reason:
            prev = res
        out.append(res)
        if emit is not None:
            emit(res)
    return out


# ---- subprocess workers ---------------------------------------------------------------------
def _worker_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = dict(os.environ)
    root = str(ROOT)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra or {})
    return env


def run_worker(
    job: dict, timeout_s: float, env: dict[str, str] | None = None
) -> tuple[list[dict], str | None, str]:
    """Run ``python scripts/benchlib.py worker`` on ``job`` (a JSON spec on stdin).

    Returns the points it reported (one ``BENCH_POINT`` line each, as they finish), the reason
    it ended early (None = normal exit; ``"OOM (killed by signal 9)"``, ``"timeout"``, …) and the
    tail of its other output.
    """
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "worker"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_worker_env(env),
    )
    try:
        out, _ = proc.communicate(json.dumps(job), timeout=timeout_s)
        ended = None
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        ended = f"skipped: too slow (worker timeout {timeout_s:.0f} s)"
    points, other = [], []
    for line in (out or "").splitlines():
        if line.startswith(_POINT_PREFIX):
            points.append(json.loads(line[len(_POINT_PREFIX) :]))
        else:
            other.append(line)
    if ended is None and proc.returncode != 0:
        rc = proc.returncode
        ended = f"OOM (killed by signal {-rc})" if rc == -9 else f"error: worker exit code {rc}"
    return points, ended, "\n".join(other[-30:])


def _worker_main() -> None:
    """Entry of ``python scripts/benchlib.py worker``: a job spec on stdin, points on stdout."""
    job = json.loads(sys.stdin.read())
    if job.get("threads"):
        torch.set_num_threads(int(job["threads"]))

    def emit(res: dict) -> None:
        print(_POINT_PREFIX + json.dumps(res), flush=True)

    if job["kind"] == "row":
        run_row(job["specs"], measure_point, float(job["step_budget_s"]), emit=emit)
    elif job["kind"] == "compile":
        emit(compile_pair(job["spec"]))
    else:
        raise ValueError(f"unknown worker job kind {job['kind']!r}")


def _point_timeout(spec: dict) -> float:
    budget = float(spec.get("step_budget_s") or 0.0) or 600.0
    return 120.0 + budget * (int(spec["warmup"]) + int(spec["timed"]) + 1)


# ---- throughput sweep -----------------------------------------------------------------------
def throughput(opts: BenchOptions, log: Callable[[str], None] = print) -> list[dict]:
    """Every (plant, dtype, Jacobian, B) point of ``opts``, structured and full interleaved per B.

    Returns the points, each as :func:`measure_point` returns it (plus skipped ones).
    """
    results: list[dict] = []

    def spec_of(base: dict, plant: str, dtype: str, jac: str, B: int) -> dict:
        return {
            "cfg": point_config(base, B, dtype, jac, opts.device),
            "plant": plant,
            "case": opts.throughput_case,
            "warmup": opts.warmup,
            "timed": opts.timed,
            "step_budget_s": opts.step_budget_s,
        }

    def note(res: dict) -> None:
        if res["status"] == "ok":
            log(
                f"throughput {res['plant']:12s} {res['dtype']} {res['jacobian']:10s} B={res['batch']:6d}: "
                f"{res['us_per_env_step']:10.1f} µs/env-step, {res['env_steps_per_s']:10.1f} env-steps/s, "
                f"peak RSS {res['peak_rss_kib'] / 1024:.0f} MiB; load {load_average()}"
            )
        else:
            log(
                f"throughput {res['plant']:12s} {res['dtype']} {res['jacobian']:10s} B={res['batch']:6d}: {res['status']}"
            )

    batches = sorted(set(opts.batches))
    for plant in opts.plants:
        base = case_config(plant, opts.throughput_case, opts.seed, opts.overrides)
        for dtype in opts.dtypes:
            if opts.isolate == "row":
                for jac in opts.jacobians:
                    specs = [spec_of(base, plant, dtype, jac, B) for B in batches]
                    job = {
                        "kind": "row",
                        "specs": specs,
                        "step_budget_s": opts.step_budget_s,
                        "threads": opts.threads,
                    }
                    points, ended, tail = run_worker(job, sum(_point_timeout(s) for s in specs))
                    for p in points:
                        note(p)
                    n_done = len(points)
                    died = ended or "error: worker ended without a result"
                    for i, s in enumerate(specs[n_done:]):
                        first_b = specs[n_done]["cfg"]["batch"]
                        res = _skipped(s, died if i == 0 else f"skipped: after '{died}' at B={first_b}")
                        res["worker_output"] = tail
                        note(res)
                        points.append(res)
                    results.extend(points)
                continue
            prev: dict[str, dict | None] = {jac: None for jac in opts.jacobians}
            for B in batches:
                for jac in opts.jacobians:
                    spec = spec_of(base, plant, dtype, jac, B)
                    reason = skip_reason(prev[jac], B, opts.step_budget_s)
                    if reason:
                        res = _skipped(spec, reason)
                    elif opts.isolate == "point":
                        job = {
                            "kind": "row",
                            "specs": [spec],
                            "step_budget_s": opts.step_budget_s,
                            "threads": opts.threads,
                        }
                        points, ended, tail = run_worker(job, _point_timeout(spec))
                        if points:
                            res = points[0]
                        else:
                            res = _skipped(spec, ended or "error: worker ended without a result")
                            res["worker_output"] = tail
                        prev[jac] = res
                    else:
                        res = measure_point(spec)
                        prev[jac] = res
                    note(res)
                    results.append(res)
    return results


def memory_table(points: Sequence[dict]) -> dict:
    """Per-environment memory of the throughput points: ``{"method", "rows": [...]}``.

    Per row (plant, dtype, Jacobian, device): the B = 1 point's peak is the reference and each
    larger point gets ``(peak(B) − peak(1)) / (B − 1)`` KiB per environment (RSS, or
    ``torch.cuda.max_memory_allocated`` on CUDA).
    """
    rows: dict[tuple, dict] = {}
    for p in points:
        key = (p["plant"], p["dtype"], p["jacobian"], p["device"])
        row = rows.setdefault(
            key,
            {"plant": key[0], "dtype": key[1], "jacobian": key[2], "device": key[3], "points": []},
        )
        cuda = torch.device(p["device"]).type == "cuda"
        peak = p.get("cuda_peak_kib") if cuda else p.get("peak_rss_kib")
        row["points"].append({"batch": p["batch"], "status": p["status"], "peak_kib": peak})
    for row in rows.values():
        ref = next((q for q in row["points"] if q["batch"] == 1 and q["peak_kib"] is not None), None)
        row["reference_kib"] = ref["peak_kib"] if ref else None
        for q in row["points"]:
            if ref is None or q["batch"] == 1 or q["peak_kib"] is None:
                q["kib_per_env"] = None
            else:
                q["kib_per_env"] = (q["peak_kib"] - ref["peak_kib"]) / (q["batch"] - 1)
    return {"rows": list(rows.values())}


# ---- torch.compile ----------------------------------------------------------------------------
def compile_pair(spec: dict) -> dict:
    """Eager, then compiled, the same point in this process: ``{"eager", "compiled"}`` results."""
    eager = measure_point({**spec, "compile": False})
    torch._dynamo.reset()
    compiled = measure_point({**spec, "compile": True})
    return {"eager": eager, "compiled": compiled}


def compile_bench(opts: BenchOptions, log: Callable[[str], None] = print) -> list[dict]:
    """For each compile batch size: two worker processes sharing a fresh inductor cache directory.

    The first compiles cold; the second starts with the cache the first left. Each reports eager
    and compiled step times measured in the same process. ``compile_s`` = the compiled warm-up
    steps' time − the eager warm-up steps' time (both include the first-call set-up).
    """
    out = []
    base = case_config(opts.compile_plant, opts.throughput_case, opts.seed, opts.overrides)
    for B in opts.compile_batches:
        cache = tempfile.mkdtemp(prefix="rknn_bench_inductor_")
        spec = {
            "cfg": point_config(base, B, opts.dtypes[0], opts.jacobians[0], opts.device),
            "plant": opts.compile_plant,
            "case": opts.throughput_case,
            # step 0 runs eagerly, step 1 compiles: 3 warm-up steps before timing, ≥ 5 timed
            "warmup": max(opts.warmup, 3),
            "timed": max(opts.timed, 5),
            "step_budget_s": 0.0,
        }
        entry: dict[str, Any] = {"plant": opts.compile_plant, "batch": B, "cache_dir": cache, "runs": []}
        for attempt in ("cold cache", "warm cache"):
            job = {"kind": "compile", "spec": spec, "threads": opts.threads}
            env = {"TORCHINDUCTOR_CACHE_DIR": cache, "TORCHINDUCTOR_FX_GRAPH_CACHE": "1"}
            t0 = time.perf_counter()
            points, ended, tail = run_worker(job, 3600.0, env)
            run: dict[str, Any] = {"attempt": attempt, "process_wall_s": time.perf_counter() - t0}
            if points:
                pair = points[0]
                e, c = pair["eager"], pair["compiled"]
                run.update(eager=e, compiled=c)
                if e.get("median_step_s") and c.get("median_step_s"):
                    # compilation spreads over the warm-up steps (new code paths at step 1)
                    run["compile_s"] = sum(c["warmup_s"]) - sum(e["warmup_s"])
                    run["speedup"] = e["median_step_s"] / c["median_step_s"]
                log(
                    f"compile {opts.compile_plant} B={B} {attempt}: compile "
                    f"{run.get('compile_s', math.nan):.1f} s, speed-up {run.get('speedup', math.nan):.2f}× "
                    f"({c['status']})"
                )
            else:
                run["status"] = ended or "error"
                run["worker_output"] = tail
                log(f"compile {opts.compile_plant} B={B} {attempt}: {run['status']}")
            entry["runs"].append(run)
        out.append(entry)
    return out


# ---- profiles ---------------------------------------------------------------------------------
def profile_step(
    plant: str,
    batch: int,
    case: str = "nominal",
    dtype: str = "float64",
    jacobian: str = "structured",
    device: str = "cpu",
    warmup: int = 2,
    top: int = 15,
    overrides: Sequence[str] = (),
) -> dict:
    """Profile one step (after ``warmup``) with torch.profiler, and another with cProfile.

    Returns ``{"plant", "batch", …, "step_ms" (unprofiled), "ops_ms", "torch_ops": [{name,
    self_cpu_ms, cpu_total_ms, calls}], "python": [{function, cum_s, self_s, calls}],
    "torch_table", "python_table"}`` (the tables as text).
    """
    from torch.profiler import ProfilerActivity, profile

    cfg = point_config(case_config(plant, case, overrides=overrides), batch, dtype, jacobian, device)
    loop, _, _ = build_simulation(cfg)
    r_grid = loop.reference_grid(warmup + 3)
    tm: dict[str, float] = {}
    for _ in range(warmup):
        loop.step(r_grid, tm)
    sync(device)
    t0 = time.perf_counter()
    loop.step(r_grid, tm)
    sync(device)
    step_ms = (time.perf_counter() - t0) * 1e3
    ops_ms = dict(tm)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.device(device).type == "cuda" else [])
    with profile(activities=acts) as prof:
        loop.step(r_grid, {})
        sync(device)
    avgs = prof.key_averages()
    torch_ops = sorted(
        (
            {
                "name": a.key,
                "self_cpu_ms": a.self_cpu_time_total / 1e3,
                "cpu_total_ms": a.cpu_time_total / 1e3,
                "calls": a.count,
            }
            for a in avgs
        ),
        key=lambda d: -d["self_cpu_ms"],
    )[:top]
    torch_table = avgs.table(sort_by="self_cpu_time_total", row_limit=top)
    pr = cProfile.Profile()
    pr.enable()
    loop.step(r_grid, {})
    sync(device)
    pr.disable()
    st = pstats.Stats(pr)
    rows = []
    for (fname, line, func), (_cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        short = fname.split("site-packages/")[-1].split("/work/main/")[-1]
        rows.append({"function": f"{short}:{line}({func})", "cum_s": ct, "self_s": tt, "calls": nc})
    by_cum = sorted(rows, key=lambda d: -d["cum_s"])
    by_self = sorted(rows, key=lambda d: -d["self_s"])
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("cumulative").print_stats(top * 3)
    return {
        "plant": plant,
        "batch": batch,
        "case": case,
        "dtype": dtype,
        "jacobian": jacobian,
        "device": device,
        "step_ms": step_ms,
        "ops_ms": ops_ms,
        "torch_ops": torch_ops,
        "python_cumulative": by_cum[: top * 2],
        "python_self": by_self[:top],
        "torch_table": torch_table,
        "python_table": buf.getvalue(),
    }


# ---- report -----------------------------------------------------------------------------------
def _f(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        if abs(v) >= 1e4:
            return f"{v:,.0f}"
        return f"{v:.{nd}f}"
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_f(c) if not isinstance(c, str) else c for c in r) + " |" for r in rows]
    return lines


def markdown_report(results: dict) -> str:
    """The Markdown of a benchmark's results (what ``bench.md`` holds)."""
    m, s = results["machine"], results["settings"]
    lines = ["# rknn-torch benchmark", ""]
    lines += [
        f"- machine: {m['platform']}, CPU {m['cpu']}, {m['cpu_count']} logical CPUs "
        f"({m['cpu_usable']} usable), {m['mem_total_gib']} GiB; python {m['python']}",
        f"- torch {m['torch']}, {m['torch_threads']} intra-op / {m['torch_interop_threads']} inter-op "
        f"threads, device {m['device']}" + (f" ({m['cuda_device']})" if m.get("cuda_device") else ""),
        f"- load average at start {m['load_average_start']}, at end {m.get('load_average_end')} "
        "(1/5/15 min; a value above the CPU count means other processes share the cores: "
        "read ratios from the same run, not absolute times)",
        f"- date {m['date']}; wall {results.get('wall_s', math.nan):.0f} s; smoke mode: {s['smoke']}",
        *([f"- overrides of every run: `{' '.join(s['overrides'])}`"] if s.get("overrides") else []),
        "",
    ]
    warn = load_warning(m, int(s.get("threads") or m["torch_threads"]))
    if warn:
        lines += [f"**{warn}**", ""]
    t3 = results.get("table3") or {}
    if t3:
        lines += [
            "## Table 3: time per operation per sampling step [ms], one environment, float64",
            "",
            "Median and maximum over the run (the first step, torch.func's first-call set-up, "
            "left out: see *first step*); *paper* is the paper's maximum (2.2 GHz Core i7), "
            "*÷* our maximum over the paper's. Total = the sum of the operations in each step "
            "(the simulated plant is not part of the controller: row *plant (not in total)*). "
            "*Controller law* includes G = ∂u/∂Θ, computed in the same pass as u⁻ and used by the "
            "LM's first iteration.",
            "",
        ]
        if m["device"].startswith("cuda"):
            lines += [
                "On CUDA the loop's per-operation timers read the clock without synchronising, so the "
                "operations' times are launch times; *whole step() wall* is synchronised.",
                "",
            ]
        for plant, cases in t3.items():
            header = ["operation"]
            for case in cases:
                header += [f"{case} median", f"{case} max", f"{case} paper", f"{case} ÷"]
            rows = []
            for key, label in TABLE3_ROWS:
                row: list[Any] = [label]
                for r in cases.values():
                    st = r["total"] if key == "total" else r["ops"][key]
                    row += [st["median"], st["max"], r["paper"].get(key), r["ratio_max"].get(key)]
                rows.append(row)
            row = ["plant (not in total)"]
            for r in cases.values():
                row += [r["plant_sim"]["median"], r["plant_sim"]["max"], None, None]
            rows.append(row)
            row = ["whole step() wall"]
            for r in cases.values():
                row += [r["step_wall"]["median"], r["step_wall"]["max"], None, None]
            rows.append(row)
            lines += [f"### {plant}", ""]
            lines += _table(header, rows)
            lines += [
                "",
                "steps: "
                + ", ".join(
                    f"{c} {r['steps']} (first step {r['first_step_ms']:.0f} ms)" for c, r in cases.items()
                ),
                "",
            ]
    tp = results.get("throughput") or []
    if tp:
        batches = sorted({p["batch"] for p in tp})
        lines += [
            f"## Throughput ({s['throughput_case']} case; {s['warmup']} warm-up + {s['timed']} timed "
            "steps, median)",
            "",
            "µs per environment-step (environment-steps per second).",
            "",
        ]
        keyed = {(p["plant"], p["dtype"], p["jacobian"], p["batch"]): p for p in tp}
        rows = []
        for plant in dict.fromkeys(p["plant"] for p in tp):
            for dtype in dict.fromkeys(p["dtype"] for p in tp):
                for jac in dict.fromkeys(p["jacobian"] for p in tp):
                    row: list[Any] = [plant, dtype, jac]
                    for B in batches:
                        p = keyed.get((plant, dtype, jac, B))
                        if p is None:
                            row.append("")
                        elif p["status"] == "ok":
                            row.append(f"{p['us_per_env_step']:.1f} ({p['env_steps_per_s']:,.0f})")
                        else:
                            row.append(p["status"])
                    rows.append(row)
        lines += _table(["plant", "dtype", "path", *[f"B={B}" for B in batches]], rows)
        lines += [
            "",
            "`structured`: the defaults (analytic RK sensitivities, structured LM solve); `full`: the",
            "plain torch.func path (full J over Θ, `model.derivatives=autograd`).",
            "",
            "### Full ÷ structured (step time, same run)",
            "",
        ]
        rows = []
        for plant in dict.fromkeys(p["plant"] for p in tp):
            for dtype in dict.fromkeys(p["dtype"] for p in tp):
                row = [plant, dtype]
                for B in batches:
                    a, b = keyed.get((plant, dtype, "full", B)), keyed.get((plant, dtype, "structured", B))
                    if a and b and a.get("median_step_s") and b.get("median_step_s"):
                        row.append(f"{a['median_step_s'] / b['median_step_s']:.2f}×")
                    else:
                        row.append("–")
                rows.append(row)
        lines += _table(["plant", "dtype", *[f"B={B}" for B in batches]], rows)
        lines += ["", "### Median ms per operation per step (float64 rows)", ""]
        rows = []
        for p in tp:
            if p["status"] != "ok" or p["dtype"] != "float64":
                continue
            o = p["ops_median_ms"]
            rows.append([p["plant"], p["jacobian"], str(p["batch"]), *[o[k] for k in (*OPERATIONS, "plant")]])
        lines += _table(["plant", "path", "B", *OPERATIONS, "plant sim"], rows)
        lines += [""]
    mem = results.get("memory") or {}
    if mem.get("rows"):
        batches = sorted({q["batch"] for r in mem["rows"] for q in r["points"]})
        lines += [
            "## Peak memory per environment [KiB]",
            "",
            f"Method: {mem.get('method', '')}. Cells: KiB per environment "
            "((peak(B) − peak(1)) / (B − 1)) and the peak in MiB; the B = 1 column is the reference peak.",
            "",
            "Allocator: "
            + (
                ", ".join(f"{k}={v}" for k, v in alloc.items())
                if (alloc := (results.get("machine") or {}).get("allocator_env"))
                else "the C library's defaults"
            )
            + " (a resident peak counts the freed memory the allocator keeps, not only live tensors).",
            "",
        ]
        rows = []
        for r in mem["rows"]:
            row: list[Any] = [r["plant"], r["dtype"], r["jacobian"]]
            for B in batches:
                q = next((q for q in r["points"] if q["batch"] == B), None)
                if q is None:
                    row.append("")
                elif q["peak_kib"] is None:
                    row.append(q["status"])
                elif q["kib_per_env"] is None:
                    row.append(f"ref. {q['peak_kib'] / 1024:.0f} MiB")
                else:
                    row.append(f"{q['kib_per_env']:.1f} ({q['peak_kib'] / 1024:.0f} MiB)")
            rows.append(row)
        lines += _table(["plant", "dtype", "path", *[f"B={B}" for B in batches]], rows)
        lines += [""]
    comp = results.get("compile")
    if comp:
        lines += ["## torch.compile of the whole step", ""]
        rows = []
        for e in comp:
            for run in e["runs"]:
                ea, co = run.get("eager", {}), run.get("compiled", {})
                rows.append(
                    [
                        e["plant"],
                        str(e["batch"]),
                        run["attempt"],
                        ea.get("median_step_s", math.nan) * 1e3,
                        run.get("compile_s"),
                        co.get("median_step_s", math.nan) * 1e3,
                        run.get("speedup"),
                        ", ".join(
                            f"{label} {sum(ea['ops_median_ms'][k] for k in keys):.2f}→"
                            f"{sum(co['ops_median_ms'][k] for k in keys):.2f}"
                            for label, keys in (("controller", OPERATIONS), ("plant", ("plant",)))
                        )
                        if ea.get("ops_median_ms") and co.get("ops_median_ms")
                        else "",
                        run.get("process_wall_s"),
                        co.get("status", run.get("status", "")),
                    ]
                )
        lines += _table(
            [
                "plant",
                "B",
                "inductor cache",
                "eager step ms",
                "compile s (warm-up − eager warm-up)",
                "compiled step ms",
                "speed-up",
                "median ms eager→compiled",
                "process wall s",
                "status",
            ],
            rows,
        )
        lines += [""]
    prof = results.get("profile")
    if prof:
        lines += ["## Profiles of one step", ""]
        for p in prof:
            lines += [
                f"### {p['plant']} B={p['batch']} ({p['dtype']}, {p['jacobian']}): "
                f"step {p['step_ms']:.1f} ms unprofiled",
                "",
                "per operation [ms]: " + ", ".join(f"{k} {v:.1f}" for k, v in p["ops_ms"].items()),
                "",
            ]
            lines += _table(
                ["aten op (self CPU)", "self ms", "total ms", "calls"],
                [
                    [o["name"], o["self_cpu_ms"], o["cpu_total_ms"], str(o["calls"])]
                    for o in p["torch_ops"][:10]
                ],
            )
            lines += [""]
            keep = [
                r
                for r in p["python_cumulative"]
                if "rknn_torch" in r["function"] or "_functorch" in r["function"]
            ][:12]
            lines += _table(
                ["Python function (cumulative)", "cum s", "self s", "calls"],
                [[r["function"], r["cum_s"], r["self_s"], str(r["calls"])] for r in keep],
            )
            lines += [""]
    return "\n".join(lines) + "\n"


def write_outputs(results: dict, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``bench.md`` and ``bench.json`` (and profile texts) into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for p in results.get("profile") or []:
        (out / f"profile_{p['plant']}_B{p['batch']}.txt").write_text(
            p["torch_table"] + "\n\n" + p["python_table"]
        )
    md = out / "bench.md"
    js = out / "bench.json"
    md.write_text(markdown_report(results))
    js.write_text(json.dumps(results, indent=2, allow_nan=True, default=str))
    return md, js


# ---- the whole benchmark -------------------------------------------------------------------
def run_benchmark(
    opts: BenchOptions,
    log: Callable[[str], None] = print,
    checkpoint: Callable[[dict], Any] | None = None,
) -> dict:
    """Run the sections of ``opts`` and return the results (keys :data:`RESULT_KEYS`).

    ``checkpoint(results)`` is called after each section (e.g. :func:`write_outputs`), so a run
    stopped part-way keeps what it measured.
    """
    opts.validate()
    if not opts.threads:  # chosen, not torch's default (every core, even the busy ones)
        opts.threads = default_threads()
        print(
            f"threads: {opts.threads} (chosen from {usable_cpus()} usable CPUs and the load average "
            f"{load_average()}; --threads N to set it)",
            file=sys.stderr,
        )
    torch.set_num_threads(int(opts.threads))
    t_start = time.perf_counter()
    results: dict[str, Any] = {
        "machine": machine_info(opts.device),
        "settings": asdict(opts),
        "table3": None,
        "throughput": None,
        "memory": None,
        "compile": None,
        "profile": None,
    }
    log(f"machine: {json.dumps(results['machine'])}")
    if "table3" in opts.sections:
        results["table3"] = table3(opts, log)
        _checkpoint(results, checkpoint)
    if "throughput" in opts.sections:
        points = throughput(opts, log)
        results["throughput"] = points
        mem = memory_table(points)
        mem["method"] = {
            "point": "fresh subprocess per point, ru_maxrss",
            "row": "one subprocess per row in increasing B, ru_maxrss high-water mark",
            "none": "in-process ru_maxrss high-water mark (approximate: an earlier, larger run may hold the mark)",
        }[opts.isolate]
        if torch.device(opts.device).type == "cuda":
            mem["method"] = "torch.cuda.max_memory_allocated per point"
        results["memory"] = mem
        _checkpoint(results, checkpoint)
    if opts.compile:
        results["compile"] = compile_bench(opts, log)
        _checkpoint(results, checkpoint)
    if opts.profile:
        results["profile"] = []
        for B in opts.profile_batches:
            p = profile_step(
                opts.profile_plant,
                B,
                opts.throughput_case,
                opts.dtypes[0],
                opts.jacobians[0],
                opts.device,
                warmup=max(opts.warmup, 1),
                top=opts.profile_top,
                overrides=opts.overrides,
            )
            results["profile"].append(p)
            log(f"profile {opts.profile_plant} B={B}: step {p['step_ms']:.1f} ms")
            _checkpoint(results, checkpoint)
    results["machine"]["load_average_end"] = load_average()
    results["wall_s"] = time.perf_counter() - t_start
    return results


def _checkpoint(results: dict, checkpoint: Callable[[dict], Any] | None) -> None:
    if checkpoint is not None:
        results["machine"]["load_average_end"] = load_average()
        checkpoint(results)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        _worker_main()
    else:
        sys.exit("usage: python scripts/benchlib.py worker  (the benchmark's CLI is scripts/bench.py)")

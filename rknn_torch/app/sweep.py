"""Sweep summaries: one table of config vs metrics over the job directories of a sweep.

:class:`SweepSummaryCallback` is a Hydra callback (registered in ``conf/config.yaml``) that writes
``summary.csv`` and ``summary.md`` into the sweep directory when a multirun ends. The same
:func:`collect_runs`/:func:`write_table` serve ``report.py`` for any set of run directories.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback

from ..sim.metrics import flatten_metrics

#: the metric columns of a summary (flattened keys; ``*`` = every output / input / parameter)
SUMMARY_METRICS = (
    "outputs/*/ise/mean",
    "outputs/*/iae/mean",
    "outputs/*/steady_state_rel_error/worst",
    "outputs/*/rmse_late/mean",
    "inputs/*/du_share_late/mean",
    "params/*/param_rel_rmse_late/mean",
    "nonfinite_steps/worst",
    "bound_violations/worst",
    "loop_ms/total/median",
    "loop_ms/total/max",
)


def natural_key(path: Path) -> list:
    """Sort key that orders job directories numerically: ``…/2`` before ``…/10``."""
    return [int(t) if t.isdecimal() else t for t in re.split(r"(\d+)", str(path))]


def _overrides(run_dir: Path) -> str:
    f = run_dir / ".hydra" / "overrides.yaml"
    if not f.is_file():
        return ""
    items = [ln.strip()[2:] for ln in f.read_text().splitlines() if ln.strip().startswith("- ")]
    return " ".join(items)


def collect_runs(dirs: list[Path]) -> list[dict[str, Any]]:
    """One row per run directory: run name, overrides, status and metric columns. A directory with
    ``metrics.json`` is a finished run (status ``ok``); one with ``error.txt`` a failed job, which
    gets a row with its error (so a sweep's summary shows every job)."""
    rows = []
    for d in dirs:
        mf = d / "metrics.json"
        if not mf.is_file():
            ef = d / "error.txt"
            if ef.is_file():
                lines = ef.read_text().splitlines()
                first = lines[0] if lines else "error"
                rows.append({"run": d.name, "dir": str(d), "overrides": _overrides(d), "status": first})
            elif (d / "checkpoint.pt").is_file():  # stopped by Ctrl-C/SIGTERM (or killed) after a save
                status = f"interrupted: {resume_command(d)}"
                rows.append({"run": d.name, "dir": str(d), "overrides": _overrides(d), "status": status})
            continue
        m = json.loads(mf.read_text())
        flat = flatten_metrics({k: v for k, v in m.items() if isinstance(v, dict)})
        row: dict[str, Any] = {
            "run": m.get("name", d.name),
            "dir": str(d),
            "overrides": _overrides(d),
            "status": "ok",
        }
        for pattern in SUMMARY_METRICS:
            head, _, tail = pattern.partition("*/")
            if not tail:
                if pattern in flat:
                    row[pattern] = flat[pattern]
                continue
            for k, v in flat.items():
                if k.startswith(head) and k.endswith("/" + tail):
                    row[k] = v
        rows.append(row)
    return rows


def write_table(rows: list[dict[str, Any]], out_base: Path) -> tuple[Path, Path]:
    """Write ``<out_base>.csv`` and ``<out_base>.md``; returns both paths."""
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    out_base.parent.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_base.with_suffix(".csv"), out_base.with_suffix(".md")
    with csv_path.open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=cols)
        wr.writeheader()
        wr.writerows(rows)

    def fmt(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    md_cols = [c for c in cols if c != "dir"]
    lines = ["| " + " | ".join(md_cols) + " |", "|" + "---|" * len(md_cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in md_cols) + " |" for r in rows]
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


#: what the last multirun of this process ended with (the command line's exit status reads it)
LAST_SWEEP: dict[str, Any] = {}


class SweepSummaryCallback(Callback):
    """Write ``summary.csv``/``summary.md`` of all jobs at the end of a multirun (a failed job's
    row holds its error) and record how many failed in :data:`LAST_SWEEP`."""

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        write_summary(Path(config.hydra.sweep.dir))


def write_summary(sweep_dir: Path) -> None:
    """``summary.csv``/``summary.md`` of the job directories in ``sweep_dir`` so far (also when a
    sweep is interrupted: its finished, failed and interrupted jobs), recorded in :data:`LAST_SWEEP`."""
    dirs = sorted((p for p in sweep_dir.iterdir() if p.is_dir()), key=natural_key)
    rows = collect_runs(dirs)
    LAST_SWEEP.clear()
    if rows:
        csv_path, md_path = write_table(rows, sweep_dir / "summary")
        stopped = sum(r["status"].startswith("interrupted") for r in rows)
        failed = sum(r["status"] != "ok" for r in rows) - stopped
        LAST_SWEEP.update(jobs=len(rows), failed=failed, summary=str(md_path))
        notes = (f", {failed} failed" if failed else "") + (f", {stopped} interrupted" if stopped else "")
        print(f"sweep summary ({len(rows)} runs{notes}): {md_path}")


def resume_command(run_dir: str | Path) -> str:
    """The shell command that resumes the run in ``run_dir``. A sweep job's directory name holds
    ``=`` and ``,`` (``0_controller.horizon=3,case=noise``), which Hydra's override grammar reads
    as syntax: such a path is quoted for Hydra, and the override for the shell."""
    path = os.fspath(run_dir)
    if re.fullmatch(r"[\w./+-]+", path):  # not ~: Hydra's grammar reads it
        return f"python scripts/run.py resume={path}"
    if not re.search(r"['\"$`\\]", path):
        return f"python scripts/run.py \"resume='{path}'\""
    return f"python scripts/run.py {shlex.quote(f'resume={_hydra_quoted(path)}')}"


def _hydra_quoted(path: str) -> str:
    """``path`` as a single-quoted value of Hydra's override grammar: a quote is escaped, and so
    are the backslashes before a quote or at the end (the only ones the grammar reads)."""
    body = re.sub(r"(\\*)'", lambda m: 2 * m.group(1) + "\\'", path)
    body = re.sub(r"(\\+)$", lambda m: 2 * m.group(1), body)
    return f"'{body}'"

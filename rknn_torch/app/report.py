"""Reports from finished run directories, without re-running anything.

:func:`report` finds every run directory (a folder with ``metrics.json``) under the given
paths, rebuilds each run's figures from its saved ``trajectory.pt`` into ``<out>/figures/<run>/``
and writes a side-by-side Markdown (and CSV) metrics table ``<out>/report.md``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .sweep import collect_runs, natural_key, write_table


def find_runs(paths: list[str | Path]) -> list[Path]:
    """Run directories under ``paths`` (a path that is itself a run counts), job numbers in numeric order."""
    found: set[Path] = set()
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"report: no such directory {p}")
        if (p / "metrics.json").is_file():
            found.add(p)
        found.update(m.parent for m in p.rglob("metrics.json"))
    return sorted(found, key=natural_key)


def report(paths: list[str | Path], out: str | Path, figures: bool = True) -> Path:
    """Write ``<out>/report.md``/``.csv`` (+ figures) for the runs under ``paths``; returns the .md path."""
    runs = find_runs(paths)
    if not runs:
        raise FileNotFoundError(f"report: no run directory (with metrics.json) under {list(map(str, paths))}")
    out = Path(out)
    rows = collect_runs(runs)
    if figures:
        from ..figures import close_all, make_figures, overlay

        by_plant: dict[str, list] = {}
        for row, d in zip(rows, runs, strict=True):
            tf = d / "trajectory.pt"
            if tf.is_file():
                payload = torch.load(tf, map_location="cpu", weights_only=False)
                label = f"{row['run']} {row['overrides']}".strip()
                close_all(
                    make_figures(
                        payload["traj"],
                        payload["meta"],
                        out / "figures" / f"{row['run']}_{d.name}",
                        title=label,
                    )
                )
                by_plant.setdefault(payload["meta"]["plant"], []).append(
                    (label, payload["traj"], payload["meta"])
                )
        for plant, group in by_plant.items():  # every reported run of a plant on one figure
            if len(group) > 1:
                close_all({"overlay": overlay(group, out / "figures" / f"overlay_{plant}.png")})
    _, md = write_table(rows, out / "report")
    return md


# ---- the controller issue's aims, checked against finished runs ---------------------------------
def _aims_of(cfg: dict, m: dict) -> list[tuple[str, float, float]]:
    """``(aim, measured, bound)`` rows for one run; every aim reads "measured ≤ bound"."""
    case, kind = cfg["case"]["name"], cfg["reference"]["kind"]
    rows: list[tuple[str, float, float]] = []
    if kind == "staircase" and case in ("nominal", "noise"):
        bound = 0.005 if case == "nominal" else 0.01
        for y, v in m["outputs"].items():
            rows.append((f"steady_state_rel_error {y}", v["steady_state_rel_error"]["worst"], bound))
    if case == "uncertain":
        ref = cfg["reference"]["value"] if kind == "constant" else []
        for (y, v), r in zip(m["outputs"].items(), ref, strict=False):  # a constant set-point only
            rows.append((f"rmse_late ÷ r {y}", v["rmse_late"]["worst"] / abs(r), 0.02))
        for p, v in m.get("params", {}).items():
            if "param_rel_rmse_late" in v:
                rows.append((f"param_rel_rmse_late {p}", v["param_rel_rmse_late"]["worst"], 0.10))
    for u, v in m["inputs"].items():
        if "du_share_late" in v:  # a baseline has no network to share the control with
            rows.append((f"du_share_late {u}", v["du_share_late"]["worst"], 0.10))
    rows.append(("nonfinite_steps", m["nonfinite_steps"]["worst"], 0.0))
    rows.append(("bound_violations", m["bound_violations"]["worst"], 0.0))
    return rows


def aims_table(paths: list[str | Path], out: str | Path) -> Path:
    """Markdown table of the aims of the paper's scenarios (docs/results.md) for the runs under ``paths``."""
    import json

    lines = ["| run | aim | measured | bound | met |", "|---|---|---|---|---|"]
    for d in find_runs(paths):
        cfg = json.loads((d / "config.json").read_text())
        m = json.loads((d / "metrics.json").read_text())
        for aim, val, bound in _aims_of(cfg, m):
            ok = val <= bound
            shown = f"{100 * val:.3f} %" if bound > 0 else f"{val:.0f}"
            bshown = f"≤ {100 * bound:.1f} %" if bound > 0 else "= 0"
            lines.append(
                f"| {m.get('name', d.name)} | {aim} | {shown} | {bshown} | {'yes' if ok else '**no**'} |"
            )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "aims.md"
    path.write_text("\n".join(lines) + "\n")
    return path

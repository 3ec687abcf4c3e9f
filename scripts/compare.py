"""Run every controller on any experiment and compare them.

python scripts/compare.py                                   # the eight paper experiments, all controllers
python scripts/compare.py --experiments tts_nominal_staircase vdv_noise_staircase --steps 300
python scripts/compare.py --experiments cstr_nominal_staircase --controllers rknn nmpc_rk pid
python scripts/compare.py --experiments my_runs/experiment/foo.yaml   # an experiment file anywhere
python scripts/compare.py --override plant.operating_point=[0.85,410] --experiments vdv_nominal_staircase

Controllers: ``rknn`` (the RK-NN controller), ``nmpc_rk`` (the RK-model NMPC: same model, EKF and
estimator, Gauss–Newton on u), ``pid`` (decentralised PID, pairing and gains by the generic rule
of rknn_torch.baselines.pid_rule) and ``dompc`` (perfect-model NMPC, do-mpc + IPOPT; only with the
``compare`` extra — the script says when it skips it). Every configuration comes from Hydra's
compose of ``conf/`` (``experiment=<name>``, ``logger=none`` and the ``--override``s; a result is
labelled with the experiment and its overrides) and every metric from
rknn_torch.sim.compute_metrics, so the numbers are the ones ``scripts/run.py`` would report.
Writes into ``--out``: ``comparison.md`` (the table), ``comparison.json`` (all metrics),
``<label>.png`` (all controllers' outputs and inputs overlaid) and ``<label>__<controller>.pt``
(trajectory and metrics; ``--reuse`` skips the runs already there, so a comparison can be
completed controller by controller).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import sys
import tempfile
import time
from dataclasses import fields
from datetime import datetime
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from rknn_torch.app.compose import compose_config, experiments, run_steps  # noqa: E402
from rknn_torch.app.runner import build_case, build_simulation  # noqa: E402
from rknn_torch.baselines import CONTROLLERS, available_controllers, baseline_metrics  # noqa: E402
from rknn_torch.baselines.nmpc_rk import NMPCConfig  # noqa: E402
from rknn_torch.plants import make_plant  # noqa: E402
from rknn_torch.sim import Trajectory, compute_metrics  # noqa: E402

COLORS = {"rknn": "C0", "nmpc_rk": "C1", "pid": "C2", "dompc": "C3"}
LABELS = {"rknn": "RK-NN", "nmpc_rk": "RK NMPC", "pid": "PID", "dompc": "do-mpc (perfect model)"}
PAPER = [
    "tts_nominal_staircase",
    "tts_nominal_sinusoid",
    "tts_noise_staircase",
    "tts_uncertain",
    "vdv_nominal_staircase",
    "vdv_nominal_sinusoid",
    "vdv_noise_staircase",
    "vdv_uncertain",
]


def run_one(controller: str, cfg: dict, steps: int, nmpc_iterations: int, nmpc_monotone: bool = False):
    """``(trajectory, plant, metrics)`` of one controller on one composed config."""
    settings = (
        NMPCConfig(iterations=nmpc_iterations, monotone=nmpc_monotone) if controller == "nmpc_rk" else None
    )
    sim, plant, reference = build_simulation(cfg, controller, settings)
    wall = time.perf_counter()
    traj = sim.run(steps)
    wall = time.perf_counter() - wall
    t_grid = torch.arange(steps, dtype=torch.float64) * plant.T_s
    stretches = reference.stretches(t_grid)
    amps = {n: law.amplitude for n, law in build_case(cfg["case"]).param_laws.items()}
    m = compute_metrics(traj, plant, stretches, amps, lead=int(cfg["controller"]["horizon"]))
    if controller != "rknn":
        baseline_metrics(m)
    m["wall_s"] = wall
    m["controller"] = controller
    return traj, plant, m


def experiment_overrides(exp: str, extra_dir: Path) -> tuple[str, list[str]]:
    """``(name, overrides)`` for an experiment name of conf/experiment or a path to an experiment
    file anywhere (linked into ``extra_dir/experiment`` so Hydra finds it as a group option)."""
    path = Path(exp)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise SystemExit(f"error: experiment file {path} does not exist")
        (extra_dir / "experiment").mkdir(parents=True, exist_ok=True)
        (extra_dir / "experiment" / path.name).write_text(path.read_text())
        return path.stem, [f"experiment={path.stem}"]
    known = experiments() + sorted(p.stem for p in (extra_dir / "experiment").glob("*.yaml"))
    if exp not in known:
        raise SystemExit(
            f"error: unknown experiment {exp!r}; known: {', '.join(known)} (or give a .yaml path)"
        )
    return exp, [f"experiment={exp}"]


def label_of(name: str, overrides: list[str]) -> str:
    """A result's label: the experiment, with the overrides that change what it runs."""
    return " ".join([name, *overrides]) if overrides else name


def file_stem(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", label).strip("_")


def fmt(v: float, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{100 * v:.3f} %" if pct else f"{v:.3g}"


def table(results: dict[str, dict[str, dict]]) -> str:
    """The Markdown comparison table: one row per (experiment, controller, output)."""
    head = (
        "| experiment | controller | output | ISE | IAE | steady-state rel. err. (worst stretch) | "
        "rmse_late | loop ms max | loop ms median | wall s |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for exp, per in results.items():
        for ctrl, m in per.items():
            lm = m["loop_ms"]["total"]
            for name, o in m["outputs"].items():
                sse = o.get("steady_state_rel_error", {}).get("worst")
                rows.append(
                    f"| {exp} | {ctrl} | {name} | {fmt(o['ise']['mean'])} | {fmt(o['iae']['mean'])} | "
                    f"{fmt(sse, pct=True) if sse is not None else '–'} | {fmt(o['rmse_late']['mean'])} | "
                    f"{lm['max']:.2f} | {lm['median']:.2f} | {m['wall_s']:.1f} |"
                )
    return head + "\n".join(rows) + "\n"


def figure(exp: str, trajs: dict, plant, path: Path) -> None:
    """Outputs (with the reference) and inputs of every controller, environment 0, overlaid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nq, nu = plant.n_y, plant.n_u
    fig, axes = plt.subplots(nq + nu, 1, figsize=(9, 2.3 * (nq + nu)), sharex=True)
    first = next(iter(trajs.values()))
    t = first.t.numpy()
    for q, sig in enumerate(plant.outputs):
        ax = axes[q]
        ax.plot(t, first.r[0, :, q].numpy(), "k--", lw=1.0, label="reference")
        for ctrl, tr in trajs.items():
            ax.plot(
                tr.t.numpy(),
                tr.y[0, :, q].numpy(),
                color=COLORS.get(ctrl),
                lw=1.0,
                label=LABELS.get(ctrl, ctrl),
            )
        ax.set_ylabel(f"{sig.name} [{sig.unit}]")
    for j, sig in enumerate(plant.inputs):
        ax = axes[nq + j]
        for ctrl, tr in trajs.items():
            ax.plot(tr.t.numpy(), tr.u[0, :, j].numpy(), color=COLORS.get(ctrl), lw=0.8)
        ax.set_ylabel(f"{sig.name} [{sig.unit}]")
    axes[-1].set_xlabel(f"t [{plant.time_unit}]")
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(exp)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description="Compare RK-NN, RK NMPC, PID and do-mpc on any experiment.")
    ap.add_argument(
        "--experiments",
        nargs="+",
        default=PAPER,
        metavar="EXP",
        help="names in conf/experiment or paths to experiment files (default: the eight paper experiments)",
    )
    ap.add_argument("--controllers", nargs="+", default=None, choices=CONTROLLERS, metavar="CTRL")
    ap.add_argument("--steps", type=int, default=None, help="override the reference's length")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default outputs/compare/<date>)")
    ap.add_argument("--override", nargs="*", default=[], help="extra Hydra overrides for every run")
    ap.add_argument(
        "--conf-dir",
        type=Path,
        default=None,
        help="a directory with your own config groups (plant/, experiment/), searched after conf/",
    )
    ap.add_argument("--nmpc-iterations", type=int, default=NMPCConfig.iterations)
    ap.add_argument(
        "--nmpc-monotone",
        action="store_true",
        help="the NMPC rejects steps that do not lower F (backtracking)",
    )
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="reuse the (experiment, controller) runs already saved in --out (<label>__<ctrl>.pt)",
    )
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    avail = available_controllers()
    ctrls = args.controllers or list(avail)
    missing = [c for c in ctrls if c not in avail]
    if missing:
        ap.error(f"controller(s) {missing} need the optional extra: pip install -e '.[compare]'")
    skipped = [c for c in CONTROLLERS if c not in ctrls]
    for c in skipped:
        why = "not asked for" if c in avail else "needs the optional extra: pip install -e '.[compare]'"
        print(f"skipping {c}: {why}")
    out = args.out or ROOT / "outputs" / "compare" / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict]] = {}
    extra = Path(tempfile.mkdtemp(prefix="rknn_compare_conf_"))
    if args.conf_dir is not None:  # the user's groups, with any experiment file given by path beside them
        if not args.conf_dir.is_dir():
            ap.error(f"--conf-dir {args.conf_dir}: no such directory")
        shutil.copytree(args.conf_dir, extra, dirs_exist_ok=True)
    for exp in args.experiments:
        name, overrides = experiment_overrides(exp, extra)
        label = label_of(name, args.override)
        ov = [*overrides, "logger=none", *args.override]
        if args.steps is not None:
            ov.append(f"steps={args.steps}")
        cfg = compose_config(ov, extra_dir=extra)
        steps = run_steps(cfg)
        trajs, plant = {}, None
        results[label] = {}
        for ctrl in ctrls:
            if ctrl == "dompc" and not hasattr(make_plant(cfg["plant"]["name"]), "casadi_rhs"):
                print(
                    f"skipping dompc on {label}: plant {cfg['plant']['name']!r} has no casadi_rhs (a CasADi model)"
                )
                continue
            saved = out / f"{file_stem(label)}__{ctrl}.pt"
            if args.reuse and saved.exists():  # a finished (experiment, controller) of this --out
                d = torch.load(saved, weights_only=False)
                traj, m = Trajectory(**d["traj"]), d["metrics"]
                plant = make_plant(cfg["plant"]["name"])
            else:
                traj, plant, m = run_one(ctrl, cfg, steps, args.nmpc_iterations, args.nmpc_monotone)
                torch.save(
                    {"traj": {f.name: getattr(traj, f.name) for f in fields(traj)}, "metrics": m}, saved
                )
            trajs[ctrl] = traj
            results[label][ctrl] = m
            ise = ", ".join(f"{k} {v['ise']['mean']:.3g}" for k, v in m["outputs"].items())
            print(f"{label:24s} {ctrl:8s} {steps} steps in {m['wall_s']:.1f} s; ISE {ise}", flush=True)
        figure(label, trajs, plant, out / f"{file_stem(label)}.png")
    md = table(results)
    cmd = "python scripts/compare.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (out / "comparison.md").write_text(f"# Controller comparison\n\n`{cmd.strip()}`\n\n{md}")
    (out / "comparison.json").write_text(json.dumps(results, indent=2, allow_nan=True))
    print(md)
    print(f"files: {out}")
    return results


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

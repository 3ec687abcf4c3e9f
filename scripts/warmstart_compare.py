"""Cold vs warm start (controller.init=<pretrained checkpoint>) on the paper's scenarios, as Markdown.

python scripts/warmstart_compare.py                                   # pretrains both plants first
python scripts/warmstart_compare.py --checkpoint three_tank=outputs/pretrain/<dir>/controller.pt \\
    --checkpoint van_de_vusse=outputs/pretrain/<dir>/controller.pt
python scripts/warmstart_compare.py 'vdv_*:steps=1500' --out outputs/warmstart.md   # shorter VdV runs

Every experiment runs once with two environments side by side: the cold start (the weights a
plain run draws, environment id 0) and the warm start (the checkpoint's weights), both with
environment id 0 — the same measurement noise — and every other setting of the experiment.
``--separate`` runs them instead as two ordinary runs through ``rknn_torch.app.runner.build_simulation``
(the ``controller.init`` path itself; twice the time, the same numbers up to rounding).

Metrics (physical units): early ISE = Σ (r − y)² T_s over the first 10 % of the run; early δu
share = mean |δu| / (|u_NN| + |δu|) over the first 50 steps; the same two from the first switch
of a staircase reference ("1st switch"; for VdV the first 10 % of a staircase run is at rest);
and the run's final metrics (metrics.json: ISE, rmse_late, du_share_late, steady-state error).
Positional arguments are Hydra overrides for every experiment; ``<glob>:<override>`` applies one
only to experiments whose name matches the glob.
"""

from __future__ import annotations

import argparse
import fnmatch
import math
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import rknn_torch.app.pretrain as pt
import rknn_torch.app.schema  # noqa: F401  (registers the run schema)
from rknn_torch.app.runner import build_case, build_simulation, rknn_config
from rknn_torch.checkpoint import load_controller
from rknn_torch.control import RKNNController
from rknn_torch.plants.three_tank import lowest_levels
from rknn_torch.sim import Simulation, Trajectory, slice_trajectory
from rknn_torch.sim.metrics import compute_metrics

CONF = Path(__file__).resolve().parents[1] / "conf"
ZERO = 1e-12  # |value| below this (any unit here) counts as zero to round-off
EXPERIMENTS = (
    "tts_nominal_staircase",
    "tts_nominal_sinusoid",
    "tts_noise_staircase",
    "vdv_nominal_staircase",
    "vdv_nominal_sinusoid",
    "vdv_noise_staircase",
)


def compose_cfg(config: str, overrides: list[str]) -> dict:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name=config, overrides=overrides)
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def first_switch(r: torch.Tensor) -> int | None:
    """Index of the first change of a reference ``r (T, Q)``, or None."""
    change = (r[1:] != r[:-1]).any(-1).nonzero().flatten()
    return int(change[0]) + 1 if change.numel() else None


def run_pair(plain: dict, checkpoint: str, separate: bool) -> tuple[list[Trajectory], object, object, float]:
    """Cold and warm trajectories (B = 1 each) of one experiment, plant and reference."""
    steps = int(plain["steps"] if plain["steps"] is not None else plain["reference"]["steps"])
    t0 = time.perf_counter()
    if separate:
        trajs = []
        for init in (None, checkpoint):
            loop, plant, reference = build_simulation(
                {**plain, "controller": {**plain["controller"], "init": init}}
            )
            trajs.append(loop.run(steps))
        return trajs, plant, reference, time.perf_counter() - t0
    cold_sim, plant, reference = build_simulation({**plain, "batch": 1})  # validates; draws the cold Θ
    cold_ctrl = cold_sim.controller
    cold = cold_ctrl.theta
    feats = cold_ctrl.features.names
    warm = load_controller(checkpoint, plant.name, feats, cold_ctrl.config.controller.neurons, 1)["theta"]
    case = build_case(plain["case"])
    ctrl = RKNNController(
        plant,
        rknn_config(plain),
        batch=2,
        noise_std=tuple(case.noise_std),
        estimate=tuple(case.estimate),
        theta0=torch.cat([cold, warm.to(cold)]),
        seed=int(plain["seed"]),
        env_ids=torch.zeros(2, dtype=torch.long),
    )
    sim = Simulation(ctrl, case, reference, seed=int(plain["seed"]), env_ids=torch.zeros(2, dtype=torch.long))
    traj = sim.run(steps)
    return [slice_trajectory(traj, 0), slice_trajectory(traj, 1)], plant, reference, time.perf_counter() - t0


def measure(traj: Trajectory, plant, reference, case: dict) -> dict:
    T = traj.t.shape[0]
    em = pt.early_metrics(traj, plant.T_s)
    out = {"early_ise": em["ise"][0].tolist(), "early_du": em["du_share"][0].tolist()}
    s = first_switch(traj.r[0])
    if s is not None:
        es = pt.early_metrics(traj, plant.T_s, start=s, ise_steps=max(1, T // 10))
        out["switch_ise"] = es["ise"][0].tolist()
        out["switch_du"] = es["du_share"][0].tolist()
        out["switch_at"] = s
    t_grid = torch.arange(T, dtype=torch.float64) * plant.T_s
    amps = {n: law["amplitude"] for n, law in case["param_laws"].items()}
    m = compute_metrics(traj, plant, reference.stretches(t_grid), amps)
    ys = [sig.name for sig in plant.outputs]
    us = [sig.name for sig in plant.inputs]
    out["ise"] = [m["outputs"][y]["ise"]["mean"] for y in ys]
    out["rmse_late"] = [m["outputs"][y]["rmse_late"]["mean"] for y in ys]
    out["sse"] = [m["outputs"][y].get("steady_state_rel_error", {}).get("mean", math.nan) for y in ys]
    out["du_late"] = [m["inputs"][u]["du_share_late"]["mean"] for u in us]
    out["nonfinite"] = m["nonfinite_steps"]["worst"]
    return out


def three_tank_ise_floor(traj: Trajectory, T_s: float) -> list[float]:
    """The early ISE (first 10 % of the run) below which no controller can go on the three tanks:
    the levels cannot fall faster than :func:`~rknn_torch.plants.three_tank.lowest_levels`
    allows, so where the reference starts below them every sample's error is at least the gap.
    Per output ``[y1, y2]``, m²·s (0 where the reference is not below the start)."""
    T = traj.t.shape[0]
    n = max(1, T // 10)
    t = torch.arange(n, dtype=torch.float64) * T_s
    floor = lowest_levels(traj.y[0, 0].double(), t)  # (n, 2): the lowest reachable levels
    gap = torch.clamp(floor - traj.r[0, :n].double(), min=0.0)
    return ((gap * gap).sum(0) * T_s).tolist()


def fmt(v: float) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.3g}"


def change(c: float, w: float) -> str:
    if c is None or w is None or math.isnan(c) or math.isnan(w):
        return "–"
    if abs(c) <= ZERO:  # the cold value is zero to round-off: a ratio would mean nothing
        return "±0" if abs(w) <= ZERO else "from ≈ 0"
    return f"{100.0 * (w - c) / abs(c):+.0f} %"


def table(rows: list[dict], groups: list[tuple[str, str, str]]) -> str:
    """Markdown: per experiment a cold, a warm and a change row; ``groups``: (key, title, kind)."""
    head = ["experiment", "start"]
    for _key, title, kind in groups:
        head.extend(f"{title} {kind}{i + 1}" for i in range(2))
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        for label in ("cold", "warm", "change"):
            cells = [f"`{r['name']}` ({r['steps']} steps)" if label == "cold" else "", label]
            for key, _, _ in groups:
                c, w = r["cold"].get(key), r["warm"].get(key)
                for i in range(2):
                    if c is None:
                        cells.append("–")
                    elif label == "cold":
                        cells.append(fmt(c[i]))
                    elif label == "warm":
                        cells.append(fmt(w[i]))
                    else:
                        cells.append(change(c[i], w[i]))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides; '<glob>:<override>' for some experiments")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="PLANT=PATH")
    ap.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS))
    ap.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    ap.add_argument("--separate", action="store_true", help="cold and warm as two ordinary runs")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    ckpts = dict(kv.split("=", 1) for kv in args.checkpoint)
    notes = []
    rows = []
    for name in args.experiments:
        ov = [
            o.split(":", 1)[1] if ":" in o else o
            for o in args.overrides
            if ":" not in o or fnmatch.fnmatch(name, o.split(":", 1)[0])
        ]
        plain = compose_cfg("config", [f"experiment={name}", "logger=none", *ov])
        plant_name = plain["plant"]["name"]
        if plant_name not in ckpts:
            t0 = time.perf_counter()
            out = Path("outputs/pretrain") / f"{time.strftime('%Y-%m-%d_%H-%M-%S')}_{plant_name}"
            ckpts[plant_name] = str(
                pt.pretrain(compose_cfg("pretrain", [f"plant={plant_name}"]), out, quiet=True)
            )
            notes.append(
                f"pretrained {plant_name} with the defaults in {time.perf_counter() - t0:.0f} s: `{ckpts[plant_name]}`"
            )
            print(notes[-1], file=sys.stderr)
        trajs, plant, reference, wall = run_pair(plain, ckpts[plant_name], args.separate)
        steps = trajs[0].t.shape[0]
        cold, warm = (measure(t, plant, reference, plain["case"]) for t in trajs)
        rows.append({"name": name, "steps": steps, "cold": cold, "warm": warm, "wall": wall, "plant": plant})
        if plant_name == "three_tank":
            floor = three_tank_ise_floor(trajs[0], plant.T_s)
            if floor[0] > 0:
                notes.append(
                    f"{name}: no controller gets the ISE 10 % of y1 below {floor[0]:.3g} (the levels cannot "
                    f"fall faster than with both pumps off and tank 3 empty); the cold start's "
                    f"{cold['early_ise'][0]:.3g} is {cold['early_ise'][0] / floor[0]:.2f}× that"
                    + (", so no warm start can halve it" if cold["early_ise"][0] < 2 * floor[0] else "")
                )
        print(f"{name}: {steps} steps in {wall:.0f} s", file=sys.stderr)
    legend = []
    for plant_name in sorted({r["plant"].name for r in rows}):
        pl = next(r["plant"] for r in rows if r["plant"].name == plant_name)
        ys = ", ".join(f"y{i + 1} = {s.name} [{s.unit}]" for i, s in enumerate(pl.outputs))
        us = ", ".join(f"u{i + 1} = {s.name}" for i, s in enumerate(pl.inputs))
        legend.append(f"{plant_name}: {ys}; {us}; checkpoint `{ckpts[plant_name]}`")
    early = table(
        rows,
        [
            ("early_ise", "ISE 10 %", "y"),
            ("early_du", "δu 50", "u"),
            ("switch_ise", "ISE 1st sw.", "y"),
            ("switch_du", "δu 1st sw.", "u"),
        ],
    )
    final = table(
        rows,
        [
            ("ise", "ISE", "y"),
            ("rmse_late", "rmse_late", "y"),
            ("du_late", "du_share_late", "u"),
            ("sse", "ss err", "y"),
        ],
    )
    cmd = "python scripts/warmstart_compare.py " + " ".join(sys.argv[1:] if argv is None else argv)
    md = "\n".join(
        [
            "### Early phase (cold vs warm start)",
            "",
            early,
            "",
            "### Final metrics",
            "",
            final,
            "",
            *[f"- {x}" for x in legend + notes],
            f"- command: `{cmd.strip()}`",
        ]
    )
    print(md)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Stress study: the RK-NN controller off the paper's scenarios, on random operating points and
random simultaneous multi-output staircases, for every plant.

python scripts/stress.py --threads 1                          # every built-in plant, nominal and noise, B = 256
python scripts/stress.py --plants van_de_vusse --batch 64 --cases noise
python scripts/stress.py --override controller.correction_bounds=clip ekf.disturbance=output

Per plant and case, B environments, each with its own (counter-based, B-independent) draws:

- an operating point: a set-point drawn uniformly in the plant's ``operating_range`` whose steady
  state (solved with the nominal parameters) has every input at least ``--margin`` (5 %) of its
  range inside its bounds; the run starts there, at rest;
- a staircase of ``--levels`` further set-points drawn the same way, every output changing at
  every switch (simultaneous multi-output steps);
- hold times of ``--hold-factor`` (4) × the slowest open-loop time constant of the plant over the
  environments' operating points (1/min |Re λ| of ∂f/∂x), at least ``--min-hold`` (100) steps —
  the closed loop, which adapts its network after each switch, needs longer than the plant.

The controller is the default RK-NN controller with the Hydra overrides given (``--override``,
the same keys as ``scripts/run.py``), or a baseline (``--controller nmpc_rk`` or ``pid``), or
``feedforward``: each set-point's exact steady-state input (nominal parameters), applied open
loop from the switch on — it knows the plant and the draws, so it is no controller but a check
that every set-point of the study can be reached in its hold at all. The case is the plant's own (``conf/plant/<plant>.yaml``:
``nominal`` or its ``noise`` levels). Reported per plant and case (``stress.md``, ``stress.json``):
the share of environments that reach each set-point (steady-state error ≤ 1 % of the set-point on
every output over the last 20 % of the hold) and every set-point, permanent failures (environments
still failing at the end: :func:`rknn_torch.sim.metrics.unrecovered`), non-finite steps, the share
of steps with an input at a bound, LM restarts, recoveries and (in ``stress.json``) retargets.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from rknn_torch.app.compose import compose_config  # noqa: E402
from rknn_torch.app.runner import build_case, rknn_config  # noqa: E402
from rknn_torch.baselines import NMPCController, PIDController  # noqa: E402
from rknn_torch.control import RKNNController  # noqa: E402
from rknn_torch.control.base import ControllerBase, LawOutput  # noqa: E402
from rknn_torch.noise import counter_normal  # noqa: E402
from rknn_torch.plants import PLANTS, make_plant  # noqa: E402
from rknn_torch.plants.steady import slowest_time_constant, solve_steady_state  # noqa: E402
from rknn_torch.sim import Simulation  # noqa: E402
from rknn_torch.sim.metrics import at_bound, unrecovered  # noqa: E402

BUILT_IN = ("three_tank", "van_de_vusse", "cstr")
REACH_TOL = 0.01  # steady-state error that counts as reaching a set-point (fraction of the set-point)
STREAM_LEVEL = 21  # counter-based noise streams of the draws (the loop uses 1 and 2)


def uniforms(seed: int, env_ids: torch.Tensor, step: int, dim: int) -> torch.Tensor:
    """Counter-based uniforms in (0, 1), ``(B, dim)``: environment i's draw does not depend on B."""
    z = counter_normal(seed, env_ids, step, dim, stream=STREAM_LEVEL)
    return 0.5 * (1.0 + torch.erf(z / math.sqrt(2.0)))


def feasible_levels(plant, env_ids: torch.Tensor, k: int, margin: float, seed: int, tries: int = 64):
    """Set-point ``k`` of every environment: ``(y (B, Q), x (B, n_x), u (B, n_u))`` drawn in the
    plant's operating range with a steady state ≥ ``margin`` inside every input range (rejection,
    a new counter per try). ``ValueError`` naming the plant if a draw never succeeds."""
    rng = torch.tensor(plant.output_range(), dtype=torch.float64)  # (Q, 2)
    B = env_ids.shape[0]
    y = torch.empty(B, plant.n_y, dtype=torch.float64)
    x = torch.empty(B, plant.n_x, dtype=torch.float64)
    u = torch.empty(B, plant.n_u, dtype=torch.float64)
    todo = torch.ones(B, dtype=torch.bool)
    for t in range(tries):
        idx = todo.nonzero().flatten()
        if idx.numel() == 0:
            break
        cand = rng[:, 0] + (rng[:, 1] - rng[:, 0]) * uniforms(seed, env_ids[idx], k * tries + t, plant.n_y)
        ss = solve_steady_state(plant, cand)
        us = plant.scale_u(ss.u)
        ok = ss.ok & ss.inside & ((us >= margin) & (us <= 1.0 - margin)).all(-1)
        y[idx[ok]], x[idx[ok]], u[idx[ok]] = cand[ok], ss.x[ok], ss.u[ok]
        todo[idx[ok]] = False
    if bool(todo.any()):
        raise ValueError(
            f"stress: no feasible set-point for {int(todo.sum())} environments of {plant.name} after {tries} "
            f"draws in its operating range {plant.output_range()} with a {100 * margin:.0f} % input margin"
        )
    return y, x, u


class Feedforward(ControllerBase):
    """Open loop: during hold k, the steady-state input of set-point k (module docstring)."""

    name = "feedforward"

    def __init__(self, plant, config, u_levels: torch.Tensor, hold: int, **kw) -> None:
        super().__init__(plant, config, observe=False, **kw)
        self.u_levels = self.plant.scale_u(u_levels)  # (levels + 1, B, R)
        self.hold = hold

    def _reset_law(self) -> None:
        pass

    def _law(self, ctx) -> LawOutput:
        u = self.u_levels[min(self.n // self.hold, self.u_levels.shape[0] - 1)]
        return LawOutput(u=u, u_nn=u, du=torch.zeros_like(u))


def scenario(
    plant, batch: int, levels: int, margin: float, hold_factor: float, seed: int, min_hold: int = 100
):
    """Random operating points and staircases: ``(x0, u0, reference (B, T, Q), holds [(a, b)], hold,
    slowest time constant, steady inputs (levels + 1, B, R))``."""
    ids = torch.arange(batch)
    y0, x0, u0 = feasible_levels(plant, ids, 0, margin, seed)
    tau = slowest_time_constant(plant, x0, u0)
    hold = max(min_hold, math.ceil(hold_factor * tau / plant.T_s))
    draws = [feasible_levels(plant, ids, k, margin, seed) for k in range(1, levels + 1)]
    stairs = [y0] + [d[0] for d in draws]
    u_levels = torch.stack([u0] + [d[2] for d in draws])
    T = hold * (levels + 1)
    ref = torch.cat([lv.unsqueeze(1).expand(-1, hold, -1) for lv in stairs], dim=1)  # (B, T, Q)
    holds = [(k * hold, (k + 1) * hold) for k in range(levels + 1)]
    assert ref.shape[1] == T
    return x0, u0, ref, holds, hold, tau, u_levels


def run_case(plant_name: str, case_name: str, args, overrides: list[str]) -> dict:
    """One plant and case: the study's numbers (module docstring)."""
    plant = make_plant(plant_name)
    cfg = compose_config([f"plant={plant_name}", f"case={case_name}", "logger=none", *overrides])
    case = build_case(cfg["case"])
    x0, u0, ref, holds, hold, tau, u_levels = scenario(
        plant, args.batch, args.levels, args.margin, args.hold_factor, args.seed, args.min_hold
    )
    K = int(cfg["controller"]["horizon"])
    common = {
        "batch": args.batch,
        "x0": x0,
        "u0": u0,
        "noise_std": tuple(case.noise_std),
        "estimate": tuple(case.estimate),
    }
    if args.controller == "rknn":
        ctrl = RKNNController(plant, rknn_config(cfg), seed=args.seed, **common)
    elif args.controller == "nmpc_rk":
        ctrl = NMPCController(plant, rknn_config(cfg), **common)
    elif args.controller == "feedforward":
        ctrl = Feedforward(plant, rknn_config(cfg), u_levels, hold, batch=args.batch, x0=x0, u0=u0)
    else:
        ctrl = PIDController(plant, None, rknn_config(cfg), **common)
    sim = Simulation(ctrl, case, ref, seed=args.seed, x0=x0, u0=u0)
    t0 = time.perf_counter()
    traj = sim.run(ref.shape[1])
    wall = time.perf_counter() - t0
    rel = (traj.y - traj.r).abs() / traj.r.abs().clamp_min(1e-12)  # (B, T, Q)
    reached = []
    for a, b in holds:  # the last 20 % of each hold, ending K steps before the next switch
        end = b - K if b < ref.shape[1] else b
        start = a + int(0.8 * (end - a))
        reached.append((rel[:, start:end].mean(1) <= REACH_TOL).all(-1))
    reached_t = torch.stack(reached, 1)  # (B, levels + 1)
    lo, hi = plant.u_bounds(traj.u)
    sat = at_bound(traj.u, lo, hi)
    c = traj.counters
    nonfinite = c["nonfinite_steps"] + (~torch.isfinite(traj.u)).any(-1).sum(1)
    res = {
        "plant": plant_name,
        "case": case_name,
        "batch": args.batch,
        "levels": args.levels + 1,
        "hold_steps": hold,
        "slowest_time_constant": tau,
        "steps": int(ref.shape[1]),
        "reach_each": reached_t.double().mean(0).tolist(),
        "reach_all": float(reached_t.all(1).double().mean()),
        "permanent_failures": int(unrecovered(traj, sat).sum()),
        "nonfinite_steps": int(nonfinite.sum()),
        "nonfinite_envs": int((nonfinite > 0).sum()),
        "saturated_share": float(sat.any(-1).double().mean()),
        "controller": args.controller,
        "lm_resets": int(c.get("lm_resets", torch.zeros(1)).sum()),
        "recoveries": int(c.get("recoveries", torch.zeros(1)).sum()),
        "retargets": int(c.get("retargets", torch.zeros(1)).sum()),
        "wall_s": wall,
        "failed_envs": (~reached_t.all(1)).nonzero().flatten().tolist()[:20],
    }
    return res


def table(rows: list[dict]) -> str:
    head = (
        "| controller | plant | case | B | set-points | hold (steps) | reach every set-point | reach each (min) | "
        "permanent failures | non-finite steps | steps with an input at a bound | LM restarts | recoveries |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['controller']} | {r['plant']} | {r['case']} | {r['batch']} | {r['levels']} | {r['hold_steps']} | "
        f"{100 * r['reach_all']:.1f} % | {100 * min(r['reach_each']):.1f} % | {r['permanent_failures']} | "
        f"{r['nonfinite_steps']} | {100 * r['saturated_share']:.1f} % | {r['lm_resets']} | {r['recoveries']} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", nargs="+", default=list(BUILT_IN), metavar="PLANT")
    ap.add_argument("--cases", nargs="+", default=["nominal", "noise"], choices=["nominal", "noise"])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--levels", type=int, default=3, help="set-point changes after the operating point")
    ap.add_argument(
        "--margin", type=float, default=0.05, help="steady inputs inside their range by this fraction"
    )
    ap.add_argument("--hold-factor", type=float, default=4.0, help="hold = factor × slowest time constant")
    ap.add_argument("--min-hold", type=int, default=100, help="but at least this many steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--controller",
        default="rknn",
        choices=["rknn", "nmpc_rk", "pid", "feedforward"],
        help="the controller under test",
    )
    ap.add_argument(
        "--override", nargs="*", default=[], help="Hydra overrides of the controller (run.py keys)"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "stress")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args(argv)
    for p in args.plants:
        if p not in PLANTS:
            ap.error(f"unknown plant {p!r}; registered: {sorted(PLANTS)}")
    if args.batch < 1 or args.levels < 1 or not 0 <= args.margin < 0.5 or args.hold_factor <= 0:
        ap.error("need --batch ≥ 1, --levels ≥ 1, 0 ≤ --margin < 0.5, --hold-factor > 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for plant in args.plants:
        for case in args.cases:
            r = run_case(plant, case, args, args.override)
            rows.append(r)
            print(
                f"{plant:14s} {case:8s} reach every set-point {100 * r['reach_all']:.1f} %, permanent failures "
                f"{r['permanent_failures']}, non-finite steps {r['nonfinite_steps']} ({r['wall_s']:.0f} s)",
                flush=True,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    md = table(rows)
    cmd = "python scripts/stress.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (args.out / "stress.md").write_text(f"# Stress study\n\n`{cmd.strip()}`\n\n{md}")
    (args.out / "stress.json").write_text(json.dumps(rows, indent=2))
    print(md)
    print(f"files: {args.out}")
    return rows


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

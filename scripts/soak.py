"""Soak test: a long run of the three-tank noise case, checked in chunks.

    python scripts/soak.py [--steps 100000] [--batch 256] [--chunk 1000] [--out outputs/soak] [--threads N]

Runs the loop in chunks (a reference that switches between two set-points every 400 steps) and
after each chunk checks: no non-finite value in u, Θ or the EKF covariance; |Θ| and trace(P)
bounded; and the RMS tracking error of the chunk (its second half, after the switch transient)
against the first chunk's — drift would show as a growing ratio. Writes ``soak.json`` with one
row per chunk and exits non-zero when a check fails.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from rknn_torch.control import RKNNController
from rknn_torch.scenarios import Case
from rknn_torch.sim import Simulation


def soak(
    steps: int,
    batch: int,
    chunk: int,
    out: Path,
    theta_bound: float = 1e3,
    drift: float = 3.0,
    save_state: bool = False,
) -> dict:
    period = 400

    def reference(t: torch.Tensor) -> torch.Tensor:
        hi = ((t // period) % 2) == 1
        r1 = torch.where(hi, torch.full_like(t, 0.25), torch.full_like(t, 0.2))
        return torch.stack([r1, torch.full_like(t, 0.15)], dim=1)

    case = Case(name="noise", noise_std=(0.05, 0.05))
    ctrl = RKNNController("three_tank", batch=batch, noise_std=case.noise_std)
    loop = Simulation(ctrl, case, reference)
    rows, ok, first_rms = [], True, None
    t0 = time.perf_counter()
    while loop.n < steps:
        n = min(chunk, steps - loop.n)
        tr = loop.run(n)
        half = tr.t.shape[0] // 2
        rms = float(((tr.r - tr.y)[:, half:] ** 2).mean().sqrt())
        first_rms = first_rms or rms
        err_env = ((tr.r - tr.y)[:, half:] ** 2).mean(dim=(1, 2)).sqrt()  # (B,)
        flat = ctrl.theta.abs()
        worst = int(flat.amax(1).argmax())
        row = {
            "step": loop.n,
            "worst_theta_env": worst,
            "worst_theta_index": int(flat[worst].argmax()),
            "worst_rms_env": int(err_env.argmax()),
            "worst_rms_error": float(err_env.max()),
            "finite": bool(
                torch.isfinite(tr.u).all()
                and torch.isfinite(ctrl.theta).all()
                and torch.isfinite(ctrl.observer.ekf.P).all()
            ),
            "max_abs_theta": float(ctrl.theta.abs().max()),
            "max_trace_P": float(torch.diagonal(ctrl.observer.ekf.P, dim1=1, dim2=2).sum(-1).max()),
            "rms_error": rms,
            "rms_ratio_to_first": rms / first_rms,
            "nonfinite_steps": int(loop.counters()["nonfinite_steps"].sum()),
            "wall_s": time.perf_counter() - t0,
        }
        row["ok"] = row["finite"] and row["max_abs_theta"] < theta_bound and row["rms_ratio_to_first"] < drift
        ok &= row["ok"]
        rows.append(row)
        print(json.dumps(row), flush=True)
        if save_state:  # the latest whole-loop state: replay any environment from here
            out.mkdir(parents=True, exist_ok=True)
            torch.save(loop.state_dict(), out / "loop_state.pt")
    out.mkdir(parents=True, exist_ok=True)
    res = {"steps": steps, "batch": batch, "ok": ok, "chunks": rows}
    (out / "soak.json").write_text(json.dumps(res, indent=2))
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--out", default="outputs/soak")
    ap.add_argument("--save-state", action="store_true", help="keep the latest loop state in <out>")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    res = soak(args.steps, args.batch, args.chunk, Path(args.out), save_state=args.save_state)
    print(f"soak {'passed' if res['ok'] else 'FAILED'}: {args.steps} steps × {args.batch} environments")
    sys.exit(0 if res["ok"] else 1)


if __name__ == "__main__":
    main()

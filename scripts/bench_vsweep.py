"""Speed-up of the vectorised sweep over the same grid as a Hydra multirun.

    python scripts/bench_vsweep.py [--steps 200] [--out outputs/bench_vsweep]

Runs the grid σ0 × λ (3 × 3 = 9 points, three tanks, nominal staircase, logger=none) once as a
vectorised sweep (one process, B = 9) and once as `scripts/run.py -m` (9 jobs, one after another,
the basic launcher), both as subprocesses, and prints the wall times and their ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIGMA0 = "2.0,4.0,6.0"
LAM = "0.001,0.01,0.1"


def timed(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", default="outputs/bench_vsweep")
    args = ap.parse_args(argv)
    out = (ROOT / args.out).resolve()
    common = ["experiment=tts_nominal_staircase", f"steps={args.steps}", "logger=none", "threads=1"]
    script = str(ROOT / "scripts" / "run.py")
    vec = timed(
        [
            sys.executable,
            script,
            *common,
            f"grid.sigma0=[{SIGMA0}]",
            f"grid.lam=[{LAM}]",
            f"hydra.run.dir={out}/vectorised",
        ]
    )
    lam_values = ",".join(f"[{v},{v}]" for v in LAM.split(","))
    multi = timed(
        [
            sys.executable,
            script,
            "-m",
            *common,
            f"controller.sigma0={SIGMA0}",
            f"controller.lam={lam_values}",
            f"hydra.sweep.dir={out}/multirun",
        ]
    )
    res = {
        "grid_points": 9,
        "steps": args.steps,
        "vectorised_s": vec,
        "multirun_s": multi,
        "speedup": multi / vec,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(res, indent=2))
    print(
        f"9 grid points × {args.steps} steps: vectorised {vec:.1f} s, multirun {multi:.1f} s, speed-up {multi / vec:.1f}×"
    )


if __name__ == "__main__":
    main()

"""Two settings of one run, timed in one process in alternating blocks of steps: an A/B ratio.

    python scripts/bench_ab.py --threads 1 --a inference_mode=true --b inference_mode=false
    python scripts/bench_ab.py --threads 1 --a inference_mode=true --b inference_mode=false experiment=vdv_nominal_staircase

Positional arguments are Hydra overrides of ``scripts/run.py`` for both loops (default: the
three-tank nominal staircase, one environment); ``--a`` and ``--b`` are the overrides of each.
On a shared machine the speed of a core drifts by tens of percent within a minute, so two
benchmark processes one after the other can disagree about which setting is faster. Here both
loops are built in one process and step in alternating blocks (A B, B A, A B, …), so a drift
hits both alike. Printed (and with ``--out`` written as JSON): the median Table 3 total per step
of each (the controller's operations, the simulated plant not included, as in ``bench.py``), the
median whole ``Simulation.step``, and the ratios B ÷ A.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from rknn_torch.app.compose import compose_config  # noqa: E402
from rknn_torch.app.runner import build_simulation  # noqa: E402
from rknn_torch.control import OPERATIONS  # noqa: E402


def build(overrides: list[str], steps: int):
    cfg = compose_config(["experiment=tts_nominal_staircase", "logger=none", *overrides])
    loop, _, _ = build_simulation(cfg)
    return loop, loop.reference_grid(steps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of both loops")
    ap.add_argument(
        "--a", action="append", default=[], metavar="KEY=VALUE", help="an override of loop A (repeatable)"
    )
    ap.add_argument(
        "--b", action="append", default=[], metavar="KEY=VALUE", help="an override of loop B (repeatable)"
    )
    ap.add_argument("--blocks", type=int, default=12, help="blocks per loop")
    ap.add_argument("--block-steps", type=int, default=25, help="sampling steps per block")
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps of each loop first")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    args = ap.parse_args(argv)
    if args.blocks < 1 or args.block_steps < 1 or args.warmup < 0:
        ap.error("--blocks and --block-steps must be ≥ 1, --warmup ≥ 0")
    torch.set_num_threads(args.threads)
    steps = args.warmup + args.blocks * args.block_steps
    loops = {k: build([*args.overrides, *extra], steps) for k, extra in (("A", args.a), ("B", args.b))}
    total: dict[str, list[float]] = {"A": [], "B": []}
    wall: dict[str, list[float]] = {"A": [], "B": []}

    def block(key: str, n: int, timed: bool) -> None:
        loop, r_grid = loops[key]
        for _ in range(n):
            tm: dict[str, float] = {}
            t0 = time.perf_counter()
            loop.step(r_grid, tm)
            dt = (time.perf_counter() - t0) * 1e3
            if timed:
                total[key].append(sum(tm.get(k, 0.0) for k in OPERATIONS))
                wall[key].append(dt)

    for key in ("A", "B"):
        block(key, args.warmup, False)
    for i in range(args.blocks):
        for key in ("A", "B") if i % 2 == 0 else ("B", "A"):
            block(key, args.block_steps, True)
    res = {
        "overrides": args.overrides,
        "a": args.a,
        "b": args.b,
        "threads": args.threads,
        "blocks": args.blocks,
        "block_steps": args.block_steps,
        **{f"total_ms_{k.lower()}": statistics.median(total[k]) for k in ("A", "B")},
        **{f"step_ms_{k.lower()}": statistics.median(wall[k]) for k in ("A", "B")},
    }
    res["total_ratio_b_over_a"] = res["total_ms_b"] / res["total_ms_a"]
    res["step_ratio_b_over_a"] = res["step_ms_b"] / res["step_ms_a"]
    name = " ".join(args.overrides) or "experiment=tts_nominal_staircase"
    print(
        f"{name}: Table 3 total per step A {res['total_ms_a']:.2f} ms ({' '.join(args.a) or 'as given'}), "
        f"B {res['total_ms_b']:.2f} ms ({' '.join(args.b) or 'as given'}): B ÷ A {res['total_ratio_b_over_a']:.2f}; "
        f"whole step A {res['step_ms_a']:.2f} ms, B {res['step_ms_b']:.2f} ms: B ÷ A {res['step_ratio_b_over_a']:.2f} "
        f"({args.blocks} blocks of {args.block_steps} steps each, alternating)"
    )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

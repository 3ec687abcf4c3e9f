"""A plant without hand partials against the same plant with them: ``f_jac`` and the whole step.

python scripts/bench_autodiff.py --threads 1 --out outputs/bench_autodiff/autodiff.md
python scripts/bench_autodiff.py --threads 1 --smoke

The "generic" plant is a built-in plant with its hand-derived ``f_jac`` hidden (a subclass that
sets ``f_jac = Plant.f_jac``, so its held dynamics delegate too): what a user's plant with only
``f`` and ``g`` runs. Three derivative paths per plant and batch size B:

- **hand**: the plant's analytic partials;
- **compiled** (the default of a plant without partials): forward-mode ``torch.func`` compiled
  once per shape (:class:`rknn_torch.autodiff.CompiledJacobians`), its compile time reported
  apart;
- **eager**: reverse-mode ``torch.func`` (``Plant.compile_jacobians = False``).

Per ``f_jac`` call (∂f/∂x and ∂f/∂u, the pair the RK sensitivities ask for) the median of
``--reps`` calls; per closed-loop step (the plant's nominal staircase, every default) the wall
time of ``--steps`` steps (a tenth of them at B > 1 024) after ``--warmup`` steps that absorb
the compiling. Numbers are times on this machine; compare the ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

import rknn_torch as rk  # noqa: E402
from rknn_torch.app.cli import emit_markdown  # noqa: E402
from rknn_torch.app.compose import compose_config  # noqa: E402
from rknn_torch.app.runner import build_case, build_simulation, rknn_config  # noqa: E402
from rknn_torch.plants import PLANTS, make_plant  # noqa: E402
from rknn_torch.plants.base import Plant  # noqa: E402


def generic(name: str, compiled: bool = True) -> Plant:
    """The built-in plant ``name`` with its hand partials hidden (``compiled``: the default path)."""
    base = type(make_plant(name))
    cls = type(f"Generic{base.__name__}", (base,), {"f_jac": Plant.f_jac, "compile_jacobians": compiled})
    return cls()


def point(plant: Plant, B: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    xs, us = plant.steady_state(1, torch.float64)
    g = torch.Generator().manual_seed(0)
    x = xs * (1 + 0.01 * torch.rand(B, xs.shape[1], generator=g, dtype=torch.float64))
    return x, us.expand(B, -1).contiguous(), plant.nominal_params(B, torch.float64)


def time_f_jac(plant: Plant, B: int, reps: int) -> tuple[float, float]:
    """``(median ms per f_jac(wrt="u") call, seconds of the first call)``."""
    x, u, p = point(plant, B)
    t0 = time.perf_counter()
    plant.f_jac(x, u, p, "u")
    first = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        plant.f_jac(x, u, p, "u")
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), first


def time_step(plant: Plant, name: str, B: int, warmup: int, steps: int) -> tuple[float, float]:
    """``(ms per closed-loop step, seconds of the warm-up)`` on the plant's nominal staircase."""
    exp = {"three_tank": "tts", "van_de_vusse": "vdv", "cstr": "cstr"}[name] + "_nominal_staircase"
    plain = compose_config([f"experiment={exp}", "logger=none", f"batch={B}"])
    _, _, reference = build_simulation(plain)  # validates; the reference of the experiment
    case = build_case(plain["case"])
    ctrl = rk.RKNNController(plant, rknn_config(plain), batch=B)
    sim = rk.Simulation(ctrl, case, reference)
    t0 = time.perf_counter()
    sim.run(warmup)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.run(steps)
    return 1e3 * (time.perf_counter() - t0) / steps, first


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--plants", nargs="+", default=["cstr", "three_tank", "van_de_vusse"], choices=sorted(PLANTS)
    )
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 1024, 16384])
    ap.add_argument("--step-batches", nargs="+", type=int, default=[1, 16384])
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--smoke", action="store_true", help="toy sizes, a few seconds (CI)")
    ap.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    args = ap.parse_args(argv)
    if args.smoke:
        args.plants, args.batches, args.step_batches = ["cstr"], [1], [1]
        args.reps, args.warmup, args.steps = 5, 2, 3
    torch.set_num_threads(args.threads)
    lines = [
        "| plant | B | f_jac hand ms | compiled ms (first call s) | eager ms | compiled ÷ hand | eager ÷ hand |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in args.plants:
        hand, comp, eager = make_plant(name), generic(name), generic(name, compiled=False)
        for B in args.batches:
            reps = max(3, args.reps if B <= 1024 else args.reps // 20)
            h, _ = time_f_jac(hand, B, reps)
            c, first = time_f_jac(comp, B, reps)
            e, _ = time_f_jac(eager, B, reps)
            lines.append(
                f"| {name} | {B} | {h:.3f} | {c:.3f} ({first:.1f}) | {e:.3f} | {c / h:.2f} | {e / h:.2f} |"
            )
            print(lines[-1], flush=True)
    lines += [
        "",
        "| plant | B | step hand ms | step compiled ms (warm-up s) | step eager ms | compiled ÷ hand | eager ÷ hand |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in args.plants:
        for B in args.step_batches:
            steps = args.steps if B <= 1024 else max(3, args.steps // 10)
            h, _ = time_step(make_plant(name), name, B, args.warmup, steps)
            c, first = time_step(generic(name), name, B, args.warmup, steps)
            e, _ = time_step(generic(name, compiled=False), name, B, min(args.warmup, 2), steps)
            lines.append(
                f"| {name} | {B} | {h:.2f} | {c:.2f} ({first:.1f}) | {e:.2f} | {c / h:.2f} | {e / h:.2f} |"
            )
            print(lines[-1], flush=True)
    cmd = "python scripts/bench_autodiff.py " + " ".join(sys.argv[1:] if argv is None else argv)
    md = "\n".join(
        [*lines, "", f"- torch {torch.__version__}, {args.threads} thread(s); command: `{cmd.strip()}`"]
    )
    emit_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

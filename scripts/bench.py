"""Benchmark the RK-NN closed loop: the paper's Table 3, throughput over B, memory, compile, profiles.

python scripts/bench.py --smoke                                   # CI: every section at toy sizes
python scripts/bench.py                                           # Table 3 (500 steps) + throughput
python scripts/bench.py --sections table3 --table-steps 1000
python scripts/bench.py --sections throughput --batches 1 1024 16384 --dtypes float64
python scripts/bench.py --compile --compile-batches 1 --sections  # torch.compile only (minutes)
python scripts/bench.py --profile --profile-batches 1 16384
python scripts/bench.py --device cuda

Writes <out>/bench.md and <out>/bench.json (default outputs/bench/). Timings depend on the
machine and its load (recorded in both files): compare ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import sys

from benchlib import (
    BATCHES,
    CASES,
    DTYPES,
    JACOBIANS,
    PLANT_NAMES,
    BenchOptions,
    run_benchmark,
    smoke_options,
    write_outputs,
)


def parser() -> argparse.ArgumentParser:
    d = BenchOptions()
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--smoke", action="store_true", help="tiny CI mode (the other size flags are ignored)")
    ap.add_argument(
        "--out",
        default=None,
        help=f"output directory for bench.md / bench.json (default {d.out}; --smoke: outputs/bench_smoke)",
    )
    ap.add_argument(
        "--sections",
        nargs="*",
        default=d.sections,
        choices=["table3", "throughput"],
        help="which of the main sections to run (none: only --compile / --profile)",
    )
    ap.add_argument("--plants", nargs="+", default=d.plants, choices=PLANT_NAMES)
    ap.add_argument("--device", default=d.device, help="cpu, cuda or cuda:N")
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch.set_num_threads (default: the usable CPUs less those the load average says are busy, printed)",
    )
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument(
        "--override",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="Hydra overrides of every benchmarked run (scripts/run.py keys, e.g. controller.horizon=10)",
    )
    g = ap.add_argument_group("Table 3")
    g.add_argument("--cases", nargs="+", default=d.cases, choices=CASES)
    g.add_argument("--table-steps", type=int, default=d.table_steps, help="steps per case")
    g.add_argument(
        "--table-steps-other",
        type=int,
        default=None,
        help="steps for the noise and uncertain cases (default: --table-steps)",
    )
    g.add_argument(
        "--table-budget",
        type=float,
        default=d.table_budget_s,
        help="seconds per case, 0 = none (stops early)",
    )
    g.add_argument("--skip-first", type=int, default=d.skip_first, help="first steps left out of the stats")
    g = ap.add_argument_group("throughput and memory")
    g.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    g.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=DTYPES)
    g.add_argument("--jacobians", nargs="+", default=list(JACOBIANS), choices=JACOBIANS)
    g.add_argument("--throughput-case", default=d.throughput_case, choices=CASES)
    g.add_argument("--warmup", type=int, default=d.warmup, help="untimed steps per point")
    g.add_argument("--timed", type=int, default=d.timed, help="timed steps per point (median reported)")
    g.add_argument(
        "--step-budget",
        type=float,
        default=d.step_budget_s,
        help="seconds: a step longer (or predicted longer) ends the row, 0 = none",
    )
    g.add_argument(
        "--isolate",
        default=d.isolate,
        choices=["point", "row", "none"],
        help="fresh subprocess per point (memory per point), per row, or none (in-process)",
    )
    g = ap.add_argument_group("torch.compile (off by default: minutes per shape on CPU)")
    g.add_argument("--compile", action="store_true")
    g.add_argument("--compile-batches", type=int, nargs="+", default=d.compile_batches)
    g.add_argument("--compile-plant", default=d.compile_plant, choices=PLANT_NAMES)
    g = ap.add_argument_group("profiles")
    g.add_argument("--profile", action="store_true", help="torch.profiler + cProfile of one step")
    g.add_argument("--profile-batches", type=int, nargs="+", default=d.profile_batches)
    g.add_argument("--profile-plant", default=d.profile_plant, choices=PLANT_NAMES)
    g.add_argument("--profile-top", type=int, default=d.profile_top)
    return ap


def options(args: argparse.Namespace) -> BenchOptions:
    if args.smoke:
        o = smoke_options(args.out or "outputs/bench_smoke")
        o.device, o.threads, o.overrides = args.device, args.threads, list(args.override)
        return o
    return BenchOptions(
        plants=args.plants,
        cases=args.cases,
        table_steps=args.table_steps,
        table_steps_other=args.table_steps_other,
        table_budget_s=args.table_budget,
        skip_first=args.skip_first,
        batches=args.batches,
        dtypes=args.dtypes,
        jacobians=args.jacobians,
        throughput_case=args.throughput_case,
        warmup=args.warmup,
        timed=args.timed,
        step_budget_s=args.step_budget,
        isolate=args.isolate,
        device=args.device,
        threads=args.threads,
        seed=args.seed,
        overrides=list(args.override),
        compile=args.compile,
        compile_batches=args.compile_batches,
        compile_plant=args.compile_plant,
        profile=args.profile,
        profile_batches=args.profile_batches,
        profile_plant=args.profile_plant,
        profile_top=args.profile_top,
        sections=args.sections,
        out=args.out or BenchOptions().out,
    )


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    opts = options(args)
    results = run_benchmark(
        opts, log=lambda s: print(s, flush=True), checkpoint=lambda r: write_outputs(r, opts.out)
    )
    md, js = write_outputs(results, opts.out)
    print(md.read_text())
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How far two cold starts differ: the noise floor of every warm ÷ cold ratio, as Markdown.

python scripts/cold_spread.py --threads 1 --batch 64 --plants three_tank      # seed 0 against seed 1
python scripts/cold_spread.py --threads 1 --batch 64 --seeds 2 3 --experiments tts_nominal_staircase

A cold start draws its RBF centres at random (W = 0, centres around the operating point; each
environment its own draw from the run's seed). For each plant's experiments (the ones
``scripts/warmstart_compare.py`` runs, and its held-out staircase; ``--no-heldout`` skips it) and
each seed S of ``--seeds``, the configured network runs twice side by side on the same measurement
noise: with the centres a run of seed 0 draws and with the centres seed S draws; nothing else
differs. Reported, with ``warmstart_compare``'s definitions and columns: the early δu share
"S ÷ 0" per input; the worst set-point change ISE (per output, and of all outputs together), the
worst final tracking metric and the worst late δu share or parameter error, both ways,
"S ÷ 0 · 0 ÷ S" (the largest ratio each way, from the same two runs: neither draw is the
reference). Each ratio is of the worst environment of one
half to the worst of the other, as in ``warmstart_compare``. A warm start whose ratio lies inside
this spread cannot be told from another draw of the cold start.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

import warmstart_compare as wc  # noqa: E402  (a sibling script: scripts/ is on the path)
from warmstart_compare import cold_theta  # noqa: E402

from rknn_torch.app.cli import emit_markdown, positive_int  # noqa: E402
from rknn_torch.app.compose import compose_config  # noqa: E402
from rknn_torch.app.runner import build_case, build_simulation  # noqa: E402
from rknn_torch.plants import make_plant  # noqa: E402


def spread(plant, exp: str, seed: int, batch: int, overrides: list[str]) -> tuple[dict, dict]:
    """``compare`` of the cold start of seed ``seed`` against seed 0's on one experiment, and of
    seed 0's against seed ``seed``'s (the same two runs): the worst ratio each way."""
    plain = compose_config([f"experiment={exp}", "logger=none", "seed=0", *overrides])
    reference = build_simulation({**plain, "batch": 1})[2]
    other = cold_theta(plain, batch, seed)
    cold, again = wc.side_by_side(plant, plain, plain, build_case(plain["case"]), reference, other, batch)
    t_grid = torch.arange(cold.t.shape[0], dtype=torch.float64) * plant.T_s
    amps = {n: law["amplitude"] for n, law in plain["case"]["param_laws"].items()}
    args = (reference.stretches(t_grid), amps, int(plain["controller"]["horizon"]))
    return wc.compare(plant, cold, again, *args), wc.compare(plant, again, cold, *args)


def heldout_spread(plant, seed: int, overrides: list[str], steps: int | None) -> tuple[dict, dict]:
    """:func:`spread` on ``warmstart_compare``'s held-out staircase."""
    plain = compose_config([f"plant={plant.name}", "logger=none", "seed=0", *overrides])
    other = cold_theta(plain, wc.HELDOUT_BATCH, seed)
    cold, again, holds, lead = wc.heldout(plant, plain, plain, other, steps=steps)
    kw = {"first_change": wc.HELDOUT_FIRST_CHANGE}
    return wc.compare(plant, cold, again, holds, {}, lead, **kw), wc.compare(
        plant, again, cold, holds, {}, lead, **kw
    )


def row(label: str, fwd: dict, bwd: dict) -> str:
    """A table row: the early δu share S ÷ 0 per input, and each worst cell as S ÷ 0 · 0 ÷ S."""
    early = wc.early_cell(fwd)
    cells = [f"{a} · {b}" for a, b in zip(wc.worst_cells(fwd), wc.worst_cells(bwd), strict=True)]
    return f"| {label} | {early} | " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for every experiment")
    ap.add_argument("--plants", nargs="+", default=["three_tank", "van_de_vusse", "cstr"])
    ap.add_argument("--experiments", nargs="+", default=None, help="default: warmstart_compare's")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1], help="the other draws, against seed 0's")
    ap.add_argument("--batch", type=positive_int, default=1, help="environments per draw in each experiment")
    ap.add_argument("--steps", type=positive_int, default=None, help="shorten every run")
    ap.add_argument("--threads", type=positive_int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    ap.add_argument(
        "--no-heldout",
        dest="heldout",
        action="store_false",
        help="skip warmstart_compare's held-out staircase",
    )
    args = ap.parse_args(argv)
    if any(s < 1 for s in args.seeds) or len(set(args.seeds)) < len(args.seeds):
        ap.error(f"--seeds: distinct seeds ≥ 1 (0 is the reference draw), got {args.seeds}")
    if any(o.split("=", 1)[0].lstrip("+~") == "seed" for o in args.overrides):
        ap.error("seed=…: the reference draw is seed 0's and the other draws are --seeds; no seed override")
    wc.check_arguments(ap, args.plants, args.experiments, args.out)  # before any work
    if args.steps is not None:
        args.overrides = [*args.overrides, f"steps={args.steps}"]
    wc.check_runs(args.plants, args.experiments, args.overrides, args.batch, args.heldout)
    torch.set_num_threads(args.threads)
    lines = [
        "| plant | run | early δu share, S ÷ 0 (unsaturated steps, per input) | worst set-point change ISE per output, S ÷ 0 · 0 ÷ S | worst set-point change ISE of all outputs (scaled), S ÷ 0 · 0 ÷ S | worst final tracking metric, S ÷ 0 · 0 ÷ S | worst late δu share or parameter error, S ÷ 0 · 0 ÷ S |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in args.plants:
        plant = make_plant(name)
        for exp in args.experiments or wc.EXPERIMENTS.get(name, []):
            if compose_config([f"experiment={exp}", "logger=none"])["plant"]["name"] != name:
                continue
            for seed in args.seeds:
                t0 = time.perf_counter()
                fwd, bwd = spread(plant, exp, seed, args.batch, args.overrides)
                lines.append(row(f"{name} | `{exp}`, seed {seed} (B = {args.batch})", fwd, bwd))
                print(f"{exp}, seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        if args.heldout:
            for seed in args.seeds:
                fwd, bwd = heldout_spread(plant, seed, args.overrides, args.steps)
                label = f"{name} | held-out staircase, seed {seed} (B = {wc.HELDOUT_BATCH})"
                lines.append(row(label, fwd, bwd))
    cmd = "python scripts/cold_spread.py " + " ".join(sys.argv[1:] if argv is None else argv)
    md = "\n".join([*lines, "", f"- command: `{cmd.strip()}`"])
    emit_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

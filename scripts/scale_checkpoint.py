"""A controller checkpoint with some inputs' fitted laws weakened or held, for ``controller.init``.

python scripts/scale_checkpoint.py outputs/pretrain/<dir>/controller.pt --scale-inputs Q_dot=0.25 --out cstr_q.pt
python scripts/run.py experiment=cstr_uncertain controller.init=cstr_q.pt

The source's output weights of each input named (``--scale-inputs NAME=FACTOR``, ``--hold-inputs
NAME``: factor 0) are multiplied by the factor; centres, widths and the other inputs' weights are
kept (:func:`rknn_torch.checkpoint.scale_checkpoint`). It is what ``scripts/warmstart_compare.py
--scale-inputs`` measures, written as a checkpoint a run can load: docs/pretraining.md shows where
a weakened law is the better warm start (the CSTR's Q̇). The new checkpoint records its source
and factors; a run that loads it says so. Refused with one ``error:`` line, nothing written: a
prior law's checkpoint, a "warm start = cold start" (no fitted law), an unknown input or a factor
that is not a number ≥ 0, factors that change no weight, an ``--out`` that is the source or the
unscaled checkpoint it was made from, and an existing ``--out`` without ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from rknn_torch.checkpoint import input_factors, read_controller, scale_checkpoint, scaled_note  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="the source checkpoint (a pretraining's controller.pt, a run's)")
    ap.add_argument(
        "--scale-inputs",
        nargs="+",
        default=[],
        metavar="INPUT=FACTOR",
        help="the output weights of these inputs multiplied by FACTOR (≥ 0; 0 holds it at u[n−1])",
    )
    ap.add_argument(
        "--hold-inputs",
        nargs="+",
        default=[],
        metavar="INPUT",
        help="the output weights of these inputs set to 0: the network holds them as a cold start does",
    )
    ap.add_argument("--out", required=True, help="the checkpoint to write")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = ap.parse_args(argv)
    factors = input_factors(args.hold_inputs, args.scale_inputs)
    path = scale_checkpoint(args.checkpoint, args.out, factors, overwrite=args.overwrite)
    print(f"wrote {path}: {scaled_note(read_controller(path))}")
    print(f"warm-start a run with controller.init={path}")
    return 0


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

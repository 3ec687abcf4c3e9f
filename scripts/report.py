"""Rebuild figures and a Markdown metrics table from finished run directories.

python scripts/report.py outputs/multirun/<sweep>            # every run under a sweep
python scripts/report.py run_a run_b --out outputs/reports/x  # chosen runs side by side
"""

from __future__ import annotations

import argparse

from rknn_torch.app.report import aims_table, report


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="+", help="run directories or folders that contain them")
    ap.add_argument("--out", default="outputs/report", help="where report.md, report.csv and figures/ go")
    ap.add_argument("--no-figures", action="store_true", help="only the metrics table")
    ap.add_argument("--aims", action="store_true", help="also check the controller issue's aims (aims.md)")
    args = ap.parse_args(argv)
    md = report(args.paths, args.out, figures=not args.no_figures)
    print(md.read_text())
    print(f"report: {md}")
    if args.aims:
        aims = aims_table(args.paths, args.out)
        print(aims.read_text())
        print(f"aims: {aims}")


if __name__ == "__main__":
    from rknn_torch.app.cli import run_script

    run_script(main)

"""Scores runs the way the paper's tables do, beside the paper's numbers, and plots them as the paper lays out.

    python scripts/report.py RUNS_DIR [--out DIR] [--format markdown|csv] [--json FILE] [--include-unfinished]
                                      [--strict]

A run is a folder under RUNS_DIR with args.json and evaluations.csv (aeq_td3.py and aeq_sac.py write both). What
a cell holds, how it is scored and which figures --out writes: docs/reproducing.md, "The report". The code is in
aeq_repro/ (report_runs, run_files, tables, figures), aeq_utils/run_folder.py and theory/measured.py.
"""
import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # aeq_repro, aeq_utils, theory


def write_report(groups, cells, out):
    from aeq_repro import figures as f
    from aeq_repro.tables import markdown_table
    from theory.measured import counts_against_theory, familiarity_theory_table, plot_counts_against_theory

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(markdown_table(cells))
    written = [out / "results.md", *f.plot_paper_curves(groups, out),
               f.plot_fig8(groups, out / "fig8_betas.png"), f.plot_familiarity(groups, out / "fig4_familiarity.png")]
    found = counts_against_theory(groups)
    if found:
        (out / "familiarity_theory.md").write_text(familiarity_theory_table(groups, found))
        written += [out / "familiarity_theory.md",
                    plot_counts_against_theory(groups, found, out / "fig4_counts_theory.png", f.figure, f.save)]
    return [p for p in written + f.plot_per_script(groups, out) if p is not None]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_dir", nargs="?", default="runs", help="the folder holding the run folders")
    parser.add_argument("--out", metavar="DIR", type=Path, help="write results.md and the figures into DIR")
    parser.add_argument("--format", choices=["markdown", "csv"], default="markdown",
                        help="how the table is printed to stdout")
    parser.add_argument("--json", metavar="FILE", type=Path,
                        help="also write the table's numbers, and each run's, as JSON")
    parser.add_argument("--include-unfinished", action="store_true",
                        help="count the runs without final.json (in progress or stopped) in the cells and plots")
    parser.add_argument("--strict", action="store_true",
                        help="refuse (exit 1) runs that repeat a seed of their configuration, instead of keeping "
                             "the newest try in its row")
    args = parser.parse_args(argv)
    from aeq_repro.report_runs import group_runs, load_runs
    from aeq_repro.tables import csv_table, markdown_table, results_table
    from aeq_utils.console import error_lines
    from aeq_utils.errors import UsageError

    try:
        groups = group_runs(load_runs(args.runs_dir, optional=args.out is not None), args.include_unfinished,
                            args.strict)
        cells = results_table(groups)
        if args.out is not None:
            for path in write_report(groups, cells, args.out):
                print(f"wrote {path}", file=sys.stderr)
        if args.json is not None:
            args.json.write_text(json.dumps({"cells": cells}, indent=1))
            print(f"wrote {args.json}", file=sys.stderr)
    except (UsageError, OSError) as e:  # OSError: an --out or --json that cannot be written
        sys.exit(error_lines(e))  # exit 1 (EXIT_ERROR)
    print(markdown_table(cells) if args.format == "markdown" else csv_table(cells), end="")


if __name__ == "__main__":
    main()

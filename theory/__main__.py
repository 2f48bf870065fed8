"""python -m theory [--quick] [--json FILE] [--plots DIR]: print the theory tables."""

import argparse
import json
import pathlib
import time

from theory.tables import all_tables, format_table


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m theory", description=__doc__)
    parser.add_argument("--quick", action="store_true",
                        help="smaller samples and buffers (same tables), for smoke tests")
    parser.add_argument("--json", metavar="FILE", help="also write the tables as JSON")
    parser.add_argument("--plots", metavar="DIR", help="also write fig4_familiarity.png")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    tables = all_tables(quick=args.quick)
    for table in tables:
        print(format_table(table), end="\n\n")
    if args.plots:
        from theory.plots import plot_fig4

        directory = pathlib.Path(args.plots)
        directory.mkdir(parents=True, exist_ok=True)
        plot_fig4(directory / "fig4_familiarity.png", quick=args.quick)
    seconds = time.perf_counter() - start
    print(f"done in {seconds:.1f} s")
    if args.json:
        document = dict(quick=args.quick, seconds=seconds, tables=tables)
        pathlib.Path(args.json).write_text(json.dumps(document, indent=2))


if __name__ == "__main__":
    main()

"""Scores finished runs the way the paper's tables do, beside the paper's numbers.

A run's score is the mean of its last 10 evaluations (runs/*/evaluations.csv); a table cell is the mean and
standard deviation of that score over seeds. Runs are grouped by environment and --exp-name (read from the run's
args.json), so name runs after the paper's rows (AEQ-TD3, TD3, ...; scripts/sweep.py does) to line them up with
scripts/paper_results.csv. Folders that scripts/sweep.py moved aside after a failure (NAME.failed-N) are left out.

    python scripts/summarize_runs.py [runs]
"""
import argparse
import csv
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

PAPER_RESULTS = Path(__file__).with_name("paper_results.csv")
LAST_EVALUATIONS = 10


def run_score(csv_path):
    """Mean of the last 10 return_mean values, and the last global_step; None for a run with no evaluation."""
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    last = rows[-LAST_EVALUATIONS:]
    return float(np.mean([float(r["return_mean"]) for r in last])), int(rows[-1]["global_step"])


def run_group(run_dir):
    """(env_id, exp_name) of a run: from its args.json, else from a folder named {env_id}__{exp_name}__{seed}__{time};
    None for a folder that is neither, or one that scripts/sweep.py moved aside after a failure."""
    if re.search(r"\.failed-\d+$", run_dir.name):
        return None
    try:
        with open(run_dir / "args.json") as f:
            args = json.load(f)["args"]
        return args["env_id"], args["exp_name"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        parts = run_dir.name.split("__")
        return (parts[0], parts[1]) if len(parts) == 4 else None


def summarize(runs_dir):
    """{(env_id, exp_name): [(score, steps), ...]} over the run folders under runs_dir."""
    groups = defaultdict(list)
    for csv_path in sorted(Path(runs_dir).glob("*/evaluations.csv")):
        group = run_group(csv_path.parent)
        scored = run_score(csv_path) if group else None
        if scored is not None:
            groups[group].append(scored)
    return groups


def paper_results():
    """{(env name without version, algorithm): [(table, steps, mean, std), ...]}: SAC is in two tables."""
    rows = defaultdict(list)
    with open(PAPER_RESULTS, newline="") as f:
        for r in csv.DictReader(f):
            rows[(r["env"].split("-")[0], r["algorithm"])].append(
                (r["table"], int(r["steps"]), float(r["mean"]), float(r["std"])))
    return rows


def paper_cell(paper, env_id, exp_name, steps):
    """The paper's cell for a group: its row at the budget nearest the runs' steps. A name with a budget suffix
    (scripts/sweep.py's SAC-2M) is the paper's row without it, at that budget."""
    env = env_id.split("-")[0]
    suffix = re.fullmatch(r"(.+)-(\d+)([kM])", exp_name)
    if (env, exp_name) not in paper and suffix:
        exp_name, steps = suffix[1], int(suffix[2]) * {"k": 1000, "M": 1_000_000}[suffix[3]]
    cells = paper.get((env, exp_name))
    return min(cells, key=lambda cell: abs(cell[1] - steps)) if cells else None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_dir", nargs="?", default="runs", help="the folder holding the run folders")
    runs_dir = parser.parse_args(argv).runs_dir
    groups = summarize(runs_dir)
    if not groups:
        sys.exit(f"error: no evaluations.csv with evaluations under {runs_dir}/")
    paper = paper_results()
    print("| env | exp_name | seeds | steps | score (mean ± std) | paper (table, steps: mean ± std) |")
    print("|---|---|---|---|---|---|")
    for (env_id, exp_name), scored in sorted(groups.items()):
        scores = np.array([s for s, _ in scored])
        steps = min(n for _, n in scored)
        ref = paper_cell(paper, env_id, exp_name, steps)
        ref_text = f"Table {ref[0]}, {ref[1]}: {ref[2]:.1f} ± {ref[3]:.1f}" if ref else "-"
        print(f"| {env_id} | {exp_name} | {len(scores)} | {steps} | {scores.mean():.1f} ± {scores.std():.1f} | {ref_text} |")


if __name__ == "__main__":
    main()

"""Scores finished runs the way the paper's tables do, beside the paper's numbers.

A run's score is the mean of its last 10 evaluations (runs/*/evaluations.csv); a table cell is the mean and
standard deviation of that score over seeds. Runs are grouped by environment and --exp-name, so name runs
after the paper's rows (AEQ-TD3, TD3, ...) to line them up with scripts/paper_results.csv.

    python scripts/summarize_runs.py [runs]
"""
import argparse
import csv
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


def summarize(runs_dir):
    """{(env_id, exp_name): [(score, steps), ...]} from run folders named {env_id}__{exp_name}__{seed}__{time}."""
    groups = defaultdict(list)
    for csv_path in sorted(Path(runs_dir).glob("*/evaluations.csv")):
        parts = csv_path.parent.name.split("__")
        if len(parts) != 4:
            continue
        scored = run_score(csv_path)
        if scored is not None:
            groups[(parts[0], parts[1])].append(scored)
    return groups


def paper_results():
    """{(env name without version, algorithm): (table, steps, mean, std)}"""
    with open(PAPER_RESULTS, newline="") as f:
        return {(r["env"].split("-")[0], r["algorithm"]): (r["table"], int(r["steps"]), float(r["mean"]), float(r["std"]))
                for r in csv.DictReader(f)}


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
        ref = paper.get((env_id.split("-")[0], exp_name))
        ref_text = f"Table {ref[0]}, {ref[1]}: {ref[2]:.1f} ± {ref[3]:.1f}" if ref else "-"
        print(f"| {env_id} | {exp_name} | {len(scores)} | {steps} | {scores.mean():.1f} ± {scores.std():.1f} | {ref_text} |")


if __name__ == "__main__":
    main()

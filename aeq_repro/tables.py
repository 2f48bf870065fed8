"""The report's numbers: each configuration's scores (mean ± sample sd over seeds, the IQM with its bootstrap
interval from MIN_SEEDS_FOR_INTERVAL seeds on), the paper's cell beside them, as markdown, CSV or JSON."""
import csv
import io
from collections import defaultdict, namedtuple
from pathlib import Path

import numpy as np
from scipy import stats

from aeq_repro.grid import VARIANTS

PAPER_RESULTS = Path(__file__).resolve().parent.parent / "scripts" / "paper_results.csv"
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0  # a fixed seed: the same runs always give the same interval
CONFIDENCE_LEVEL = 0.95
# Below this many seeds no bootstrap interval: 4 seeds have 35 distinct resamples, 3 have 10, and the percentile
# interval is then about the seeds' [min, max] (and at fewer than 4 the IQM is the plain mean). The seeds' range
# is shown instead, named as such.
MIN_SEEDS_FOR_INTERVAL = 5
PaperCell = namedtuple("PaperCell", ("table", "steps", "mean", "std"))  # a row of paper_results.csv


def paper_results():
    """{(env name without version, algorithm): [PaperCell, ...]}"""
    rows = defaultdict(list)
    with open(PAPER_RESULTS, newline="") as f:
        for r in csv.DictReader(f):
            rows[(r["env"].split("-")[0], r["algorithm"])].append(
                PaperCell(int(r["table"]), int(r["steps"]), float(r["mean"]), float(r["std"])))
    return rows


def paper_cell(paper, env_id, exp_name, steps):
    """The paper's PaperCell for the row: the variant's paper row and table where grid.VARIANTS
    names them (SAC-2M is Table 1's SAC), else the table closest in steps of those that have the row (SAC is a
    row of Tables 1 and 2), and None where that table has no cell for the env (a 10k-step SAC on Hopper is Table
    2's row, which has no Hopper: Table 1's 2M-step Hopper cell is no reference for it). Paper envs are -v2, ours
    -v5: matched by the name without its version."""
    variant = VARIANTS.get(exp_name)
    row = variant.paper if variant and variant.paper else exp_name
    tables = [r for (_, name), rows in paper.items() if name == row for r in rows
              if variant is None or variant.table is None or r.table == variant.table]
    if not tables:
        return None
    table = min(tables, key=lambda r: abs(r.steps - steps)).table
    return next((r for r in paper.get((env_id.split("-")[0], row), []) if r.table == table), None)


def iqm_with_ci(scores):
    """The interquartile mean of the scores (scipy's trim_mean, 25% cut at each end; with fewer than 4 scores
    nothing is cut) and its 95% percentile bootstrap interval (BOOTSTRAP_RESAMPLES resamples, seed
    BOOTSTRAP_SEED); (iqm, None, None) below MIN_SEEDS_FOR_INTERVAL scores."""
    iqm = float(stats.trim_mean(scores, 0.25))
    if len(scores) < MIN_SEEDS_FOR_INTERVAL:
        return iqm, None, None
    # the percentile method: BCa is undefined when resamples tie, which they often do with 5 seeds
    ci = stats.bootstrap((scores,), lambda x, axis: stats.trim_mean(x, 0.25, axis=axis),
                         n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE_LEVEL, method="percentile",
                         rng=np.random.default_rng(BOOTSTRAP_SEED)).confidence_interval
    return iqm, float(ci.low), float(ci.high)


def budget_text(steps):
    """2000000 -> 2M, 300000 -> 300k, others as they are ("?": no budget recorded)."""
    if steps is not None and steps >= 1000 and steps % 1000 == 0:
        return f"{steps // 10**6}M" if steps % 10**6 == 0 else f"{steps // 1000}k"
    return "?" if steps is None else str(steps)


def results_table(groups):
    """One dict per Group: the table's numbers and each run's."""
    paper = paper_results()
    cells = []
    for g in groups:
        budget = g.config.get("total_timesteps")
        scores = np.array([r.score for r in g.counted])
        ref = paper_cell(paper, g.env_id, g.exp_name, max(r.last_step for r in g.runs) if budget is None else budget)
        cells.append({
            "env_id": g.env_id, "exp_name": g.exp_name, "label": g.label, "script": g.config["script"],
            "differs": g.differs, "budget": budget, "seeds": len(g.counted), "runs_total": len(g.runs),
            "at_budget": sum(r.finished for r in g.runs), "left_out": len(g.runs) - len(g.counted),
            "steps": min((r.last_step for r in g.counted), default=None),
            # the sample standard deviation (n - 1); the paper does not say which it used
            "score_mean": float(scores.mean()) if len(scores) else None,
            "score_std": float(scores.std(ddof=1)) if len(scores) > 1 else None,
            **dict(zip(("iqm", "iqm_ci_low", "iqm_ci_high"), iqm_with_ci(scores) if len(scores) else [None] * 3)),
            **dict(zip(("paper_table", "paper_steps", "paper_mean", "paper_std"), ref or [None] * 4)),
            "runs": [{"folder": str(r.folder), "seed": r.seed, "score": r.score, "last_step": r.last_step,
                      "last_return": float(r.returns[-1]), "total_timesteps": r.total_timesteps,
                      "finished": r.finished, "counted": r in g.counted, "versions": r.versions} for r in g.runs],
        })
    return cells


def unfinished_note(c):
    """'(3 of 5 at 2M, 2 left out)' for a cell whose runs have not all reached their budget, else ''."""
    if c["at_budget"] == c["runs_total"]:
        return ""
    left = f", {c['left_out']} left out" if c["left_out"] else ""
    return f" ({c['at_budget']} of {c['runs_total']} at {budget_text(c['budget'])}{left})"


def markdown_table(cells):
    lines = [f"| env | row | seeds | steps | score (mean ± sample sd) | IQM [95% bootstrap CI; the seeds' range below "
             f"{MIN_SEEDS_FOR_INTERVAL} seeds] | paper, on its -v2 task (table, steps: mean ± std) |",
             "|---|---|---|---|---|---|---|"]
    for c in cells:
        counted = [r["score"] for r in c["runs"] if r["counted"]]
        score = iqm = f"{c['score_mean']:.1f} (one seed)" if counted else "-"  # the IQM of one score is the score
        if len(counted) > 1:
            score = f"{c['score_mean']:.1f} ± {c['score_std']:.1f}"
            interval = (f"[{c['iqm_ci_low']:.1f}, {c['iqm_ci_high']:.1f}]" if c["iqm_ci_low"] is not None
                        else f"(range {min(counted):.1f} to {max(counted):.1f})")
            iqm = f"{c['iqm']:.1f} {interval}"
        paper = (f"Table {c['paper_table']}, {c['paper_steps']}: {c['paper_mean']:.1f} ± {c['paper_std']:.1f}"
                 if c["paper_table"] is not None else "-")
        lines.append(f"| {c['env_id']} | {c['label']} | {c['seeds']} | {c['steps'] if c['steps'] is not None else '-'} "
                     f"| {score}{unfinished_note(c)} | {iqm} | {paper} |")
    return "\n".join(lines) + "\n"


def csv_table(cells):
    out = io.StringIO()
    writer = csv.DictWriter(out, [k for k in cells[0] if k not in ("runs", "differs")], extrasaction="ignore",
                            lineterminator="\n")
    writer.writeheader()
    writer.writerows(cells)
    return out.getvalue()

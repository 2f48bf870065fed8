"""Scores runs the way the paper's tables do, beside the paper's numbers, and plots them.

    python scripts/report.py RUNS_DIR [--out DIR] [--format markdown|csv] [--json FILE]

A run is a folder under RUNS_DIR with args.json and evaluations.csv (aeq_td3.py and aeq_sac.py write both).
Its score is the mean of its last 10 evaluations; runs are grouped by (env_id, exp_name) from args.json, so
name runs after the paper's rows (AEQ-TD3, TD3, ...) to line them up with scripts/paper_results.csv. A table
cell is the mean ± std over seeds of the scores, with their IQM and its 95% bootstrap confidence interval.

The table goes to stdout. --out DIR also writes DIR/results.md and the plots: learning_curves.png always,
familiarity.png (Fig. 4) when runs have familiarity.csv, penalty_q.png (Fig. 5) when they logged the
aeq/penalty or aeq/ensemble_mean_q scalars, and bias.png (Figs. 6-7) when they have bias.csv.
"""
import argparse
import csv
import io
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

PAPER_RESULTS = Path(__file__).with_name("paper_results.csv")
LAST_EVALUATIONS = 10  # the paper's score: the average of a run's last 10 evaluations
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0  # a fixed seed: the same runs always give the same interval
EVALUATION_COLUMNS = ["global_step", "return_mean"]
BIAS_COLUMNS = ["global_step", "bias_mean", "normalized_bias_mean"]
FAMILIARITY_COLUMNS = ["global_step", "index", "transition", "familiarity"]
FIG5_TAGS = {"aeq/penalty": "penalty (Q̄ − target)", "aeq/ensemble_mean_q": "ensemble mean Q"}


class UsageError(Exception):
    pass


def warn(message):
    print(f"warning: {message}", file=sys.stderr)


@dataclass
class Run:
    folder: Path
    env_id: str
    exp_name: str
    seed: int | None
    total_timesteps: int | None  # None for old folders without args.json
    steps: np.ndarray  # the global_step of each evaluation
    returns: np.ndarray  # the return_mean of each evaluation
    finished: bool
    optional: dict = field(default_factory=dict)  # "bias", "familiarity": {column: array}; "scalars": {tag: (x, y)}

    @property
    def score(self):
        return float(np.mean(self.returns[-LAST_EVALUATIONS:]))

    @property
    def last_step(self):
        return int(self.steps[-1])


def read_csv(path, columns):
    """{column: float array} of a CSV's rows, or None when it lacks a column or cannot be read.

    A row with the wrong number of fields or a non-number (a run killed in the middle of a line) is dropped
    with a warning naming the file."""
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader, [])
            missing = [c for c in columns if c not in header]
            if missing:
                warn(f"{path}: no column {', '.join(missing)}" if header else f"{path}: empty file")
                return None
            at = [header.index(c) for c in columns]
            rows, dropped = [], 0
            for row in reader:
                try:
                    if len(row) != len(header):
                        raise ValueError
                    rows.append([float(row[i]) for i in at])
                except ValueError:
                    dropped += 1
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        warn(f"{path}: unreadable ({e})")
        return None
    if dropped:
        warn(f"{path}: dropped {dropped} truncated or malformed row{'s' if dropped > 1 else ''}")
    table = np.array(rows, dtype=float).reshape(len(rows), len(columns))
    return {c: table[:, k] for k, c in enumerate(columns)}


def run_identity(folder):
    """(env_id, exp_name, seed, total_timesteps, eval_frequency) from args.json, else from an old folder name
    {env_id}__{exp_name}__{seed}__{time}; None when neither says."""
    args_path = folder / "args.json"
    if args_path.exists():
        try:
            args = json.loads(args_path.read_text())["args"]
            return (str(args["env_id"]), str(args["exp_name"]), args.get("seed"), args.get("total_timesteps"),
                    args.get("eval_frequency"))
        except (OSError, ValueError, KeyError, TypeError) as e:
            warn(f"{folder}: args.json unreadable ({type(e).__name__}: {e}), using the folder name")
    parts = folder.name.split("__")
    if len(parts) == 4:
        return parts[0], parts[1], int(parts[2]) if parts[2].isdigit() else None, None, None
    warn(f"{folder}: no readable args.json and not named {{env_id}}__{{exp_name}}__{{seed}}__{{time}}: skipped")
    return None


def is_finished(folder, last_step, total_timesteps, eval_frequency):
    # final.json marks a finished run; an old folder without args.json does not say how long it was meant to run
    if (folder / "final.json").exists() or total_timesteps is None:
        return True
    if eval_frequency:  # the last evaluation is at the last multiple of eval_frequency <= total_timesteps
        return last_step + eval_frequency > total_timesteps
    return last_step >= total_timesteps


def read_scalars(folder, tags):
    """{tag: (steps, values)} of the TensorBoard scalars among `tags` in the folder's event files."""
    if not any(folder.glob("events.out.tfevents.*")):
        return {}
    from tensorboard.backend.event_processing import event_accumulator

    # size_guidance 0 keeps every point: the default keeps a random sample, a different one per run
    acc = event_accumulator.EventAccumulator(str(folder), size_guidance={event_accumulator.SCALARS: 0})
    try:
        acc.Reload()
        available = set(acc.Tags().get("scalars", []))
        return {tag: (np.array([e.step for e in acc.Scalars(tag)], dtype=float),
                      np.array([e.value for e in acc.Scalars(tag)], dtype=float))
                for tag in tags if tag in available}
    except Exception as e:  # the reader's errors on a damaged file are not documented: warn, never a traceback
        warn(f"{folder}: TensorBoard events unreadable ({type(e).__name__}: {e})")
        return {}


def run_folders(runs_dir):
    """RUNS_DIR itself and every folder below it that holds args.json, evaluations.csv or TensorBoard events."""
    folders = [runs_dir, *sorted(p for p in runs_dir.rglob("*") if p.is_dir())]
    return [d for d in folders if (d / "args.json").exists() or (d / "evaluations.csv").exists()
            or any(d.glob("events.out.tfevents.*"))]


def load_runs(runs_dir, optional=False):
    """The runs under runs_dir that have at least one evaluation; with optional=True also their bias.csv,
    familiarity.csv and Fig. 5 scalars. Every folder skipped, and every run still in progress, gets a warning."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise UsageError(f"{runs_dir} is not a folder")
    runs = []
    for folder in run_folders(runs_dir):
        identity = run_identity(folder)
        if identity is None:
            continue
        env_id, exp_name, seed, total_timesteps, eval_frequency = identity
        if not (folder / "evaluations.csv").exists():
            warn(f"{folder}: no evaluations.csv: skipped")
            continue
        evaluations = read_csv(folder / "evaluations.csv", EVALUATION_COLUMNS)
        if evaluations is None or len(evaluations["global_step"]) == 0:
            warn(f"{folder}: " + ("evaluations.csv unusable: skipped" if evaluations is None else
                                  "no evaluations yet: skipped"))
            continue
        run = Run(folder, env_id, exp_name, seed, total_timesteps, evaluations["global_step"],
                  evaluations["return_mean"], False)
        run.finished = is_finished(folder, run.last_step, total_timesteps, eval_frequency)
        if not run.finished:
            warn(f"{folder}: in progress (or stopped) at step {run.last_step} of {total_timesteps}")
        if optional:
            for name, columns in (("bias", BIAS_COLUMNS), ("familiarity", FAMILIARITY_COLUMNS)):
                if (folder / f"{name}.csv").exists():
                    table = read_csv(folder / f"{name}.csv", columns)
                    if table is not None and len(table["global_step"]):
                        run.optional[name] = table
            scalars = read_scalars(folder, FIG5_TAGS)
            if scalars:
                run.optional["scalars"] = scalars
        runs.append(run)
    if not runs:
        raise UsageError(f"no run with evaluations under {runs_dir}/")
    return runs


def group_runs(runs):
    """{(env_id, exp_name): [runs sorted by seed]}, sorted by key."""
    groups = defaultdict(list)
    for run in runs:
        groups[(run.env_id, run.exp_name)].append(run)
    return {key: sorted(rs, key=lambda r: (r.seed is None, r.seed or 0, str(r.folder)))
            for key, rs in sorted(groups.items())}


def paper_results():
    """{(env name without version, algorithm): [(table, steps, mean, std), ...]}"""
    rows = defaultdict(list)
    with open(PAPER_RESULTS, newline="") as f:
        for r in csv.DictReader(f):
            rows[(r["env"].split("-")[0], r["algorithm"])].append(
                (int(r["table"]), int(r["steps"]), float(r["mean"]), float(r["std"])))
    return rows


def paper_cell(paper, env_id, exp_name, steps):
    # SAC is a row of Table 1 (2M steps) and of Table 2 (300k steps) on Walker2d and Ant: take the table whose
    # step count is closest to the runs' (paper envs are -v2, ours -v5: match the name without its version)
    rows = paper.get((env_id.split("-")[0], exp_name))
    return min(rows, key=lambda row: abs(row[1] - steps)) if rows else None


def iqm_with_ci(scores):
    """The interquartile mean of the scores (scipy's trim_mean, 25% cut at each end) and its 95% percentile
    bootstrap interval; (iqm, None, None) for one score. With fewer than 4 scores nothing is cut."""
    iqm = float(stats.trim_mean(scores, 0.25))
    if len(scores) < 2:
        return iqm, None, None
    # the percentile method: BCa is undefined when resamples tie, which they often do with 5 seeds
    ci = stats.bootstrap((scores,), lambda x, axis: stats.trim_mean(x, 0.25, axis=axis),
                         n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=0.95, method="percentile",
                         rng=np.random.default_rng(BOOTSTRAP_SEED)).confidence_interval
    return iqm, float(ci.low), float(ci.high)


def results_table(groups):
    """One dict per (env_id, exp_name): the table's numbers and each run's."""
    paper = paper_results()
    cells = []
    for (env_id, exp_name), runs in groups.items():
        scores = np.array([r.score for r in runs])
        planned = [r.total_timesteps for r in runs if r.total_timesteps is not None]
        iqm, ci_low, ci_high = iqm_with_ci(scores)
        ref = paper_cell(paper, env_id, exp_name, max(planned) if planned else max(r.last_step for r in runs))
        cells.append({
            "env_id": env_id, "exp_name": exp_name, "seeds": len(runs),
            "steps": min(r.last_step for r in runs), "in_progress": sum(not r.finished for r in runs),
            # np.std's default (ddof 0), as the previous summary did; the paper does not say which it used
            "score_mean": float(scores.mean()), "score_std": float(scores.std()),
            "iqm": iqm, "iqm_ci_low": ci_low, "iqm_ci_high": ci_high,
            "paper_table": ref[0] if ref else None, "paper_steps": ref[1] if ref else None,
            "paper_mean": ref[2] if ref else None, "paper_std": ref[3] if ref else None,
            "runs": [{"folder": str(r.folder), "seed": r.seed, "score": r.score, "last_step": r.last_step,
                      "total_timesteps": r.total_timesteps, "finished": r.finished} for r in runs],
        })
    return cells


def markdown_table(cells):
    lines = ["| env | exp_name | seeds | steps | score (mean ± std) | IQM [95% CI] | paper (table, steps: mean ± std) |",
             "|---|---|---|---|---|---|---|"]
    for c in cells:
        steps = f"{c['steps']}" + (f" ({c['in_progress']} in progress)" if c["in_progress"] else "")
        ci = f"[{c['iqm_ci_low']:.1f}, {c['iqm_ci_high']:.1f}]" if c["iqm_ci_low"] is not None else "[one seed]"
        paper = (f"Table {c['paper_table']}, {c['paper_steps']}: {c['paper_mean']:.1f} ± {c['paper_std']:.1f}"
                 if c["paper_table"] is not None else "-")
        lines.append(f"| {c['env_id']} | {c['exp_name']} | {c['seeds']} | {steps} | "
                     f"{c['score_mean']:.1f} ± {c['score_std']:.1f} | {c['iqm']:.1f} {ci} | {paper} |")
    return "\n".join(lines) + "\n"


def csv_table(cells):
    out = io.StringIO()
    writer = csv.DictWriter(out, [k for k in cells[0] if k != "runs"], extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(cells)
    return out.getvalue()


# ---- plots ----

def mean_std_curve(curves):
    """(x, mean, std) over curves [(x, y), ...]: each is interpolated onto the union of their x within its own
    range, so seeds evaluated at other steps, or runs still in progress, average where they have data."""
    grid = np.unique(np.concatenate([x for x, _ in curves]))
    ys = np.full((len(curves), len(grid)), np.nan)
    for k, (x, y) in enumerate(curves):
        x, first = np.unique(x, return_index=True)
        inside = (grid >= x[0]) & (grid <= x[-1])
        ys[k, inside] = np.interp(grid[inside], x, np.asarray(y)[first])
    return grid, np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)


def figure(rows, cols, titles=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(max(6.0, 4.5 * cols), 3.2 * rows), squeeze=False)
    for k, title in enumerate(titles or []):
        axes[0, k].set_title(title)
    return plt, fig, axes


def exp_colors(groups):
    names = sorted({exp for _, exp in groups})
    return {name: f"C{k % 10}" for k, name in enumerate(names)}


def plot_bands(groups, curves_of, path, row_labels, title, zero_line=False):
    """One column per env, one row per entry of row_labels, one line per exp-name: the mean over seeds of
    curves_of(run)[row] with a ± std band. Nothing is written when no run has any curve."""
    curves = {key: [curves_of(r) for r in runs] for key, runs in groups.items()}
    envs = sorted({env for (env, _), cs in curves.items() if any(cs)})
    if not envs:
        return None
    plt, fig, axes = figure(len(row_labels), len(envs), envs)
    colors = exp_colors(groups)
    for (env, exp), per_run in curves.items():
        for row in range(len(row_labels)):
            data = [c[row] for c in per_run if c and c[row] is not None]
            if not data:
                continue
            x, mean, std = mean_std_curve(data)
            ax = axes[row, envs.index(env)]
            ax.plot(x, mean, color=colors[exp], label=f"{exp} ({len(data)} seed{'s' if len(data) > 1 else ''})")
            ax.fill_between(x, mean - std, mean + std, color=colors[exp], alpha=0.2, linewidth=0)
    for row, label in enumerate(row_labels):
        for ax in axes[row]:
            ax.set_ylabel(label)
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize="small")
            if zero_line:
                ax.axhline(0.0, color="black", linewidth=0.8)
    fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_learning_curves(groups, path):
    return plot_bands(groups, lambda r: [(r.steps, r.returns)], path, ["evaluation return"],
                      "Evaluation return, mean ± std over seeds")


def plot_bias(groups, path):
    # Figs. 6-7: the bias of the ensemble's Q against Monte-Carlo returns, raw and normalized
    def curves(run):
        b = run.optional.get("bias")
        return b and [(b["global_step"], b["bias_mean"]), (b["global_step"], b["normalized_bias_mean"])]
    return plot_bands(groups, curves, path, ["bias", "normalized bias"], "Q bias (Figs. 6-7), mean ± std over seeds",
                      zero_line=True)


def plot_penalty_q(groups, path):
    # Fig. 5: the penalty term and the ensemble's mean Q over training
    def curves(run):
        s = run.optional.get("scalars")
        return s and [s.get(tag) for tag in FIG5_TAGS]
    return plot_bands(groups, curves, path, list(FIG5_TAGS.values()),
                      "Penalty and mean Q (Fig. 5), mean ± std over seeds")


def plot_familiarity(groups, path):
    """Fig. 4: F over training of each tracked transition, one panel per (env, exp-name), from the run with the
    lowest seed that has familiarity.csv."""
    chosen = {key: next((r for r in runs if "familiarity" in r.optional), None) for key, runs in groups.items()}
    chosen = {key: run for key, run in chosen.items() if run is not None}
    if not chosen:
        return None
    cols = min(3, len(chosen))
    rows = -(-len(chosen) // cols)
    plt, fig, axes = figure(rows, cols)
    for k, ((env, exp), run) in enumerate(chosen.items()):
        ax = axes.flat[k]
        f = run.optional["familiarity"]
        # a slot refilled after an eviction holds a new transition: each (index, transition) pair is one life
        lives = sorted(set(zip(f["transition"], f["index"])))
        for transition, index in lives:
            at = (f["transition"] == transition) & (f["index"] == index)
            ax.plot(f["global_step"][at], f["familiarity"][at], label=f"transition {int(transition)}")
        ax.set_title(f"{env}, {exp}, seed {run.seed}")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("familiarity F (Eq. 10)")
        ax.grid(alpha=0.3)
        if len(lives) <= 10:
            ax.legend(fontsize="small")
    for ax in list(axes.flat)[len(chosen):]:
        ax.set_visible(False)
    fig.suptitle("Familiarity of tracked transitions (Fig. 4)", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(groups, cells, out):
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(markdown_table(cells))
    written = [out / "results.md"]
    for plot, name in ((plot_learning_curves, "learning_curves.png"), (plot_familiarity, "familiarity.png"),
                       (plot_penalty_q, "penalty_q.png"), (plot_bias, "bias.png")):
        path = plot(groups, out / name)
        if path is not None:
            written.append(path)
    return written


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_dir", nargs="?", default="runs", help="the folder holding the run folders")
    parser.add_argument("--out", metavar="DIR", type=Path, help="write results.md and the plots into DIR")
    parser.add_argument("--format", choices=["markdown", "csv"], default="markdown",
                        help="how the table is printed to stdout")
    parser.add_argument("--json", metavar="FILE", type=Path, help="also write the table's numbers, and each run's, as JSON")
    args = parser.parse_args(argv)
    try:
        groups = group_runs(load_runs(args.runs_dir, optional=args.out is not None))
        cells = results_table(groups)
        if args.out is not None:
            for path in write_report(groups, cells, args.out):
                print(f"wrote {path}", file=sys.stderr)
        if args.json is not None:
            args.json.write_text(json.dumps({"cells": cells}, indent=1))
            print(f"wrote {args.json}", file=sys.stderr)
    except UsageError as e:
        sys.exit(f"error: {e}")
    except OSError as e:  # an --out or --json that cannot be written
        sys.exit(f"error: {e}")
    print(markdown_table(cells) if args.format == "markdown" else csv_table(cells), end="")


if __name__ == "__main__":
    main()

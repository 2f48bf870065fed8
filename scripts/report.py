"""Scores runs the way the paper's tables do, beside the paper's numbers, and plots them as the paper lays out.

    python scripts/report.py RUNS_DIR [--out DIR] [--format markdown|csv] [--json FILE] [--include-unfinished]

A run is a folder under RUNS_DIR with args.json and evaluations.csv (aeq_td3.py and aeq_sac.py write both); a
folder without args.json is not a run (warned, skipped), nor are the folders scripts/sweep.py moved aside
(NAME.failed-N, NAME.mismatched-N). A run's score is the mean of its last 10 evaluations; it is finished when
it has final.json (which the scripts write last).

What a cell counts. A table cell holds the runs of one configuration: one script, env, exp_name and every
flag in args.json the same except seed, run_name, resume and the flags a resume may change without changing
the learning (scripts/sweep.py's FREE_ON_RESUME, total_timesteps excepted: a 100k trial and a 2M run are two
cells). Each seed at most once: two folders with one seed in one configuration are an error naming both. Two
configurations under one row name are two rows, each labelled by the flags where they differ, e.g.
`AEQ-TD3 [total_timesteps=100000]`. The cell is the mean ± std over seeds of the scores, with their IQM and its
95% percentile bootstrap interval. Unfinished runs (no final.json: in progress or stopped) are left out, each
with a warning, and the cell says so: `4200.0 ± 1600.0 (3 of 5 at 2M, 2 left out)`; --include-unfinished
counts them (`(3 of 5 at 2M)`), in the plots too.

The table goes to stdout. --out DIR also writes DIR/results.md and one file per table and figure of the paper
that the runs have (each row name has one colour in every figure; two configurations of one row differ by
line style):
    fig1_table1_curves.png   Table 1's rows, evaluation return per env (as the paper's Fig. 1)
    fig2_table2_curves.png   Table 2's rows (Fig. 2)
    table3_curves.png        Table 3's ablations, with AEQ-TD3 and TD3 in the ablations' envs
    fig8_betas.png           Fig. 8: (a) beta_b varied, (b) beta_s varied, per env; TD3's final score dash-dotted
    fig4_familiarity.png     Fig. 4, from runs with familiarity.csv
    fig4_counts_theory.png, familiarity_theory.md   the tracked transitions' replay counts against theory/'s
                             closed form for the run's buffer (theory.familiarity.expected_count)
    fig5_penalty_q_td3.png / _sac.png   Fig. 5, from runs that logged aeq/penalty or aeq/ensemble_mean_q
    fig6_bias_td3.png, fig7_bias_sac.png   Figs. 6 and 7, from runs with bias.csv (TD3's and SAC's never overlaid)
    custom_curves_td3.png / _sac.png   rows that are in no paper table, per script
TD3-script and SAC-script runs share an axis only in fig1, where the paper puts SAC beside TD3.
"""
import argparse
import csv
import hashlib
import importlib.util
import io
import json
import re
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
CONFIDENCE_LEVEL = 0.95
EVALUATION_COLUMNS = ["global_step", "return_mean"]
BIAS_COLUMNS = ["global_step", "bias_mean", "normalized_bias_mean"]
FAMILIARITY_COLUMNS = ["global_step", "index", "transition", "count", "familiarity"]
FIG5_TAGS = {"aeq/penalty": "penalty (Q̄ − target)", "aeq/ensemble_mean_q": "ensemble mean Q"}
MOVED_ASIDE = re.compile(r"\.(failed|mismatched)-\d+$")  # scripts/sweep.py's folders of earlier attempts


def load_sweep():
    """scripts/sweep.py beside this file: its row names (VARIANTS), grids (GRIDS) and FREE_ON_RESUME."""
    path = Path(__file__).with_name("sweep.py")
    name = "aeq_sweep_for_report"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


SWEEP = load_sweep()
# the Args fields a cell does not compare (every other field is the configuration)
NOT_CONFIGURATION = set(SWEEP.FOLDER_FIELDS) | (set(SWEEP.FREE_ON_RESUME) - {"total_timesteps"})
PAPER_FIGURE_ROWS = {row for grid in SWEEP.GRIDS.values() for row in grid.variants}

# One colour per row name, in every figure: the sweep's VARIANTS (scripts/sweep.py), distinct from each other.
ROW_COLORS = {
    "AEQ-TD3": "#d62728", "AEQ-TD3-N2": "#ff7f0e", "TD3": "#1f77b4", "SAC-2M": "#2ca02c",
    "AEQ-SAC": "#a50f15", "SAC": "#08519c", "SAC20": "#fdae6b", "REDQ": "#9467bd",
    "TD3-Min-10": "#8c564b", "TD3-Mean-10": "#e377c2", "TD3-REDQ-10": "#7f7f7f", "AEQ-TD3-RF": "#bcbd22",
    "AEQ-TD3-NF": "#17becf",
    # Fig. 8: darker for smaller values; beta_b's in purples, beta_s's in greens
    "AEQ-TD3-bb0.1-bs0.5": "#3f007d", "AEQ-TD3-bb0.3-bs0.5": "#6a51a3", "AEQ-TD3-bb0.7-bs0.5": "#9e9ac8",
    "AEQ-TD3-bb0.5-bs0.1": "#00441b", "AEQ-TD3-bb0.5-bs0.3": "#238b45", "AEQ-TD3-bb0.5-bs0.7": "#74c476",
}
# other row names: one of these, chosen by a hash of the name (the same in every figure and every call)
FALLBACK_COLORS = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354",
                   "#756bb1", "#636363", "#b5cf6b", "#e7ba52", "#ad494a", "#a55194", "#6baed6", "#fd8d3c")
LINE_STYLES = ("-", "--", ":", "-.")


def row_color(name):
    if name in ROW_COLORS:
        return ROW_COLORS[name]
    return FALLBACK_COLORS[int(hashlib.sha1(name.encode()).hexdigest(), 16) % len(FALLBACK_COLORS)]


class UsageError(Exception):
    pass


def warn(message):
    print(f"warning: {message}", file=sys.stderr)


@dataclass
class Run:
    folder: Path
    script: str | None
    env_id: str
    exp_name: str
    seed: int | None
    total_timesteps: int | None
    config: dict  # the Args fields a cell compares, and "script"
    steps: np.ndarray  # the global_step of each evaluation
    returns: np.ndarray  # the return_mean of each evaluation
    finished: bool
    optional: dict = field(default_factory=dict)  # "bias", "familiarity": {column: array}; "scalars": {tag: (x, y)}
    versions: list | None = None  # args.json's "versions": the libraries and commit it ran under, per resume

    @property
    def libraries(self):
        """The numeric libraries' versions the run used (several where a resume changed them); () unrecorded."""
        return tuple(sorted({", ".join(f"{k} {v}" for k, v in sorted(entry.items())
                                       if k not in ("from_step", "commit")) for entry in self.versions or []}))

    @property
    def score(self):
        return float(np.mean(self.returns[-LAST_EVALUATIONS:]))

    @property
    def last_step(self):
        return int(self.steps[-1])


@dataclass
class Group:
    """The runs of one configuration: one row of the table."""
    env_id: str
    exp_name: str
    script: str | None
    config: dict
    runs: list  # every run of the configuration, by seed
    label: str = ""  # the row's name: exp_name, and the flags where it differs from the row's other configurations
    differs: dict = field(default_factory=dict)  # those flags
    counted: list = field(default_factory=list)  # the runs in the numbers (finished ones, unless --include-unfinished)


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


def read_args(folder):
    """(script, args dict, versions) from args.json, or None with a warning."""
    try:
        data = json.loads((folder / "args.json").read_text())
        args = data["args"]
        for key in ("env_id", "exp_name", "seed"):
            args[key]
        return data.get("script"), args, data.get("versions")
    except (OSError, ValueError, KeyError, TypeError) as e:
        warn(f"{folder}: args.json unreadable ({type(e).__name__}: {e}): skipped")
        return None


def is_finished(folder, total_timesteps):
    """final.json, which the scripts write last, and at the run's budget (a resume removes it first)."""
    try:
        final = json.loads((folder / "final.json").read_text())
    except FileNotFoundError:
        return False
    except (OSError, ValueError) as e:
        warn(f"{folder}: final.json unreadable ({e}): taken as unfinished")
        return False
    reached = final.get("global_step") if isinstance(final, dict) else None
    return total_timesteps is None or reached is None or reached >= total_timesteps


def run_folders(runs_dir):
    """RUNS_DIR itself and every folder below it with args.json; folders with evaluations.csv or TensorBoard
    events but no args.json are no runs (warned), nor are the earlier attempts scripts/sweep.py moved aside
    (NAME.failed-N, NAME.mismatched-N: the same seed again)."""
    folders = [runs_dir, *sorted(p for p in runs_dir.rglob("*") if p.is_dir())]
    runs = []
    for d in folders:
        if not (d / "args.json").exists():
            if (d / "evaluations.csv").exists() or any(d.glob("events.out.tfevents.*")):
                warn(f"{d}: no args.json: not a run, skipped")
            continue
        if d != runs_dir and MOVED_ASIDE.search(d.name):
            warn(f"{d}: an earlier attempt that scripts/sweep.py moved aside: skipped")
            continue
        runs.append(d)
    return runs


def load_runs(runs_dir, optional=False):
    """The runs under runs_dir that have at least one evaluation; with optional=True also their bias.csv,
    familiarity.csv and Fig. 5 scalars. Every folder skipped gets a warning."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise UsageError(f"{runs_dir} is not a folder")
    runs = []
    for folder in run_folders(runs_dir):
        read = read_args(folder)
        if read is None:
            continue
        script, args, versions = read
        if not (folder / "evaluations.csv").exists():
            warn(f"{folder}: no evaluations.csv: skipped")
            continue
        evaluations = read_csv(folder / "evaluations.csv", EVALUATION_COLUMNS)
        if evaluations is None or len(evaluations["global_step"]) == 0:
            warn(f"{folder}: " + ("evaluations.csv unusable: skipped" if evaluations is None else
                                  "no evaluations yet: skipped"))
            continue
        total = args.get("total_timesteps")
        config = {k: v for k, v in args.items() if k not in NOT_CONFIGURATION}
        config["script"] = script
        run = Run(folder, script, str(args["env_id"]), str(args["exp_name"]), args.get("seed"), total, config,
                  evaluations["global_step"], evaluations["return_mean"], is_finished(folder, total),
                  versions=versions)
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


def config_key(config):
    return tuple(sorted((k, json.dumps(v, sort_keys=True)) for k, v in config.items()))


def show(value):
    if isinstance(value, list):
        return ",".join(map(str, value)) or "()"
    return str(value)


def group_runs(runs, include_unfinished=False):
    """[Group] sorted by env, exp_name and label: one per configuration. Raises UsageError when one seed occurs
    twice in a configuration (naming both folders)."""
    groups = defaultdict(list)
    for run in runs:
        groups[(run.env_id, run.exp_name, config_key(run.config))].append(run)
    out = []
    for (env_id, exp_name, _), members in groups.items():
        members.sort(key=lambda r: (r.seed is None, r.seed or 0, str(r.folder)))
        seen = {}
        for run in members:
            if run.seed in seen:
                raise UsageError(f"{seen[run.seed].folder} and {run.folder} are both seed {run.seed} of one "
                                 f"configuration ({env_id}, {exp_name}): a cell counts each seed once; move one "
                                 "of them out of the folder reported")
            seen[run.seed] = run
        out.append(Group(env_id, exp_name, members[0].script, members[0].config, members))
    # two configurations under one row name: label each by the flags where they differ
    by_row = defaultdict(list)
    for g in out:
        by_row[(g.env_id, g.exp_name)].append(g)
    for (_, exp_name), row in by_row.items():
        varying = sorted({k for g in row for k in set(g.config) | set(row[0].config)
                          if len({json.dumps(h.config.get(k), sort_keys=True) for h in row}) > 1})
        for g in row:
            g.differs = {k: g.config.get(k, "(absent)") for k in varying}
            g.label = exp_name + (f" [{', '.join(f'{k}={show(v)}' for k, v in g.differs.items())}]" if varying else "")
    for g in out:
        g.counted = g.runs if include_unfinished else [r for r in g.runs if r.finished]
        for r in g.runs:
            if not r.finished:
                warn(f"{r.folder}: unfinished (last evaluation at step {r.last_step} of {r.total_timesteps}): "
                     + ("counted (--include-unfinished)" if include_unfinished
                        else "left out (--include-unfinished counts it)"))
        # pooled, as the seeds of one configuration; said, since a same-seed rerun needs each run's own versions
        libraries = sorted({lib for r in g.counted for lib in r.libraries})
        if len(libraries) > 1:
            warn(f"{g.env_id} {g.label or g.exp_name}: its runs were made under different library versions "
                 f"({' | '.join(libraries)}); args.json's \"versions\" says which run used which")
    return sorted(out, key=lambda g: (g.env_id, g.exp_name, g.label))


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
    # step count is closest to the runs' (paper envs are -v2, ours -v5: match the name without its version).
    # A name with a budget suffix (scripts/sweep.py's SAC-2M, which keeps its folders apart from Table 2's SAC)
    # is the paper's row without it, at that budget.
    env = env_id.split("-")[0]
    suffix = re.fullmatch(r"(.+)-(\d+)([kM])", exp_name)
    if (env, exp_name) not in paper and suffix:
        exp_name, steps = suffix[1], int(suffix[2]) * {"k": 1000, "M": 1_000_000}[suffix[3]]
    rows = paper.get((env, exp_name))
    return min(rows, key=lambda row: abs(row[1] - steps)) if rows else None


def iqm_with_ci(scores):
    """The interquartile mean of the scores (scipy's trim_mean, 25% cut at each end) and its 95% percentile
    bootstrap interval (BOOTSTRAP_RESAMPLES resamples, seed BOOTSTRAP_SEED); (iqm, None, None) for one score.
    With fewer than 4 scores nothing is cut."""
    iqm = float(stats.trim_mean(scores, 0.25))
    if len(scores) < 2:
        return iqm, None, None
    # the percentile method: BCa is undefined when resamples tie, which they often do with 5 seeds
    ci = stats.bootstrap((scores,), lambda x, axis: stats.trim_mean(x, 0.25, axis=axis),
                         n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE_LEVEL, method="percentile",
                         rng=np.random.default_rng(BOOTSTRAP_SEED)).confidence_interval
    return iqm, float(ci.low), float(ci.high)


def budget_text(steps):
    """2000000 -> 2M, 300000 -> 300k, others as they are."""
    if steps is None:
        return "?"
    for unit, size in (("M", 1_000_000), ("k", 1000)):
        if steps >= size and steps % size == 0:
            return f"{steps // size}{unit}"
    return str(steps)


def results_table(groups):
    """One dict per Group: the table's numbers and each run's."""
    paper = paper_results()
    cells = []
    for g in groups:
        runs, counted = g.runs, g.counted
        budget = g.config.get("total_timesteps")
        scores = np.array([r.score for r in counted])
        iqm, ci_low, ci_high = iqm_with_ci(scores) if len(scores) else (None, None, None)
        ref = paper_cell(paper, g.env_id, g.exp_name, budget if budget is not None else max(r.last_step for r in runs))
        cells.append({
            "env_id": g.env_id, "exp_name": g.exp_name, "label": g.label, "script": g.script,
            "differs": g.differs, "budget": budget, "seeds": len(counted), "runs_total": len(runs),
            "at_budget": sum(r.finished for r in runs), "left_out": len(runs) - len(counted),
            "steps": min(r.last_step for r in counted) if counted else None,
            # np.std's default (ddof 0), as the previous summary did; the paper does not say which it used
            "score_mean": float(scores.mean()) if len(scores) else None,
            "score_std": float(scores.std()) if len(scores) else None,
            "iqm": iqm, "iqm_ci_low": ci_low, "iqm_ci_high": ci_high,
            "paper_table": ref[0] if ref else None, "paper_steps": ref[1] if ref else None,
            "paper_mean": ref[2] if ref else None, "paper_std": ref[3] if ref else None,
            "runs": [{"folder": str(r.folder), "seed": r.seed, "score": r.score, "last_step": r.last_step,
                      "last_return": float(r.returns[-1]),
                      "total_timesteps": r.total_timesteps, "finished": r.finished, "counted": r in counted,
                      "versions": r.versions}
                     for r in runs],
        })
    return cells


def unfinished_note(c):
    """'(3 of 5 at 2M, 2 left out)' for a cell whose runs have not all reached their budget, else ''."""
    if c["at_budget"] == c["runs_total"]:
        return ""
    left = f", {c['left_out']} left out" if c["left_out"] else ""
    return f" ({c['at_budget']} of {c['runs_total']} at {budget_text(c['budget'])}{left})"


def markdown_table(cells):
    lines = ["| env | row | seeds | steps | score (mean ± std) | IQM [95% CI] | paper (table, steps: mean ± std) |",
             "|---|---|---|---|---|---|---|"]
    for c in cells:
        score = f"{c['score_mean']:.1f} ± {c['score_std']:.1f}" if c["seeds"] else "-"
        if not c["seeds"]:
            iqm = "-"
        elif c["iqm_ci_low"] is None:
            iqm = f"{c['iqm']:.1f} [one seed]"
        else:
            iqm = f"{c['iqm']:.1f} [{c['iqm_ci_low']:.1f}, {c['iqm_ci_high']:.1f}]"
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


def line_styles(groups):
    """{id(group): line style}: a row name's configurations in one env get "-", "--", ... in label order."""
    styles = {}
    by_row = defaultdict(list)
    for g in groups:
        by_row[(g.env_id, g.exp_name)].append(g)
    for row in by_row.values():
        for k, g in enumerate(sorted(row, key=lambda g: g.label)):
            styles[id(g)] = LINE_STYLES[k % len(LINE_STYLES)]
    return styles


def draw_band(ax, group, data, style):
    x, mean, std = mean_std_curve(data)
    color = row_color(group.exp_name)
    ax.plot(x, mean, color=color, linestyle=style,
            label=f"{group.label} ({len(data)} seed{'s' if len(data) > 1 else ''})")
    ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)


def finish_axes(axes, row_labels, zero_line=False):
    for row, label in enumerate(row_labels):
        for ax in axes[row]:
            ax.set_ylabel(label)
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize="small")
            if zero_line:
                ax.axhline(0.0, color="black", linewidth=0.8)


def save(plt, fig, path, title):
    fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_bands(groups, curves_of, path, row_labels, title, zero_line=False):
    """One column per env, one row per entry of row_labels, one line per group: the mean over its counted runs
    of curves_of(run)[row] with a ± std band. Nothing is written when no run has any curve."""
    curves = [(g, [curves_of(r) for r in g.counted]) for g in groups]
    curves = [(g, cs) for g, cs in curves if any(cs)]
    envs = sorted({g.env_id for g, _ in curves})
    if not envs:
        return None
    plt, fig, axes = figure(len(row_labels), len(envs), envs)
    styles = line_styles([g for g, _ in curves])
    for g, per_run in curves:
        for row in range(len(row_labels)):
            data = [c[row] for c in per_run if c and c[row] is not None]
            if data:
                draw_band(axes[row, envs.index(g.env_id)], g, data, styles[id(g)])
    finish_axes(axes, row_labels, zero_line)
    return save(plt, fig, path, title)


def return_curve(run):
    return [(run.steps, run.returns)]


def with_references(groups, rows, references):
    """The groups of `rows`, and of `references` only in the envs where some group of `rows` is."""
    own = [g for g in groups if g.exp_name in rows]
    envs = {g.env_id for g in own}
    return own + [g for g in groups if g.exp_name in references and g.env_id in envs]


def plot_paper_curves(groups, out):
    """Tables 1, 2 and 3's learning curves, each in its own file; [paths written]."""
    grids = SWEEP.GRIDS
    table3_own = tuple(v for v in grids["table 3"].variants if v not in ("AEQ-TD3", "TD3"))
    written = []
    for name, title, selection in (
            ("fig1_table1_curves.png", "Table 1 (Fig. 1): evaluation return, mean ± std over seeds",
             [g for g in groups if g.exp_name in grids["table 1"].variants]),
            ("fig2_table2_curves.png", "Table 2 (Fig. 2): evaluation return, mean ± std over seeds",
             [g for g in groups if g.exp_name in grids["table 2"].variants]),
            ("table3_curves.png", "Table 3's ablations (Fig. 3's runs): evaluation return, mean ± std over seeds",
             with_references(groups, table3_own, ("AEQ-TD3", "TD3")))):
        path = plot_bands(selection, return_curve, out / name, ["evaluation return"], title)
        if path is not None:
            written.append(path)
    return written


FIG8_ROW = re.compile(r"AEQ-TD3-bb([\d.]+)-bs([\d.]+)")


def plot_fig8(groups, path):
    """Fig. 8: per env, (a) beta_b varied with beta_s = 0.5 and (b) beta_s varied with beta_b = 0.5, AEQ-TD3 being
    the point (0.5, 0.5) of both; TD3's mean final score as a dash-dotted line."""
    panels = ({}, {})
    for g in groups:
        found = FIG8_ROW.fullmatch(g.exp_name)
        if found and found[2] == "0.5":
            panels[0].setdefault(g.env_id, []).append(g)
        if found and found[1] == "0.5":
            panels[1].setdefault(g.env_id, []).append(g)
    envs = sorted(set(panels[0]) | set(panels[1]))
    if not envs:
        return None
    plt, fig, axes = figure(len(envs), 2, ["(a) β_b varied, β_s = 0.5", "(b) β_s varied, β_b = 0.5"])
    for row, env in enumerate(envs):
        centre = [g for g in groups if g.exp_name == "AEQ-TD3" and g.env_id == env]
        for col in range(2):
            ax = axes[row, col]
            members = panels[col].get(env, []) + centre
            styles = line_styles(members)
            for g in members:
                data = [(r.steps, r.returns) for r in g.counted]
                if data:
                    draw_band(ax, g, data, styles[id(g)])
            for g in (g for g in groups if g.exp_name == "TD3" and g.env_id == env and g.counted):
                ax.axhline(np.mean([r.score for r in g.counted]), color=row_color("TD3"), linestyle="-.",
                           label=f"{g.label} final score")
    finish_axes(axes, ["evaluation return"] * len(envs))
    for row, env in enumerate(envs):
        for ax in axes[row]:
            ax.set_ylabel(f"{env}: evaluation return")
    return save(plt, fig, path, "Fig. 8: sensitivity to β_b and β_s, mean ± std over seeds")


def short(script):
    return (script or "unknown").removeprefix("aeq_")


def by_script(groups):
    scripts = defaultdict(list)
    for g in groups:
        scripts[g.script].append(g)
    return sorted(scripts.items(), key=lambda kv: str(kv[0]))


def plot_custom(groups, out):
    """The rows in no paper table, one file per script."""
    written = []
    for script, members in by_script([g for g in groups if g.exp_name not in PAPER_FIGURE_ROWS]):
        path = plot_bands(members, return_curve, out / f"custom_curves_{short(script)}.png", ["evaluation return"],
                          f"Rows in no paper table ({script}): evaluation return, mean ± std over seeds")
        if path is not None:
            written.append(path)
    return written


BIAS_FILES = {"aeq_td3": ("fig6_bias_td3.png", "Fig. 6"), "aeq_sac": ("fig7_bias_sac.png", "Fig. 7")}


def plot_bias(groups, out):
    """Figs. 6-7: the bias of the ensemble's Q against Monte-Carlo returns, raw and normalized; one file per
    script (TD3 and SAC measure it differently)."""
    def curves(run):
        b = run.optional.get("bias")
        return b and [(b["global_step"], b["bias_mean"]), (b["global_step"], b["normalized_bias_mean"])]
    written = []
    for script, members in by_script(groups):
        name, fig = BIAS_FILES.get(script, (f"bias_{short(script)}.png", "bias"))
        path = plot_bands(members, curves, out / name, ["bias", "normalized bias"],
                          f"Q bias ({fig}, {script}), mean ± std over seeds", zero_line=True)
        if path is not None:
            written.append(path)
    return written


def plot_penalty_q(groups, out):
    """Fig. 5: the penalty term and the ensemble's mean Q over training, one file per script."""
    def curves(run):
        s = run.optional.get("scalars")
        return s and [s.get(tag) for tag in FIG5_TAGS]
    written = []
    for script, members in by_script(groups):
        path = plot_bands(members, curves, out / f"fig5_penalty_q_{short(script)}.png", list(FIG5_TAGS.values()),
                          f"Penalty and mean Q (Fig. 5, {script}), mean ± std over seeds")
        if path is not None:
            written.append(path)
    return written


def plot_familiarity(groups, path):
    """Fig. 4: F over training of each tracked transition, one panel per row of the table, from its counted run
    with the lowest seed that has familiarity.csv."""
    chosen = [(g, next((r for r in g.counted if "familiarity" in r.optional), None)) for g in groups]
    chosen = [(g, run) for g, run in chosen if run is not None]
    if not chosen:
        return None
    cols = min(3, len(chosen))
    rows = -(-len(chosen) // cols)
    plt, fig, axes = figure(rows, cols)
    for k, (g, run) in enumerate(chosen):
        ax = axes.flat[k]
        f = run.optional["familiarity"]
        # a slot refilled after an eviction holds a new transition: each (index, transition) pair is one life
        lives = sorted(set(zip(f["transition"], f["index"])))
        for transition, index in lives:
            at = (f["transition"] == transition) & (f["index"] == index)
            ax.plot(f["global_step"][at], f["familiarity"][at], label=f"transition {int(transition)}")
        ax.set_title(f"{g.env_id}, {g.label}, seed {run.seed}", fontsize="small")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("familiarity F (Eq. 10)")
        ax.grid(alpha=0.3)
        if len(lives) <= 10:
            ax.legend(fontsize="small")
    for ax in list(axes.flat)[len(chosen):]:
        ax.set_visible(False)
    return save(plt, fig, path, "Familiarity of tracked transitions (Fig. 4)")


def counts_against_theory(groups):
    """Each tracked transition's replay count in the counted runs beside theory/'s closed form for that buffer
    (theory.familiarity.expected_count: uniform draws, batch_size x utd_ratio per step from learning_starts on).
    Returns {id(group): (runs' counts, theory)} with counts {transition: (steps, [counts per run])} and theory
    {transition: (steps, mean, std)}, for transitions that were never evicted."""
    from theory.familiarity import expected_count

    found = {}
    for g in groups:
        tracked = [r for r in g.counted if "familiarity" in r.optional]
        c = g.config
        if not tracked or not all(k in c for k in ("batch_size", "buffer_size", "learning_starts", "total_timesteps")):
            continue  # a folder whose args.json lacks the buffer's settings (not written by the scripts)
        draws, total = int(c["batch_size"]) * int(c.get("utd_ratio", 1)), int(c["total_timesteps"])
        counts = defaultdict(list)
        for run in tracked:
            f = run.optional["familiarity"]
            for transition in np.unique(f["transition"]):
                at = f["transition"] == transition
                if transition < int(c["buffer_size"]):  # first life of its slot: theory's transition index
                    counts[int(transition)].append((f["global_step"][at], f["count"][at]))
        transitions = sorted(counts)
        mean, var = expected_count(int(c["buffer_size"]), draws, total, transitions, int(c["learning_starts"]))
        steps = np.arange(1, total + 1)  # a row at global step G holds the count after step G - 1
        theory = {k: (steps, mean[j], np.sqrt(var[j])) for j, k in enumerate(transitions)}
        found[id(g)] = (counts, theory)
    return found


def familiarity_theory_table(groups, found):
    """Markdown: at each tracked transition's last recorded step, the measured count (mean ± std over seeds)
    against theory's E[c] ± sd."""
    lines = ["| env | row | transition | step | seeds | count, measured (mean ± std) | count, theory (E ± sd) |",
             "|---|---|---|---|---|---|---|"]
    for g in groups:
        if id(g) not in found:
            continue
        counts, theory = found[id(g)]
        for transition in sorted(counts):
            last = min(int(x[-1]) for x, _ in counts[transition])
            measured = np.array([y[np.searchsorted(x, last)] for x, y in counts[transition]], dtype=float)
            _, mean, sd = theory[transition]
            lines.append(f"| {g.env_id} | {g.label} | {transition} | {last} | {len(measured)} | "
                         f"{measured.mean():.1f} ± {measured.std():.1f} | {mean[last - 1]:.1f} ± {sd[last - 1]:.1f} |")
    return "\n".join(lines) + "\n"


def plot_counts_against_theory(groups, found, path):
    """Each tracked transition's count over training (the mean over seeds) against theory's E[c] ± 2 sd."""
    chosen = [g for g in groups if id(g) in found]
    if not chosen:
        return None
    cols = min(2, len(chosen))
    rows = -(-len(chosen) // cols)
    plt, fig, axes = figure(rows, cols)
    for k, g in enumerate(chosen):
        ax, (counts, theory) = axes.flat[k], found[id(g)]
        for j, transition in enumerate(sorted(counts)):
            color = f"C{j % 10}"
            x, mean, sd = theory[transition]
            ax.plot(x, mean, color=color, linestyle="--", linewidth=1)
            ax.fill_between(x, mean - 2 * sd, mean + 2 * sd, color=color, alpha=0.15, linewidth=0)
            first_x = counts[transition][0][0]
            measured = np.mean([np.interp(first_x, xs, ys) for xs, ys in counts[transition]], axis=0)
            ax.plot(first_x, measured, color=color, marker=".", markersize=3, linewidth=0,
                    label=f"transition {transition}")
        ax.set_title(f"{g.env_id}, {g.label} (dots: runs, dashed: theory E[c] ± 2 sd)", fontsize="small")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("replay count c")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    for ax in list(axes.flat)[len(chosen):]:
        ax.set_visible(False)
    return save(plt, fig, path, "Replay counts of tracked transitions against theory/familiarity.py")


def write_report(groups, cells, out):
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(markdown_table(cells))
    written = [out / "results.md", *plot_paper_curves(groups, out)]
    for path in (plot_fig8(groups, out / "fig8_betas.png"), plot_familiarity(groups, out / "fig4_familiarity.png")):
        if path is not None:
            written.append(path)
    found = counts_against_theory(groups)
    if found:
        (out / "familiarity_theory.md").write_text(familiarity_theory_table(groups, found))
        written += [out / "familiarity_theory.md",
                    plot_counts_against_theory(groups, found, out / "fig4_counts_theory.png")]
    return written + plot_penalty_q(groups, out) + plot_bias(groups, out) + plot_custom(groups, out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_dir", nargs="?", default="runs", help="the folder holding the run folders")
    parser.add_argument("--out", metavar="DIR", type=Path, help="write results.md and the figures into DIR")
    parser.add_argument("--format", choices=["markdown", "csv"], default="markdown",
                        help="how the table is printed to stdout")
    parser.add_argument("--json", metavar="FILE", type=Path, help="also write the table's numbers, and each run's, as JSON")
    parser.add_argument("--include-unfinished", action="store_true",
                        help="count the runs without final.json (in progress or stopped) in the cells and plots")
    args = parser.parse_args(argv)
    try:
        groups = group_runs(load_runs(args.runs_dir, optional=args.out is not None), args.include_unfinished)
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
